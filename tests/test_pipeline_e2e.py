"""`marepo run` end to end on the tiny world: storage on the real S3 server, MLflow on a real
`mlflow server`, all five stages; then a rerun that does nothing, and a changed config that is refused."""

from __future__ import annotations

import json
import os

import pytest
import yaml
from mlflow.tracking import MlflowClient

from marepo.config import ConfigError
from orchestration.cli import main
from orchestration.pipeline import run_pipeline
from orchestration.tracking import PIPELINE_RECORD_KEY
from pipeline_helpers import TINY, assert_pipeline_outputs, marker_snapshot, set_args, tiny_world
from pipelines.store import faults
from pipelines.config import load_config
from pipelines.store.manifest import read_manifest
from pipelines.store.run_config import STAGES, RunConfigMismatch, check_and_write_config
from pipelines.store.storage import Storage


def test_changed_output_settings_are_refused_with_the_changed_keys(local_uri):
    run_storage = Storage.from_uri(local_uri).child("demo")
    cfg = load_config("demo")
    assert check_and_write_config(run_storage, cfg, force=False) == []
    # Placement may change between invocations of one run (local first, then on a cluster).
    moved = load_config("demo", ["ray.num_cpus=1", "map.num_cpus=2", "mlflow.experiment=elsewhere"])
    assert check_and_write_config(run_storage, moved, force=False) == []
    run_storage.write_bytes("_markers/map/s00000.orig.json", b"{}")  # the run has produced something
    changed = load_config("demo", ["run.seed=7", "generate.variants=3"])
    try:
        check_and_write_config(run_storage, changed, force=False)
    except RunConfigMismatch as exc:
        message = str(exc)
    else:
        raise AssertionError("a changed seed and variant count must be refused")
    assert "run.seed: 0 -> 7" in message and "generate.variants:" in message and "--force" in message
    saved = yaml.safe_load(run_storage.read_bytes("config.yaml"))
    assert saved["run"]["seed"] == 0  # the refused config was not written
    assert check_and_write_config(run_storage, changed, force=True) == [
        f"generate.variants: {cfg.generate.variants!r} -> 3", "run.seed: 0 -> 7"]
    assert yaml.safe_load(run_storage.read_bytes("config.yaml"))["run"]["seed"] == 7



def test_a_setting_added_since_the_run_was_made_is_no_change_at_its_default(local_uri):
    """A run folder made by a version without a setting continues when the setting is at its default
    (the behaviour from before it), and is refused when it is set to something else."""
    run_storage = Storage.from_uri(local_uri).child("demo")
    cfg = load_config("demo")
    check_and_write_config(run_storage, cfg, force=False)
    saved = yaml.safe_load(run_storage.read_bytes("config.yaml"))
    del saved["train"]["scenes"], saved["train"]["select"]  # as an older version wrote it
    run_storage.write_bytes("config.yaml", yaml.safe_dump(saved).encode())
    run_storage.write_bytes("_markers/map/s00000.orig.json", b"{}")  # the run has produced something
    assert check_and_write_config(run_storage, cfg, force=False) == []
    run_storage.write_bytes("config.yaml", yaml.safe_dump(saved).encode())
    other = load_config("demo", ["train.select=last"])
    with pytest.raises(RunConfigMismatch, match=r"train.select: '<absent>' -> 'last'"):
        check_and_write_config(run_storage, other, force=False)

def test_missing_eval_scenes_are_refused_before_anything_runs(local_uri):
    cfg = load_config("demo", ["run.eval_scenes=[]", f"run.storage={local_uri}"])
    with pytest.raises(ConfigError, match=r"run.eval_scenes: empty"):
        run_pipeline(cfg)
    assert not Storage.from_uri(local_uri).list("")  # not even config.yaml was written


@pytest.mark.slow
def test_pipeline_on_s3_and_mlflow_server(s3_uri, mlflow_server, ray_cluster, capsys, monkeypatch):
    dataset = tiny_world()
    overrides = set_args([*TINY, f"run.dataset={dataset}"])
    argv = ["run", "demo", *overrides, "--storage", s3_uri, "--mlflow-uri", mlflow_server.tracking_uri]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert f"ran: {', '.join(STAGES)}; skipped as already done: nothing" in first
    assert "Ray: not started" not in first
    run_storage = Storage.from_uri(s3_uri).child("demo")
    assert_pipeline_outputs(run_storage, first)
    assert yaml.safe_load(run_storage.read_bytes("config.yaml"))["run"]["dataset"] == str(dataset)
    # What precision auto meant here: printed once, in config.yaml's head, in every unit record, the
    # evaluation report and the pipeline run's params.
    precisions = load_config("demo", overrides[1::2]).resolved_precisions()
    assert f"# precision of mapping on the driver's machine: {precisions['mapping']}\n" in \
        run_storage.read_bytes("config.yaml").decode()
    map_markers = [k for k in run_storage.list("_markers/map/") if k.endswith(".json")]
    assert map_markers and all(run_storage.read_json(k)["info"]["precision"] == precisions["mapping"]
                               for k in map_markers)
    assert run_storage.read_json("eval/report.json")["precision"] == precisions["evaluate"]

    mlc = MlflowClient(mlflow_server.tracking_uri)
    parent_id = run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"]
    parent = mlc.get_run(parent_id)
    assert {k: v for k, v in parent.data.params.items() if k.startswith("resolved_precision.")} == \
        {f"resolved_precision.{k}": v for k, v in precisions.items()}
    assert parent.info.status == "FINISHED"
    assert all(parent.data.tags[f"marepo.stage.{s}"] == "ran" for s in STAGES)
    children = mlc.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'")
    # One run per stage (map and generate too), each with the source tags create_run alone would lack.
    assert sorted(c.data.tags.get("marepo.stage") for c in children) == sorted(STAGES)
    assert all(c.data.tags.get("mlflow.source.git.commit") for c in children)
    secret = os.environ["AWS_SECRET_ACCESS_KEY"]
    assert not any(secret in value for value in parent.data.params.values())

    assert main(["status", "demo", *overrides, "--storage", s3_uri, "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert [st["stage"] for st in status["stages"]] == list(STAGES)
    assert all(st["success"] and st["counts"]["done"] == st["total"] > 0 for st in status["stages"])

    before = marker_snapshot(run_storage)
    assert main(argv) == 0
    second = capsys.readouterr().out
    assert f"ran: nothing; skipped as already done: {', '.join(STAGES)}" in second
    assert "Ray: not started (no stage that runs on Ray had work)" in second  # verified, skipped, no Ray needed
    assert marker_snapshot(run_storage) == before  # nothing rewritten
    assert run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"] == parent_id  # same parent run
    assert mlc.get_run(parent_id).info.status == "FINISHED"

    # A changed output-determining setting is refused before anything runs, with the key named.
    assert main([*argv, "--set", "run.seed=1"]) == 2
    assert "run.seed: 0 -> 1" in capsys.readouterr().err


    # Damage after the stages finished: a truncated shard, a wiped unit marker. The plain rerun finds
    # both (the _SUCCESS is checked against the manifest) and redoes exactly those two units, under the
    # same MLflow pipeline run; the dataset is row-identical to the undamaged one.
    rows_before = _dataset_table(run_storage)
    shard = run_storage.list("shards/s00000/orig/")[0]
    run_storage.write_bytes(shard, run_storage.read_bytes(shard)[:100])
    run_storage.delete("_markers/generate/s00000.flip.json")
    run_arg = run_storage.uri_of("")
    assert main(["verify", run_arg]) == 1
    assert "a rerun redoes generate/s00000.flip, generate/s00000.orig" in capsys.readouterr().out
    # The redo of one unit loses its worker once (SIGKILL after its first shard): Ray retries it, and
    # the retry is in the summary and on the pipeline's MLflow run.
    monkeypatch.setenv(faults.FAULT_ENV, "generate/s00000.orig@1:after_shard_0")
    assert main([*argv, "--stages", "map,generate"]) == 0
    monkeypatch.delenv(faults.FAULT_ENV)
    third = capsys.readouterr().out
    assert "ran: generate; skipped as already done: map" in third
    assert "1 unit(s) retried by Ray after a worker died or the unit raised: generate/s00000.orig (1x)" in third
    assert mlc.get_run(parent_id).data.metrics["units_retried.generate"] == 1
    after = marker_snapshot(run_storage)
    changed = {k for k in after if after[k] != before.get(k)}
    assert changed == {"_markers/generate/s00000.orig.json", "_markers/generate/s00000.flip.json",
                       "generate/_SUCCESS"}
    assert _dataset_table(run_storage).equals(rows_before)
    assert run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"] == parent_id
    assert main(["verify", run_arg, "--deep"]) == 0


def _dataset_table(run_storage):
    return run_storage.read_parquet(read_manifest(run_storage, "generate").column("key").to_pylist())
