"""``marepo status`` is consistent the moment a driver is known dead: its running units and an
interrupted ``train`` show as interrupted, without an ETA; ``--json`` survives a closed pipe; it plans
from the run's saved config and refuses a run folder that holds nothing."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from marepo.config import to_dict
from orchestration.cli import main

from orchestration.run_status import pipeline_status
from pipelines.store import dataset_source, markers
from pipelines.store.dataset_source import RunDatasets
from pipelines.store.listing import Listing, ObjectInfo
from pipelines.config import load_config
from pipelines.store.driver_lease import LEASE_KEY
from pipelines.store.status import format_status
from pipelines.store.storage import Storage
from tests.train_helpers import write_dataset

REPO = Path(__file__).resolve().parents[1]


def _gone_pid() -> int:
    """The pid of a process of this host that has exited."""
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def _setup(tmp_path):
    root, data = tmp_path / "runs", tmp_path / "data"
    data.mkdir()
    overrides = [f"run.storage={root}", f"run.dataset={data}", "run.eval_scenes=[]"]
    cfg = load_config("demo", overrides)
    storage = Storage.from_uri(root).child(cfg.run.name)
    storage.write_bytes("config.yaml", yaml.safe_dump(to_dict(cfg)).encode())
    now = time.time()
    # One finished generate unit (so there is a rate), one with a fresh heartbeat of a live process,
    # and train started (its MLflow record written, no checkpoint yet).
    storage.write_json(markers.marker_key("generate", "s00000.orig"), {
        "fingerprint": "f", "parts": {}, "objects": [], "rows": 3, "attempt": 1,
        "timings": {"started": now - 20, "finished": now - 10, "seconds": 10}})
    storage.write_json(markers.running_key("generate", "s00000.flip"), {
        "unit": "generate/s00000.flip", "attempt": 1, "host": socket.gethostname(), "pid": os.getpid(),
        "started": now - 5, "heartbeat": now, "heartbeat_s": 10})
    storage.write_json(f"train/{cfg.train.name}/mlflow_run.json", {"mlflow_run_id": "r"})
    return cfg, storage, overrides


def _lease(storage, pid: int) -> None:
    now = time.time()
    storage.write_json(LEASE_KEY, {"token": "t", "host": socket.gethostname(), "pid": pid,
                                   "started": now - 30, "heartbeat": now})


def _stages(report) -> dict:
    return {st["stage"]: st for st in report["stages"]}


def test_units_and_train_of_a_dead_driver_are_interrupted_without_eta(tmp_path):
    cfg, storage, _ = _setup(tmp_path)
    _lease(storage, os.getpid())  # a live driver: its units run, the ETA is shown
    stages = _stages(pipeline_status(cfg, storage))
    assert stages["generate"]["units"]["s00000.flip"]["state"] == "running"
    assert stages["generate"]["eta_s"] is not None and stages["generate"]["eta_s"] > 0
    assert stages["train"]["units"]["train"]["state"] == "running"

    _lease(storage, _gone_pid())  # the driver's process is gone (fresh heartbeat notwithstanding)
    report = pipeline_status(cfg, storage)
    stages = _stages(report)
    assert report["driver"]["state"] == "dead"
    assert stages["generate"]["units"]["s00000.flip"]["state"] == "interrupted"
    assert stages["generate"]["counts"]["running"] == 0 and stages["generate"]["eta_s"] is None
    assert stages["train"]["units"]["train"]["state"] == "interrupted" and stages["train"]["eta_s"] is None
    line = next(l for l in format_status(report).splitlines() if l.startswith("generate"))
    assert line.split()[-2:] == ["-", "no"]
    # The dataset folder is empty: status still reports the run, and says why it knows no expected units.
    assert "the dataset cannot be listed" in report["dataset_problem"]
    assert format_status(report).splitlines()[2].startswith("dataset: expected units unknown")


def test_status_plans_from_the_listing_saved_with_the_run_and_never_lists_the_dataset(tmp_path, monkeypatch):
    cfg, storage, _ = _setup(tmp_path)
    datasets = RunDatasets(cfg.run)
    names = ["poses.txt", "intrinsics.txt", "seq0/frame_00000.jpg", "seq1/frame_00000.jpg"]  # Map-free scenes
    datasets.main.__dict__["listing"] = Listing.of({f"{s}/{n}": ObjectInfo(1, "v")
                                                    for s in ("s00000", "s00001") for n in names})
    datasets.save(storage)

    def refused(*args, **kwargs):
        raise AssertionError("marepo status listed the dataset")

    monkeypatch.setattr(dataset_source, "list_objects", refused)
    # Nor does it read the saved listing (1 M keys at paper size): the saved scenes suffice.
    monkeypatch.setattr(dataset_source, "read_saved_listing", refused)
    report = pipeline_status(cfg, storage)
    assert "dataset_problem" not in report and "dataset_note" not in report
    stages = _stages(report)
    assert sorted(stages["map"]["units"]) == ["s00000.flip", "s00000.orig", "s00001.flip", "s00001.orig"]
    assert stages["map"]["counts"]["pending"] == 4
    assert stages["generate"]["counts"]["done"] == 1 and stages["generate"]["total"] == 4
    # A run folder without a saved listing (stages run without `marepo run`) lists it, and says so.
    storage.delete(dataset_source.SCENES_KEY)
    with pytest.raises(AssertionError, match="listed the dataset"):
        pipeline_status(cfg, storage)


def test_a_unit_whose_worker_is_gone_is_interrupted_and_a_claimed_stage_with_work_left_is_not_complete(tmp_path):
    cfg, storage, _ = _setup(tmp_path)
    record = storage.read_json(markers.running_key("generate", "s00000.flip"))
    storage.write_json(markers.running_key("generate", "s00000.flip"), {**record, "pid": _gone_pid()})
    storage.write_json("generate/_SUCCESS", {"stage": "generate"})
    stages = _stages(pipeline_status(cfg, storage))
    assert stages["generate"]["units"]["s00000.flip"]["state"] == "interrupted"
    assert not stages["generate"]["success"]  # a _SUCCESS with a unit left to do is not "complete"


def test_status_json_survives_a_closed_pipe(tmp_path):
    _, _, overrides = _setup(tmp_path)
    sets = [a for o in overrides for a in ("--set", o)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "orchestration.cli", "status", "demo", *sets, "--json"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the report is written, as with `| head -0`
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0, err
    assert "Traceback" not in err and "BrokenPipeError" not in err


def test_damage_after_a_stage_finished_shows_as_pending_and_not_complete(tmp_path):
    cfg, storage, _ = _setup(tmp_path)
    storage.delete(markers.running_key("generate", "s00000.flip"))
    write_dataset(storage, ["s00000"], n_frames=2, n_variants=1, seed=0)
    storage.write_json("generate/_SUCCESS", {"stage": "generate"})
    stages = _stages(pipeline_status(cfg, storage))
    assert stages["generate"]["success"] and "damaged" not in stages["generate"]
    storage.write_bytes("shards/s00000/orig/part-00000.parquet", b"truncated")
    report = pipeline_status(cfg, storage)
    gen = _stages(report)["generate"]
    assert not gen["success"] and gen["units"]["s00000.orig"]["state"] == "pending"
    assert gen["counts"]["pending"] == 1 and gen["counts"]["done"] == 0
    assert "generate: shards/s00000/orig/part-00000.parquet: 9 bytes, the manifest says" in format_status(report)


def test_status_plans_from_the_runs_saved_config_and_says_so(tmp_path, capsys):
    cfg, storage, overrides = _setup(tmp_path)
    # The run was made with one training scene; the preset given to status (run.train_scenes unset) would
    # plan every scene of the dataset folder, of which there is another.
    for scene in ("s00000", "s00001"):
        (tmp_path / "data" / scene).mkdir()
        for name in ("poses.txt", "intrinsics.txt"):
            (tmp_path / "data" / scene / name).write_text("")
    saved = to_dict(cfg)
    saved["run"]["train_scenes"] = ["s00000"]
    storage.write_bytes("config.yaml", yaml.safe_dump(saved).encode())
    sets = [a for o in overrides for a in ("--set", o)]
    assert main(["status", "demo", *sets, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["config"].startswith(storage.uri_of("config.yaml") + " (the run's saved config; demo differs")
    map_units = _stages(report)["map"]["units"]
    assert sorted(map_units) == ["s00000.flip", "s00000.orig"]
    assert main(["status", "demo", *sets]) == 0
    assert f"config: {storage.uri_of('config.yaml')} (the run's saved config" in capsys.readouterr().out


def test_status_of_a_run_folder_that_does_not_exist_is_an_error(tmp_path, capsys):
    _, _, overrides = _setup(tmp_path)
    sets = [a for o in overrides for a in ("--set", o)]
    assert main(["status", "demo", *sets, "--set", "run.name=no-such-run"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "no-such-run: no such run (nothing stored there); check run.name ('no-such-run')" in captured.err
    assert not (tmp_path / "runs" / "no-such-run").exists()  # status creates nothing


def test_one_unit_stages_show_no_rows_bytes_or_rate(tmp_path):
    """train, finetune and evaluate write no rows: the table shows '-' there, not zeros; generate's
    measured rate is still shown, a unit stage without a finished unit has none."""
    cfg, storage, _ = _setup(tmp_path)
    report = pipeline_status(cfg, storage)
    stages = _stages(report)
    rows = {line.split()[0]: line.split() for line in format_status(report).splitlines()
            if line.split() and line.split()[0] in stages}
    for stage in ("train", "finetune", "evaluate"):
        assert rows[stage][7:10] == ["-", "-", "-"], rows[stage]
        assert stages[stage]["rows"] is None
    assert rows["generate"][7] == "3" and float(rows["generate"][9]) > 0
    # map has no finished unit: no rate measured ('-'), not 0 units/s.
    assert rows["map"][9] == "-" and stages["map"]["units_per_s"] is None, rows["map"]


def test_a_finished_stage_is_shown_from_its_manifest_without_reading_its_markers(tmp_path, monkeypatch):
    cfg, storage, _ = _setup(tmp_path)
    storage.delete(markers.running_key("generate", "s00000.flip"))
    table = write_dataset(storage, ["s00000"], n_frames=2, n_variants=1, seed=0)
    storage.write_json("generate/_SUCCESS", {"stage": "generate"})
    # A unit done after the manifest was written (not in it) is read from its marker.
    storage.write_json(markers.marker_key("generate", "s00001.orig"), {
        "fingerprint": "g", "parts": {}, "objects": [], "rows": 5, "attempt": 1,
        "timings": {"started": time.time() - 9, "finished": time.time() - 1, "seconds": 8}})
    read: list[str] = []
    original = type(storage).read_bytes
    monkeypatch.setattr(type(storage), "read_bytes",
                        lambda self, key, *args, **kwargs: read.append(key) or original(self, key, *args, **kwargs))
    gen = _stages(pipeline_status(cfg, storage))["generate"]
    marker_reads = [key for key in read if key.startswith(f"{markers.MARKERS}/generate/")]
    assert marker_reads == [markers.marker_key("generate", "s00001.orig")], marker_reads
    assert gen["units"]["s00000.orig"]["state"] == gen["units"]["s00001.orig"]["state"] == "done"
    # s00000.orig's rows are its manifest's (2 frames x 2 versions), not the 3 its marker was given.
    assert gen["rows"] == sum(table.column("rows").to_pylist()) + 5 == 4 + 5
