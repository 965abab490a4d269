"""The unit protocol on both storage backends: markers, fingerprints, corruption, failures, quarantine."""

import json
from functools import partial

import pytest

from marepo.datasets import DatasetError, Problem
from pipelines.store import markers
from pipelines.store.storage import Storage
from pipelines.store.units import Fingerprint, StageDef, Unit, UnitResult, parse_unit_name, unit_name


def _write_parts(unit: Unit, storage, attempt: int, calls: list, fail: str = "") -> UnitResult:
    """A stage function: two deterministic objects per unit; optionally raises."""
    calls.append((unit.key, attempt))
    if fail == "dataset":
        raise DatasetError([Problem(f"{unit.scene}/poses.txt", 3, "malformed number 'x'"),
                            Problem(f"{unit.scene}/seq1/frame_00009.jpg", None, "unreadable image")])
    if fail == "boom":
        raise RuntimeError("boom")
    objects = [markers.put(storage, f"out/{unit.name}/part-{k}.bin", f"{unit.key}:{k}".encode() * 10)
               for k in range(2)]
    return UnitResult(objects=objects, rows=20)


def _stage(calls: list, fail: str = "") -> StageDef:
    return StageDef(name="toy", run=partial(_write_parts, calls=calls, fail=fail),
                    outputs=lambda u: [f"out/{u.name}/"], num_cpus=1, num_gpus=0, max_retries=0,
                    quarantine_on=(DatasetError,))


def _unit(scene="s1", direction="orig", config="c1") -> Unit:
    return Unit("toy", scene, direction, Fingerprint({"config": config, "code": "v1", "seed": "0"}))


def test_unit_names_and_directions():
    assert unit_name("s00001", "flip") == "s00001.flip"
    assert parse_unit_name("mapfree_s00001.orig") == ("mapfree_s00001", "orig")
    assert _unit().key == "toy/s1.orig"
    with pytest.raises(ValueError, match="direction"):
        unit_name("s1", "sideways")


def test_marker_written_after_data_and_unit_is_done(storage):
    calls = []
    unit = _unit()
    summary = markers.run_unit(_stage(calls), unit, storage)
    assert summary["status"] == "done" and summary["rows"] == 20 and summary["attempt"] == 1
    marker = storage.read_json(markers.marker_key("toy", unit.name))
    assert marker["fingerprint"] == unit.fingerprint.value and marker["rows"] == 20
    assert [o["key"] for o in marker["objects"]] == ["out/s1.orig/part-0.bin", "out/s1.orig/part-1.bin"]
    assert marker["bytes"] == sum(storage.size(o["key"]) for o in marker["objects"])
    assert not storage.exists(markers.running_key("toy", unit.name))
    assert markers.is_done(storage, "toy", unit.name, unit.fingerprint)
    assert markers.inspect_unit(storage, unit, [f"out/{unit.name}/"]) == ("done", "")


@pytest.mark.parametrize("damage", ["truncate_object", "delete_object", "bad_json", "flip_byte"])
def test_damaged_unit_is_detected_and_cleaned(storage, damage):
    calls = []
    unit = _unit()
    markers.run_unit(_stage(calls), unit, storage)
    key = "out/s1.orig/part-1.bin"
    data = storage.read_bytes(key)
    if damage == "truncate_object":
        storage.write_bytes(key, data[:-3])
    elif damage == "delete_object":
        storage.delete(key)
    elif damage == "flip_byte":
        storage.write_bytes(key, bytes([data[0] ^ 1]) + data[1:])
    else:
        storage.write_bytes(markers.marker_key("toy", unit.name), b'{"fingerprint": ')
    verify = "checksum" if damage == "flip_byte" else "size"
    if damage == "flip_byte":  # same size: only the checksum check sees it
        assert markers.inspect_unit(storage, unit, ["out/s1.orig/"], verify="size") == ("done", "")
    state, why = markers.inspect_unit(storage, unit, ["out/s1.orig/"], verify=verify)
    assert state == "pending" and why
    assert not storage.exists(markers.marker_key("toy", unit.name))
    assert storage.list("out/s1.orig/") == []
    markers.run_unit(_stage(calls), unit, storage)
    assert storage.read_bytes(key) == data
    assert markers.inspect_unit(storage, unit, ["out/s1.orig/"], verify="checksum") == ("done", "")


def test_fingerprint_mismatch_is_reported_never_reused(storage):
    calls = []
    markers.run_unit(_stage(calls), _unit(config="c1"), storage)
    changed = _unit(config="c2")
    with pytest.raises(markers.FingerprintMismatch, match=r"toy/s1\.orig: changed config"):
        markers.inspect_unit(storage, changed, ["out/s1.orig/"])
    with pytest.raises(markers.FingerprintMismatch):
        markers.is_done(storage, "toy", changed.name, changed.fingerprint)
    assert storage.exists(markers.marker_key("toy", "s1.orig"))  # nothing was touched
    state, why = markers.inspect_unit(storage, changed, ["out/s1.orig/"], force=True)
    assert state == "pending" and "config" in why
    assert storage.list("out/") == [] and not storage.exists(markers.marker_key("toy", "s1.orig"))


def test_failures_are_recorded_and_bad_input_quarantined(local_uri):
    storage = Storage.from_uri(local_uri)
    calls = []
    unit = _unit()
    with pytest.raises(RuntimeError, match="boom"):
        markers.run_unit(_stage(calls, fail="boom"), unit, storage)
    with pytest.raises(RuntimeError, match="boom"):
        markers.run_unit(_stage(calls, fail="boom"), unit, storage)
    record = storage.read_json(markers.failure_key("toy", unit.name))
    assert record["attempts"] == 2 and not record["quarantined"] and record["error"] == "RuntimeError: boom"
    assert len(record["tracebacks"]) == 2 and "Traceback" in record["tracebacks"][0]["traceback"]
    assert calls == [("toy/s1.orig", 1), ("toy/s1.orig", 2)]

    bad = _unit(scene="s2")
    summary = markers.run_unit(_stage(calls, fail="dataset"), bad, storage)
    assert summary["status"] == "quarantined" and "poses.txt:3" in summary["reason"]
    record = json.loads(storage.read_bytes(markers.failure_key("toy", bad.name)))
    # The reason is the root problem (the first), not the traceback's last line (the last problem).
    assert record["quarantined"] and record["error"] == "DatasetError: s2/poses.txt:3: malformed number 'x' (+1 more)"
    assert summary["reason"] == record["error"]
    assert not storage.exists(markers.marker_key("toy", bad.name))

    # A retry that succeeds keeps counting attempts and ends with a marker.
    summary = markers.run_unit(_stage(calls), unit, storage)
    assert summary["attempt"] == 3
    assert storage.read_json(markers.marker_key("toy", unit.name))["attempt"] == 3
