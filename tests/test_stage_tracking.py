"""MLflow the way its users see it, on one tiny pipeline run with the default local store: `map` and
`generate` each get one run with the distribution of their units' numbers; a resumed pipeline appends to
the same stage runs (one per stage, no step twice); the MLflow UI, served by a real `mlflow server` from
that store, shows every stage run, the training curves and the plots in a real (headless) Chromium.
On a copy of the run: deleted train, finetune and evaluate outputs and a deleted model version are
found by `marepo verify` and `marepo status` and redone by a plain rerun."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
from mlflow.tracking import MlflowClient

from browser import Browser
from mlflow_pages import SHOTS as SHOT_NAMES, capture_pages
from conftest import SESSION_DIR
from orchestration.cli import main
from orchestration.pipeline import run_pipeline
from orchestration.tracking import PIPELINE_RECORD_KEY
from pipelines.store.run_config import STAGES
from orchestration.runtime import tracking_uri_for
from orchestration.services import MlflowServer
from pipeline_helpers import TINY, set_args
from pipelines.store import manifest as manifest_lib
from pipelines.config import load_config
from pipelines.store.storage import Storage

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SHOTS = REPO / "bench_out" / "mlflow-ui"  # screenshots (gitignored); docs/img/ holds the ones the docs show
REDONE_UNIT = "s00000.flip"
# The tiny world with a third scene: s00002 is the training's validation scene (pose-error plots).
# Four epochs, validated after each, so that the curves the UI draws have more than one point.
OVERRIDES = [*TINY, "synth.scenes=3", "train.val_scenes=[s00002]", "train.val_every_epochs=1",
             "regressor.optim.epochs=4", "train.system_metrics_interval_s=1"]


def _stage_runs(mlc: MlflowClient, parent_id: str) -> dict[str, list]:
    parent = mlc.get_run(parent_id)
    children = mlc.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'")
    out: dict[str, list] = {}
    for run in children:
        out.setdefault(run.data.tags["marepo.stage"], []).append(run)
    return out


@pytest.fixture(scope="module")
def tracked(tmp_path_factory, ray_cluster):
    """``map, generate``; then what a killed driver leaves (one generate unit interrupted); then the
    whole pipeline again: map skipped, the unit redone, train, finetune and evaluate run."""
    os.environ.pop("MLFLOW_TRACKING_URI", None)
    world = SESSION_DIR / "tiny-world-3"
    assert main(["synth", "demo", *set_args([*OVERRIDES, f"run.dataset={world}"])]) == 0
    root = tmp_path_factory.mktemp("tracked-runs")
    cfg = load_config("demo", [*OVERRIDES, f"run.dataset={world}", f"run.storage={root}"])
    first = run_pipeline(cfg, ["map", "generate"])
    assert first.ok, first.summary()
    run_storage = Storage.from_uri(str(root)).child("demo")
    mlc = MlflowClient(first.tracking_uri)
    before = {stage: runs[0] for stage, runs in _stage_runs(mlc, first.mlflow_run_id).items()}
    marker = run_storage.read_json(f"_markers/generate/{REDONE_UNIT}.json")
    run_storage.delete(f"_markers/generate/{REDONE_UNIT}.json")
    run_storage.delete("generate/_SUCCESS")
    run_storage.write_json(f"_running/generate/{REDONE_UNIT}.json", {"attempt": 1, "unit": f"generate/{REDONE_UNIT}"})
    second = run_pipeline(cfg)
    assert second.ok, second.summary()
    return SimpleNamespace(cfg=cfg, root=root, storage=run_storage, first=first, second=second, mlc=mlc,
                           before=before, marker=marker)


def test_one_sqlite_store_per_storage_root_and_one_run_per_stage_after_a_resume(tracked):
    first, second, mlc = tracked.first, tracked.second, tracked.mlc
    assert first.tracking_uri == f"sqlite:///{tracked.root / 'mlflow.db'}" == tracking_uri_for(tracked.cfg, tracked.storage)
    assert [o.status for o in second.outcomes] == ["skipped", "ran", "ran", "ran", "ran"], second.summary()
    assert second.mlflow_run_id == first.mlflow_run_id == tracked.storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"]
    runs = _stage_runs(mlc, first.mlflow_run_id)
    assert sorted(runs) == sorted(STAGES) and all(len(r) == 1 for r in runs.values())
    assert {s: r.info.run_id for s, r in tracked.before.items()} == {s: runs[s][0].info.run_id for s in ("map", "generate")}
    for stage, (run,) in runs.items():
        assert run.info.status == "FINISHED", stage
        assert run.data.tags["mlflow.source.git.commit"] and run.data.tags["mlflow.user"], stage
        for key in run.data.metrics:
            steps = [m.step for m in mlc.get_metric_history(run.info.run_id, key)]
            assert len(steps) == len(set(steps)), (stage, key)  # no step logged twice
    train = runs["train"][0].data.metrics
    assert "val_median_t_m" in train and "train_loss" in train and "system/cpu_utilization_percentage" in train


def test_map_and_generate_runs_hold_their_distributions_and_the_resume_appends(tracked, tmp_path):
    mlc, run_storage, cfg = tracked.mlc, tracked.storage, tracked.cfg
    map_run, gen_run = (mlc.get_run(tracked.before[s].info.run_id) for s in ("map", "generate"))
    # map: 5 heads (both directions of the two training scenes, orig of the evaluation scene).
    heads = [run_storage.read_json(k) for k in run_storage.list("heads/") if k.endswith(".json")]
    ratios = sorted(h["quality"]["inlier_ratio"] for h in heads)
    m = map_run.data.metrics
    assert m["units_total"] == 5 == m["units_done_now"] == len(heads) and m["units_failed"] == 0
    assert (m["inlier_ratio_min"], m["inlier_ratio_median"], m["inlier_ratio_max"]) == \
        pytest.approx((ratios[0], ratios[2], ratios[-1]))
    assert m["mapping_s_min"] > 0 and "own_scan_median_t_m_median" in m
    assert {"quality/histograms.png", "problems.json", "config.yaml"} <= _artifacts(mlc, map_run.info.run_id)
    assert map_run.data.tags["marepo.detail.heads"] == run_storage.uri_of("heads")
    assert map_run.data.tags["marepo.problem_units"] == "none"
    # Map was done before the second invocation: it logged once.
    assert [p.step for p in mlc.get_metric_history(map_run.info.run_id, "units_total")] == [0]

    # generate, first invocation: the numbers agree with the manifest the trainer reads.
    manifest = manifest_lib.read_manifest(run_storage, "generate").to_pylist()
    g = tracked.before["generate"].data.metrics
    assert g["samples"] == sum(r["rows"] for r in manifest) and g["shards"] == len(manifest)
    assert g["bytes_per_sample"] == pytest.approx(sum(r["bytes"] for r in manifest) / g["samples"])
    assert g["variants"] == cfg.generate.variants and g["samples_per_s_per_worker_min"] > 0
    assert g["units_redone"] == 0

    # Second invocation: the interrupted unit was redone and logged into the same run at the next step.
    history = {key: [p.step for p in mlc.get_metric_history(gen_run.info.run_id, key)] for key in gen_run.data.metrics}
    assert history["units_redone"] == [0, 1]
    assert gen_run.data.metrics["units_redone"] == 1 and gen_run.data.metrics["units_done_now"] == 1
    assert gen_run.data.metrics["samples"] == g["samples"]
    assert run_storage.read_json(f"_markers/generate/{REDONE_UNIT}.json")["rows"] == tracked.marker["rows"]
    with open(mlc.download_artifacts(gen_run.info.run_id, "problems.json", str(tmp_path))) as f:
        problems = json.load(f)
    assert problems["redone"] == {f"generate/{REDONE_UNIT}": "interrupted"} and problems["step"] == 1


def _artifacts(mlc: MlflowClient, run_id: str, path: str | None = None) -> set[str]:
    out = set()
    for item in mlc.list_artifacts(run_id, path):
        out |= _artifacts(mlc, run_id, item.path) if item.is_dir else {item.path}
    return out


def test_mlflow_ui_shows_every_stage_run_the_training_curves_and_plots(tracked, tmp_path):
    """The pages docs/tracking.md shows (tests/mlflow_pages.py; scripts/mlflow_screenshots.py makes the
    docs' copies), on the server `marepo ui` starts: the store and its artifact folder."""
    mlc = tracked.mlc
    with MlflowServer(tracked.first.tracking_uri, str(tracked.root / "mlartifacts"), log_dir=tmp_path) as server, \
            Browser(tmp_path / "chromium-profile") as page:
        shots = capture_pages(page, server.tracking_uri, mlc, tracked.first.mlflow_run_id, SHOTS)
    assert sorted(shots) == sorted(SHOT_NAMES) and all(path.stat().st_size > 10_000 for path in shots.values())


def test_a_rerun_redoes_deleted_train_finetune_and_evaluate_outputs_and_registry_entry(tracked, tmp_path, capsys):
    root = tmp_path / "runs"
    shutil.copytree(tracked.root, root)  # the run and its SQLite store: the fixture's run stays as it is
    storage = Storage.from_uri(str(root)).child("demo")
    argv = ["run", "demo", *set_args([*OVERRIDES, f"run.dataset={tracked.cfg.run.dataset}", f"run.storage={root}"])]
    status = ["status", "demo", *set_args([*OVERRIDES, f"run.dataset={tracked.cfg.run.dataset}",
                                           f"run.storage={root}"]), "--json"]
    assert main(["verify", storage.uri_of("")]) == 0
    assert "not checked" not in capsys.readouterr().out  # the registry entry was checked too
    deleted = {"train/regressor/regressor.pt": "train/model", "finetune/s00001/regressor.pt": "finetune/s00001",
               "eval/report.json": "evaluate/report", "eval/poses/marepo/s00001.txt": "evaluate/s00001"}
    before = {key: storage.read_bytes(key) for key in deleted}
    for key in deleted:
        storage.delete(key)
    assert main(["verify", storage.uri_of("")]) == 1
    out = capsys.readouterr().out
    assert all(f"{key}: missing (unit {unit})" in out for key, unit in deleted.items()), out
    assert main(status) == 0
    report = {st["stage"]: st for st in json.loads(capsys.readouterr().out)["stages"]}
    assert [s for s in STAGES if report[s]["success"]] == ["map", "generate"]
    assert all(report[s]["damaged"] for s in ("train", "finetune", "evaluate"))

    assert main(argv) == 0
    assert "ran: train, finetune, evaluate; skipped as already done: map, generate" in capsys.readouterr().out
    # The final model is rebuilt from the final checkpoint: the same bytes, no training rerun.
    assert storage.read_bytes("train/regressor/regressor.pt") == before["train/regressor/regressor.pt"]
    assert all(storage.exists(key) for key in deleted)
    assert main(["verify", storage.uri_of("")]) == 0
    capsys.readouterr()

    # A deleted model version: found by verify, re-registered by the rerun (nothing else redone).
    trained = storage.read_json("train/_SUCCESS")
    mlc = MlflowClient(f"sqlite:///{root / 'mlflow.db'}")
    mlc.delete_model_version(trained["registered_model"], trained["model_version"])
    assert main(["verify", storage.uri_of("")]) == 1
    assert f"models:/{trained['registered_model']}/{trained['model_version']}: not in the registry" in \
        capsys.readouterr().out
    assert main(argv) == 0
    assert "ran: train; skipped as already done: map, generate, finetune, evaluate" in capsys.readouterr().out
    assert storage.read_json("train/_SUCCESS")["model_version"] != trained["model_version"]
    assert main(["verify", storage.uri_of("")]) == 0


