"""Stages ``map`` + ``generate`` on a real local Ray cluster and the real S3 server (SeaweedFS).

A tiny synthetic world (2 scenes x 2 directions, 48x64 frames, tiny heads). One uninterrupted run is
the reference; the fault runs (a worker SIGKILLed mid-unit, a driver SIGKILLed mid-stage, corrupted
objects, a changed config) must end with a dataset identical to it, row for row.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from marepo.ace.encoder import Encoder
from marepo.checkpoints import save_ace_encoder
from marepo.datasets.synth import SynthConfig, generate_dataset
from orchestration import executor
from orchestration.cli import main
from pipeline_helpers import wait_for
from pipelines.store import faults, markers, shards
from pipelines.config import config_from_dict
from pipelines.store.manifest import read_manifest, train_frames
from pipelines.store.status import run_status
from pipelines.store.storage import Storage

pytestmark = pytest.mark.slow

SCENES = ["s00000", "s00001"]
VARIANTS = 2
FRAMES = 5
UNITS = 2 * len(SCENES)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("genworld")
    generate_dataset(SynthConfig(scenes=len(SCENES), frames_per_scan=FRAMES, width=48, height=64, objects=4),
                     "mapfree", root / "data")
    torch.manual_seed(0)
    with open(root / "encoder.pt", "wb") as f:
        save_ace_encoder(Encoder(), f)
    return root


def config_dict(world: Path, storage: str, name: str) -> dict:
    return {
        "run": {"name": name, "storage": storage, "dataset": str(world / "data"), "layout": "mapfree", "seed": 3},
        "preprocess": {"short_side": 48},
        "encoder": {"path": str(world / "encoder.pt")},
        "head": {"width": 32, "num_blocks": 0},
        "mapping": {"buffer_size": 4096, "samples_per_image": 256, "batch_size": 512, "epochs": 2},
        "ransac": {"hypotheses": 16, "max_tries": 200},
        "map": {"num_cpus": 1, "holdout_every": 3},
        "generate": {"variants": VARIANTS, "crop_height": 48, "crop_width": 64, "batch_size": 6,
                     "rows_per_shard": 6, "num_cpus": 1, "device": "cpu"},
    }


def dataset_rows(storage) -> dict:
    """All rows of the run in manifest order, decoded."""
    manifest = read_manifest(storage, "generate")
    table = storage.read_parquet(manifest.column("key").to_pylist())
    return shards.decode_batch(table)


def assert_same_rows(a: dict, b: dict) -> None:
    for key in ("scene", "direction", "frame", "variant"):
        assert list(a[key]) == list(b[key]), key
    for key in ("sc_b3hw", "mask_b1hw", "K_b33", "pose_c2w_b44", "mean_b3"):
        assert np.array_equal(a[key], b[key]), key


def run_both(cfg):
    return executor.run_map(cfg), executor.run_generate(cfg)


@pytest.fixture(scope="module")
def reference(world, ray_cluster, s3_server):
    storage_root = f"s3://{s3_server.bucket}/genpipe-{os.getpid()}"
    cfg = config_from_dict(config_dict(world, storage_root, "reference"))
    run_both(cfg)
    storage = Storage.from_uri(storage_root).child("reference")
    return {"cfg": cfg, "storage": storage, "root": storage_root, "rows": dataset_rows(storage)}


def test_both_stages_complete_with_manifest_matching_the_markers(reference):
    storage = reference["storage"]
    rows = reference["rows"]
    n = len(SCENES) * 2 * FRAMES * (1 + VARIANTS)
    assert len(rows["frame"]) == n
    keys = set(zip(rows["scene"], rows["direction"], rows["frame"], rows["variant"].tolist()))
    assert len(keys) == n  # no duplicates, none lost
    for stage, units in (("map", UNITS), ("generate", UNITS)):
        assert len(storage.list(f"_markers/{stage}/")) == units
        success = storage.read_json(f"{stage}/_SUCCESS")
        assert success["units"] == units and success["quarantined"] == {}
    manifest = read_manifest(storage, "generate")
    from_markers = {}
    for key in storage.list("_markers/generate/"):
        for obj in storage.read_json(key)["objects"]:
            from_markers[obj["key"]] = (obj["rows"], obj["bytes"], obj["sha256"])
    assert {r["key"]: (r["rows"], r["bytes"], r["sha256"]) for r in manifest.to_pylist()} == from_markers
    assert sum(manifest.column("rows").to_pylist()) == n
    frames = train_frames(manifest)
    assert frames.num_rows == len(SCENES) * 2 * FRAMES and set(frames.column("variants").to_pylist()) == {3}
    # The frame index points at the right rows.
    first = frames.to_pylist()[4]
    table = storage.read_parquet(first["key"]).slice(first["row_start"], first["variants"])
    assert set(table.column("frame").to_pylist()) == {first["frame"]}
    # orig serves scan 1 (seq1) and flip serves scan 0 (seq0): both scans' frame ids appear per scene.
    assert json.loads(storage.read_bytes("heads/s00000/flip.json"))["mapping_scan"] == "seq1"
    status = run_status(reference["cfg"], storage)
    for st in status["stages"]:
        if st["stage"] in ("map", "generate"):
            assert st["counts"]["done"] == UNITS and st["total"] == UNITS and st["success"]


def copy_map_outputs(source, target, skip: tuple[str, str] | None = None) -> None:
    """Give a run the reference's heads and map markers (same fingerprints), except unit ``skip``."""
    skipped = {f"heads/{skip[0]}/{skip[1]}.pt", f"heads/{skip[0]}/{skip[1]}.json",
               f"_markers/map/{skip[0]}.{skip[1]}.json"} if skip else set()
    for key in source.list("encoder/") + source.list("heads/") + source.list("_markers/map/"):
        if key not in skipped:
            target.write_bytes(key, source.read_bytes(key))


def test_worker_killed_mid_unit_is_retried_and_rows_are_identical(world, reference, monkeypatch):
    """SIGKILL inside a map unit (after training) and a generate unit (after its first shard): Ray
    retries both on a new worker; the other units run once; the dataset equals the reference."""
    storage = Storage.from_uri(reference["root"]).child("sigkill")
    copy_map_outputs(reference["storage"], storage, skip=("s00001", "orig"))
    monkeypatch.setenv(faults.FAULT_ENV, "generate/s00001.flip@1:after_shard_0,map/s00001.orig@1:after_training")
    cfg = config_from_dict(config_dict(world, reference["root"], "sigkill"))
    run_both(cfg)
    attempts = {k: storage.read_json(k)["attempt"] for k in storage.list("_markers/")}
    killed = {"_markers/generate/s00001.flip.json", "_markers/map/s00001.orig.json"}
    assert len(attempts) == 2 * UNITS
    assert attempts == {k: 2 if k in killed else 1 for k in attempts}
    # Ray's retries are counted where the stage's result is exposed: its _SUCCESS (and StageReport).
    assert storage.read_json("map/_SUCCESS")["retried"] == {"map/s00001.orig": 1}
    assert storage.read_json("generate/_SUCCESS")["retried"] == {"generate/s00001.flip": 1}
    # The retrained head is bit-identical to the reference's (deterministic mapping).
    assert storage.read_bytes("heads/s00001/orig.pt") == reference["storage"].read_bytes("heads/s00001/orig.pt")
    assert_same_rows(dataset_rows(storage), reference["rows"])


def test_driver_killed_mid_run_resumes_only_unfinished_units(world, reference, ray_cluster):
    """The driver runs the stages in a subprocess; one generate worker hangs (SIGSTOP) after its first
    shard, the driver is SIGKILLed once the other units are done; the same command then finishes."""
    storage = Storage.from_uri(reference["root"]).child("driverkill")
    copy_map_outputs(reference["storage"], storage)  # same fingerprints: map has nothing left to do
    cfg_data = config_dict(world, reference["root"], "driverkill")
    cfg_data["ray"] = {"address": ray_cluster.get_runtime_context().gcs_address}
    script = ("import json, sys; from pipelines.config import config_from_dict; from orchestration import executor; "
              "cfg = config_from_dict(json.loads(sys.argv[1])); executor.run_map(cfg); executor.run_generate(cfg)")
    env = {**os.environ, faults.FAULT_ENV: "generate/s00001.orig@1:after_shard_0:stop"}
    driver = subprocess.Popen([sys.executable, "-c", script, json.dumps(cfg_data)], cwd=REPO, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: (len(storage.list("_markers/generate/")) == UNITS - 1
                           and storage.exists("_running/generate/s00001.orig.json")) or driver.poll() is not None,
                  240, "all generate units but the hung one")
        assert driver.poll() is None, driver.stderr.read().decode()[-3000:]
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait()
        driver.stderr.close()
    done_before = set(storage.list("_markers/generate/"))
    assert storage.list("shards/s00001/orig/") == [generate_shard(0)]  # partial data, no marker
    cfg = config_from_dict({k: v for k, v in cfg_data.items() if k != "ray"})
    # Once its heartbeat is stale (here: looked at 2 minutes later), status shows the unit interrupted.
    gen = next(st for st in run_status(cfg, storage, now=time.time() + 120)["stages"] if st["stage"] == "generate")
    assert gen["counts"]["done"] == UNITS - 1 and gen["counts"]["interrupted"] == 1 and not gen["success"]

    map_finished = {k: storage.read_json(k)["timings"]["finished"] for k in storage.list("_markers/map/")}
    executor.run_map(cfg)  # the same command again, in this process
    executor.run_generate(cfg)
    assert {k: storage.read_json(k)["timings"]["finished"] for k in storage.list("_markers/map/")} == map_finished
    markers_after = {k: storage.read_json(k) for k in storage.list("_markers/generate/")}
    assert len(markers_after) == UNITS
    assert {k: m["attempt"] for k, m in markers_after.items()} == {
        **{k: 1 for k in done_before}, "_markers/generate/s00001.orig.json": 2}
    assert_same_rows(dataset_rows(storage), reference["rows"])


def generate_shard(k: int) -> str:
    return f"shards/s00001/orig/part-{k:05d}.parquet"


def test_corrupted_shard_and_marker_are_redone(reference):
    storage, cfg = reference["storage"], reference["cfg"]
    shard = "shards/s00000/orig/part-00001.parquet"
    storage.write_bytes(shard, storage.read_bytes(shard)[:-100])
    storage.write_bytes("_markers/generate/s00001.flip.json", b"{ not json")
    before = {k: storage.read_json(k)["timings"]["finished"] for k in storage.list("_markers/generate/")
              if not k.endswith("s00001.flip.json")}
    executor.run_generate(cfg)
    after = {k: storage.read_json(k)["timings"]["finished"] for k in storage.list("_markers/generate/")}
    redone = {k for k in before if after[k] != before[k]} | {"_markers/generate/s00001.flip.json"}
    assert redone == {"_markers/generate/s00000.orig.json", "_markers/generate/s00001.flip.json"}
    assert_same_rows(dataset_rows(storage), reference["rows"])


def test_config_change_is_detected_and_reported(world, reference):
    data = config_dict(world, reference["root"], "reference")
    data["generate"]["rotation_deg"] = 5.0
    cfg = config_from_dict(data)
    listing = reference["storage"].list("")
    with pytest.raises(markers.FingerprintMismatch, match=r"generate/s00000\.orig: changed config"):
        executor.run_generate(cfg)
    assert reference["storage"].list("") == listing  # nothing rewritten, nothing deleted


def test_status_command_reports_stages_and_failures(world, reference, tmp_path, capsys):
    storage = reference["storage"]
    data = config_dict(world, reference["root"], "reference")
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    storage.write_json("_failures/generate/s00009.orig.json",
                       {"unit": "generate/s00009.orig", "attempts": 3, "quarantined": True,
                        "error": "DatasetError: s00009/poses.txt:4: malformed number 'x'"})
    try:
        assert main(["status", str(path), "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        stages = {st["stage"]: st for st in report["stages"]}
        assert stages["map"]["counts"]["done"] == UNITS and stages["map"]["rows"] == UNITS
        assert stages["generate"]["counts"] == {"done": UNITS, "running": 0, "failed": 0, "quarantined": 1,
                                                "interrupted": 0, "pending": 0}
        assert stages["generate"]["bytes"] == sum(read_manifest(storage, "generate").column("bytes").to_pylist())
        assert main(["status", str(path)]) == 0
        table = capsys.readouterr().out
        assert "generate/s00009.orig (quarantined): DatasetError: s00009/poses.txt:4" in table
    finally:
        storage.delete("_failures/generate/s00009.orig.json")


def test_generate_from_depth_writes_the_same_samples_on_ray_and_resumes(world, reference):
    cfg = config_from_dict(config_dict(world, reference["root"], "from-depth"))
    executor.run_generate_from_depth(cfg)  # no map stage: this run folder has no heads
    storage = Storage.from_uri(reference["root"]).child("from-depth")
    assert storage.list("heads/") == []
    rows, head_rows = dataset_rows(storage), reference["rows"]
    # Same samples as the heads' run (same units, frames, variants, crops), other coordinates.
    for key in ("scene", "direction", "frame", "variant"):
        assert list(rows[key]) == list(head_rows[key]), key
    assert np.array_equal(rows["K_b33"], head_rows["K_b33"])
    assert not np.array_equal(rows["sc_b3hw"], head_rows["sc_b3hw"])
    assert storage.read_json("generate/_SUCCESS")["units"] == UNITS
    markers_before = {k: storage.read_bytes(k) for k in storage.list("_markers/generate/")}
    executor.run_generate_from_depth(cfg)  # a rerun skips every finished unit
    assert {k: storage.read_bytes(k) for k in storage.list("_markers/generate/")} == markers_before
