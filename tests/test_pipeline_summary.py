"""The run summary: quarantined units with their root problem and "fix, then rerun"; "rerun" only where
a rerun helps; Ray's retries shown per stage."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from orchestration.run_summary import PipelineResult, StageOutcome, mlflow_open_hint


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


def test_the_mlflow_ui_hint_runs_without_an_activated_venv():
    """The printed command names the mlflow beside this Python (the venv's), which exists and runs."""
    hint = mlflow_open_hint("sqlite:////tmp/x/mlflow.db")
    command = hint.removeprefix("view with: ").split()[0]
    assert command == str(Path(sys.executable).parent / "mlflow")
    assert subprocess.run([command, "--version"], capture_output=True, text=True, check=True).stdout.strip()
