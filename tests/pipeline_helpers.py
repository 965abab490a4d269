"""The tiny world and the checks shared by the end-to-end pipeline tests (local run, Ray Job)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from conftest import SESSION_DIR
from orchestration.cli import main

# The demo preset shrunk to what two CPU cores finish in seconds per stage: one training scene (two
# heads), no validation scene, one evaluation scene, 8 frames per scan at 120x160; sizes only, never the method (and
# the head formulation fixed).
# How Ray prefixes the lines it forwards from train workers and the train controller: none may reach a
# default (not --verbose) driver console (tests/test_console.py, tests/test_chaos.py).
RAY_WORKER_LINE_PREFIXES = ("(RayTrainWorker", "(TrainController")

TINY: list[str] = [
    "synth.scenes=2", "synth.frames_per_scan=8", "synth.width=120", "synth.height=160",
    "run.eval_scenes=[s00001]", "preprocess.short_side=120",
    "mapping.buffer_size=4096", "mapping.batch_size=512", "mapping.epochs=1", "head.width=64",
    "mapping.head_formulation=flat",  # not auto: a measured choice could differ between a run and its rerun
    "ransac.hypotheses=16",
    "generate.variants=1", "generate.crop_height=120", "generate.crop_width=160",
    "regressor.init=''",  # a fresh regressor: the preset's shipped start is tested on its own (test_infra)
    "train.val_scenes=[]",  # no validation room (the demo's s00005 is not rendered here)
    "regressor.optim.epochs=1", "regressor.optim.finetune_epochs=1",
    "evaluate.max_frames=4",
]


def set_args(overrides: list[str]) -> list[str]:
    """``["a=1", "b=2"]`` -> ``["--set", "a=1", "--set", "b=2"]``."""
    return [arg for item in overrides for arg in ("--set", item)]


def tiny_world() -> Path:
    """The tiny synthetic dataset, rendered once per test session (``marepo synth`` skips done scenes)."""
    out = SESSION_DIR / "tiny-world"
    assert main(["synth", "demo", *set_args([*TINY, f"run.dataset={out}"])]) == 0
    return out


def marker_snapshot(run_storage) -> dict[str, bytes]:
    """Every completion record of the run (unit markers and stage ``_SUCCESS`` files) by key: a rerun
    that redoes nothing leaves this identical."""
    keys = [k for k in run_storage.list("") if k.startswith("_markers/") or k.endswith("/_SUCCESS")]
    return {key: run_storage.read_bytes(key) for key in keys}


def assert_pipeline_outputs(run_storage, summary: str) -> None:
    """The run folder holds every stage's outputs and the summary shows the evaluation table."""
    for stage_folder in ("map", "generate", "train", "finetune", "eval"):
        assert run_storage.exists(f"{stage_folder}/_SUCCESS"), stage_folder
    assert run_storage.list("heads/") and run_storage.list("shards/")
    assert run_storage.exists("generate/manifest.parquet")
    assert not run_storage.list("_failures/")
    report = json.loads(run_storage.read_bytes("eval/report.json"))
    table = run_storage.read_bytes("eval/table.md").decode()
    assert table.strip() and table.strip() in summary
    assert report  # per-scene and averaged metrics are checked by the evaluate stage's own tests


def wait_for(predicate, timeout_s: float, what: str):
    """Poll ``predicate`` until it returns something truthy (returned) or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s}s waiting for {what}")
