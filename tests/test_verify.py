"""Damage after a stage finished is found: ``pipelines.store.verify`` (and ``marepo verify``) compares the
manifest with storage, on a local folder and on the real S3 server; training names a broken shard's
unit and the repair instead of a bare Arrow error."""

from __future__ import annotations

import threading

import pytest

from orchestration.cli import main
from pipelines.store import markers, verify
from pipelines.stages import train_data
from pipelines.store.manifest import success_key
from pipelines.store.storage import Storage
from tests.train_helpers import write_dataset

SCENES = ["s00000", "s00001"]


def finished_generate(storage):
    """A generate stage as the executor leaves it: shards, manifest, one marker per unit, _SUCCESS."""
    table = write_dataset(storage, SCENES, n_frames=4, n_variants=1, seed=1, frames_per_part=2)
    for scene in SCENES:
        storage.write_json(markers.marker_key("generate", f"{scene}.orig"), {"unit": f"generate/{scene}.orig"})
    storage.write_json(success_key("generate"), {"stage": "generate"})
    storage.write_bytes("config.yaml", b"run: {}\n")
    return table


def test_intact_stage_passes_and_damage_names_object_and_unit(storage):
    table = finished_generate(storage)
    check = verify.check_stage(storage, "generate", deep=True)
    assert check.claimed and check.ok and check.objects == table.num_rows
    assert not verify.check_stage(storage, "map").claimed  # no _SUCCESS: nothing claimed, nothing checked

    shard = "shards/s00000/orig/part-00001.parquet"
    storage.write_bytes(shard, storage.read_bytes(shard)[:100])          # truncated
    storage.delete(markers.marker_key("generate", "s00001.orig"))        # unit marker wiped
    check = verify.check_stage(storage, "generate")
    assert [str(d) for d in check.damage] == [
        "_markers/generate/s00001.orig.json: completion marker missing (unit generate/s00001.orig)",
        f"{shard}: 100 bytes, the manifest says {table.column('bytes')[1].as_py()} (unit generate/s00000.orig)"]
    assert check.units == ["generate/s00000.orig", "generate/s00001.orig"]
    assert not verify.stage_intact(storage, "generate")
    assert verify.stage_intact(storage, "train")  # no manifest: _SUCCESS is all there is


def test_deep_check_finds_same_size_corruption(storage):
    finished_generate(storage)
    shard = "shards/s00001/orig/part-00000.parquet"
    data = bytearray(storage.read_bytes(shard))
    data[len(data) // 2] ^= 0xFF
    storage.write_bytes(shard, bytes(data))
    assert verify.check_stage(storage, "generate").ok  # sizes agree
    deep = verify.check_stage(storage, "generate", deep=True)
    assert [d.key for d in deep.damage] == [shard] and "sha256" in deep.damage[0].problem


def test_deep_check_reads_in_parallel_and_bounded(local_uri):
    """Each read waits until as many reads as the check may run are in flight (the first to wait gives
    up after a deadline): a serial check never has a second one in flight, an unbounded one more."""
    storage = Storage.from_uri(local_uri)
    table = write_dataset(storage, SCENES, n_frames=12, n_variants=1, seed=1, frames_per_part=1)
    storage.write_json(success_key("generate"), {"stage": "generate"})
    for scene in SCENES:
        storage.write_json(markers.marker_key("generate", f"{scene}.orig"), {"unit": f"generate/{scene}.orig"})
    assert table.num_rows > 2 * verify.DEEP_READ_THREADS
    read, lock = storage.read_blocks, threading.Condition()
    state = {"in_flight": 0, "most": 0, "reads": 0, "go": False}

    def counted_read(key):
        with lock:
            state["in_flight"] += 1
            state["reads"] += 1
            state["most"] = max(state["most"], state["in_flight"])
            state["go"] |= state["in_flight"] >= verify.DEEP_READ_THREADS
            lock.notify_all()
            # Not `state["go"] |= not wait_for(...)`: that reads "go" before waiting and would write the
            # stale False back over the True another read set meanwhile, so a later read waited 10 s.
            if not lock.wait_for(lambda: state["go"], timeout=10):
                state["go"] = True
        try:
            return iter(list(read(key)))  # the whole read inside the count
        finally:
            with lock:
                state["in_flight"] -= 1

    storage.read_blocks = counted_read
    check = verify.check_stage(storage, "generate", deep=True)
    assert check.ok and state["reads"] == table.num_rows
    assert state["most"] == verify.DEEP_READ_THREADS, state


def test_verify_command_prints_units_and_exit_code(local_uri, capsys):
    storage = Storage.from_uri(local_uri).child("run")
    finished_generate(storage)
    assert main(["verify", storage.uri_of("")]) == 0
    assert "generate  ok: 4 objects intact" in capsys.readouterr().out
    storage.delete("shards/s00001/orig/part-00001.parquet")
    assert main(["verify", storage.uri_of(""), "--deep"]) == 1
    out = capsys.readouterr().out
    assert "shards/s00001/orig/part-00001.parquet: missing (unit generate/s00001.orig)" in out
    assert "a rerun redoes generate/s00001.orig" in out
    # The run named by its config instead of its folder.
    assert main(["verify", "demo", "--set", f"run.storage={local_uri}", "--set", "run.name=run"]) == 1
    assert "a rerun redoes generate/s00001.orig" in capsys.readouterr().out
    assert main(["verify", storage.uri_of("nothing-here")]) == 2


def test_training_names_the_broken_shard_its_unit_and_the_repair(local_uri):
    storage = Storage.from_uri(local_uri)
    table = finished_generate(storage)
    shard = "shards/s00001/orig/part-00000.parquet"
    storage.write_bytes(shard, storage.read_bytes(shard)[:100])
    index = train_data.index_from_manifest(table)
    plan = train_data.epoch_plan(index, seed=0, epoch=0, world_size=1, rank=0, shuffle_window=4)
    with pytest.raises(train_data.ShardUnreadable) as info:
        list(train_data.iterate_batches(storage, index, plan, batch_size=4))
    message = str(info.value)
    assert message.startswith(storage.uri_of(shard) + ": cannot read this Parquet shard (ArrowInvalid")
    assert "written by unit generate/s00001.orig" in message and "--stages generate,train" in message
