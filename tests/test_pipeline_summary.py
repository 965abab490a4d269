"""The run summary: quarantined units with their root problem and "fix, then rerun"; "rerun" only where
a rerun helps; Ray's retries shown per stage."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from orchestration import pipeline
from orchestration.executor import AllQuarantined, StageReport, _finish
from orchestration.run_summary import PipelineResult, StageOutcome, mlflow_open_hint
from pipelines.store.storage import Storage


def _summary(outcomes: list[StageOutcome]) -> str:
    return PipelineResult("demo", "/runs/demo", "abc", outcomes, "sqlite:///x.db", "marepo", "run-id", "", "").summary()


ROOT = "DatasetError: /data/s00002/poses.txt:46: qw qx qy qz tx ty tz: NaN or Inf value"


def test_quarantine_says_fix_the_dataset_and_names_the_root_problem():
    text = _summary([StageOutcome("map", "incomplete", failures=[f"map/s00002.orig (quarantined, 1 attempts): {ROOT}"]),
                     StageOutcome("generate", "ran", retried={"generate/s00000.flip": 1, "generate/s00001.orig": 2})])
    assert f"unit map/s00002.orig (quarantined, 1 attempts): {ROOT}" in text
    assert "QUARANTINED: 1 unit(s) have bad input" in text and "fix the dataset" in text
    assert "rerun the same command" not in text  # it would quarantine them again
    assert "2 unit(s) retried by Ray after a worker died or the unit raised: generate/s00000.flip (1x), " \
           "generate/s00001.orig (2x)" in text


def test_crash_and_damage_say_rerun_and_bad_settings_say_fix_first():
    damaged = StageOutcome("train", "failed", error="TrainingFailedError: ... ShardUnreadable: /runs/demo/shards/x: ...")
    crashed = _summary([StageOutcome("generate", "skipped"), damaged])
    assert "rerun the same command to continue run 'demo'" in crashed  # the rerun checks generate first
    train_only = _summary([damaged])
    assert "rerun with generate among --stages" in train_only and "rerun the same command" not in train_only
    refused = _summary([StageOutcome("generate", "failed", error="FingerprintMismatch: results exist for ...")])
    assert "fix the cause named in its error, then rerun" in refused and "rerun the same command" not in refused
    both = _summary([StageOutcome("map", "incomplete", failures=[
        f"map/s00002.orig (quarantined, 1 attempts): {ROOT}", "map/s00003.orig (failed, 3 attempts): WorkerCrashedError"])])
    assert "QUARANTINED" in both and "rerun the same command" in both


def test_a_stage_whose_units_were_all_quarantined_is_not_complete(local_uri):
    storage = Storage.from_uri(local_uri)
    (storage.root / "_running" / "map").mkdir(parents=True)  # left empty by the quarantined unit
    report = StageReport("map", quarantined={"map/s00002.orig": ROOT})
    with pytest.raises(AllQuarantined) as info:
        _finish(storage, "map", [], report, "heads")
    assert str(info.value) == f"stage map: 0 heads, 1 quarantined (record {storage.uri_of('_failures/map/s00002.orig.json')})"
    assert storage.list("") == []  # no _SUCCESS, no manifest, no empty _running folder
    assert not (storage.root / "_running").exists()
    report.quarantined["map/s00003.orig"] = ROOT
    with pytest.raises(AllQuarantined, match=r"0 heads, 2 quarantined \(records under .*_failures/map\)"):
        _finish(storage, "map", [], report, "heads")
    text = _summary([StageOutcome("map", "failed", error=f"AllQuarantined: {info.value}",
                                  failures=[f"map/s00002.orig (quarantined, 1 attempts): {ROOT}"]),
                     StageOutcome("generate", "not run", error="stage map did not complete")])
    assert "AllQuarantined: stage map: 0 heads, 1 quarantined (record " in text
    assert "QUARANTINED: 1 unit(s)" in text and "PIPELINE STOPPED at map: fix the cause" in text
    assert "rerun the same command" not in text  # it would quarantine them again


def test_the_mlflow_ui_hint_runs_without_an_activated_venv():
    """The printed command is `marepo ui <store folder>`, naming the marepo beside this Python (the
    venv's), which exists and runs; a server's hint is its experiment's runs page."""
    hint = mlflow_open_hint("sqlite:////tmp/x/mlflow.db")
    command, sub, folder = hint.removeprefix("view with: ").split()
    assert (command, sub, folder) == (str(Path(sys.executable).parent / "marepo"), "ui", "/tmp/x")
    assert subprocess.run([command, "ui", "--help"], capture_output=True).returncode == 0
    assert mlflow_open_hint("http://127.0.0.1:5000", "7") == (
        "open http://127.0.0.1:5000/#/experiments/7/runs?workflowType=machine_learning"
        "&orderByKey=tags.%60mlflow.runName%60&orderByAsc=true")


def test_a_stage_that_mapped_some_heads_and_quarantined_others_counts_as_ran(local_uri, monkeypatch):
    """The summary's "ran:" counts what did work: map finished 2 units in this call and quarantined 3
    (as the executor records them: markers, failure records, no _SUCCESS); a stage with nothing new
    is neither "ran" nor "incomplete (worked)"."""
    storage = Storage.from_uri(local_uri)

    def map_two_quarantine_three(cfg, ctx):
        for scene in ("s00000", "s00001"):  # create-only, as markers.run_unit writes them
            ctx.run_storage.create_json(f"_markers/map/{scene}.orig.json", {"unit": f"map/{scene}.orig"})
        for scene in ("s00002", "s00003", "s00004"):
            ctx.run_storage.write_json(f"_failures/map/{scene}.orig.json",
                                       {"unit": f"map/{scene}.orig", "attempts": 1, "quarantined": True,
                                        "error": ROOT})
        return "heads/"

    monkeypatch.setitem(pipeline.STAGE_RUNNERS, "map", map_two_quarantine_three)
    ctx = pipeline.StageContext(storage, "", "", False, None, None)
    outcome = pipeline._run_one("map", None, ctx)
    assert (outcome.status, outcome.worked, len(outcome.failures)) == ("incomplete", True, 3)
    text = _summary([outcome, StageOutcome("generate", "not run")])
    assert "ran: map (incomplete); skipped as already done: nothing" in text
    assert "QUARANTINED: 3 unit(s)" in text
    again = pipeline._run_one("map", None, ctx)  # the same records again: nothing new was done
    assert (again.status, again.worked) == ("incomplete", False)
    assert "ran: nothing;" in _summary([again])
