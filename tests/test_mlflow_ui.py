"""A storage root's MLflow store opens on its runs wherever it lies: artifacts are stored relative to the
root (``mlflow-artifacts:/``), so a copied root, the original deleted, reads and serves its own; ``marepo
ui`` opens the experiment's training-runs table with every stage run a row (headless Chromium)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from browser import Browser
from orchestration import tracking
from orchestration.services import free_ports
from pipelines.config import load_config
from pipelines.store.storage import Storage
from pipeline_helpers import TINY

REPO = Path(__file__).resolve().parents[1]
SHOTS = REPO / "bench_out" / "mlflow-ui"  # screenshots (gitignored); scripts/mlflow_screenshots.py makes docs/img/
STAGES = ("map", "generate", "train")
PLOT = b"\x89PNG\r\n\x1a\n" + b"marepo test artifact" * 10


def _finished_root(root: Path) -> dict[str, str]:
    """What a pipeline run leaves in MLflow, logged by the pipeline's own functions: the parent run and
    one child per stage, each with an artifact, all finished. Returns run ids by stage."""
    cfg = load_config("demo", [*TINY, f"run.storage={root}"])
    tracking_uri, parent = tracking.open_pipeline_run(cfg, Storage.from_uri(str(root)).child("demo"), "fp", False)
    runs = {"pipeline": parent}
    for stage in STAGES:
        runs[stage] = tracking.start_stage_run(tracking_uri, cfg.mlflow.experiment, parent, stage, cfg)
        tracking.log_artifact_bytes(tracking_uri, runs[stage], PLOT, "plots/curves.png")
        tracking.finish_run(tracking_uri, runs[stage])
    tracking.finish_run(tracking_uri, parent)
    return runs


def test_a_copied_storage_root_reads_its_own_artifacts(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    runs = _finished_root(tmp_path / "runs")
    assert (tmp_path / "runs" / "mlartifacts" / runs["train"] / "artifacts" / "plots" / "curves.png").is_file()
    shutil.copytree(tmp_path / "runs", tmp_path / "moved")
    shutil.rmtree(tmp_path / "runs")
    mlc = tracking.client(f"sqlite:///{tmp_path / 'moved' / 'mlflow.db'}")
    exp = mlc.get_experiment(mlc.get_run(runs["train"]).info.experiment_id)
    assert exp.artifact_location == "mlflow-artifacts:/"
    out = Path(mlc.download_artifacts(runs["train"], "plots/curves.png", str(tmp_path / "out")))
    assert out.read_bytes() == PLOT


def _start_ui(store: Path, log: Path) -> tuple[subprocess.Popen, str]:
    """``marepo ui STORE`` as a user starts it; returns the process and the address it prints."""
    port = free_ports(1)[0]
    process = subprocess.Popen([sys.executable, "-m", "orchestration.cli", "ui", str(store), "--port", str(port)],
                               stdout=log.open("w"), stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    deadline = time.monotonic() + 180
    while "Ctrl-C stops" not in log.read_text():
        assert process.poll() is None, log.read_text()
        assert time.monotonic() < deadline, f"marepo ui printed no address in 180 s: {log.read_text()}"
        time.sleep(0.2)  # polling the log for the line, with a deadline
    url = next(line.strip() for line in log.read_text().splitlines() if "/#/experiments/" in line)
    return process, url


@pytest.mark.slow
def test_marepo_ui_of_a_moved_root_opens_the_training_runs_and_serves_its_artifacts(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    runs = _finished_root(tmp_path / "runs")
    shutil.copytree(tmp_path / "runs", tmp_path / "moved")
    shutil.rmtree(tmp_path / "runs")
    process, url = _start_ui(tmp_path / "moved", tmp_path / "ui.log")
    try:
        server = url.split("/#/")[0]
        query = f"run_uuid={runs['train']}&path=plots/curves.png"
        with urllib.request.urlopen(f"{server}/get-artifact?{query}", timeout=60) as response:
            assert response.read() == PLOT  # what the UI's artifact view fetches, from the copy
        mlc = tracking.client(f"sqlite:///{tmp_path / 'moved' / 'mlflow.db'}")
        names = [mlc.get_run(run_id).info.run_name for run_id in runs.values()]
        with Browser(tmp_path / "chromium-profile") as page:
            page.goto(url)
            # Every stage run is a row of the runs table, without unfolding the pipeline's run.
            text = page.wait_for_text([*names, "Model training", "Run Name", "4 matching runs"], timeout_s=150)
            assert "Send your first trace" not in text and "Evaluations" not in text and "undefined" not in text
            page.screenshot(SHOTS / "marepo-ui-runs.png")
            rows = page.evaluate("Array.from(document.querySelectorAll('[role=row]')).map(r => r.innerText)")
            assert all(any(name in row for row in rows) for name in names), json.dumps(rows)[:2000]
    finally:
        os.killpg(process.pid, signal.SIGINT)
        process.wait(timeout=60)
    assert "stopped." in (tmp_path / "ui.log").read_text()
