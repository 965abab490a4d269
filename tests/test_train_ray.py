"""Stage ``train`` on a real local Ray (2 CPU workers, DDP over gloo), the real S3 server and MLflow.

Three fits in all (Ray Train start-up costs ~10 s each):

* ``crashed_fit``: shards on S3; a worker exits (``os._exit``) in the middle of an epoch on the first
  attempt. Checks: training converged (validation error far below an untrained model's), the replicas
  stayed bit-identical, it resumed from a checkpoint, one continuous MLflow history, the artifacts and
  the registered model, no credentials in params or artifacts, the model is the checkpoint of the lowest
  validation error (``train.select`` best_val, the default with validation scenes).
* ``test_best_validation_checkpoint_survives_a_crash``: injected validation scores (best in the middle),
  one checkpoint kept, a worker crash after a worse one: the best is still the model.
* ``test_killed_driver_rerun_resumes``: a driver process is SIGKILLed after the first checkpoint; the
  same call again finishes the same MLflow run from that checkpoint.
"""

import io
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import mlflow.artifacts
import pytest
import torch
import yaml

from marepo.config import from_dict, to_dict
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import load_marepo_regressor
from orchestration import registry, tracking
from orchestration.train_runner import checkpoint_dir_name, latest_checkpoint, mlflow_record_key, run_train
from pipelines.stages import train_data
from pipelines.config import PipelineConfig
from pipelines.store.storage import Storage
from pipelines.stages.train import SCORE, WorkerEnv, parameter_digest, validate
from tests.train_helpers import write_dataset

pytestmark = pytest.mark.slow

SCENES = [f"s{i:05d}" for i in range(10)]
VAL_SCENES = SCENES[-2:]
EPOCHS = 12
STEPS_PER_EPOCH = 8  # 8 training scenes x 30 frames = 120 per worker, 16 a step: 7 full + 1 partial
# Measured (docs/benchmarks/train.md): median validation rotation error of the untrained model
# 128-148 deg over seeds, after these 12 epochs 40-75 deg. The thresholds sit between, with margin.
UNTRAINED_MIN_R_DEG = 110.0
TRAINED_MAX_R_DEG = 95.0


def _config(storage_uri: str, tracking_uri: str, **train) -> PipelineConfig:
    return from_dict(PipelineConfig, {
        "run": {"name": "t", "storage": storage_uri},
        "mlflow": {"tracking_uri": tracking_uri, "experiment": "train-tests",
                   "registered_model_name": f"reg-{uuid.uuid4().hex[:6]}"},
        "regressor": {"d_model": 32, "nhead": 4, "nlayers": 3, "groups": 3,
                      "optim": {"epochs": EPOCHS, "batch_size": 32, "max_lr": 5e-3}},
        "train": {"num_workers": 2, "use_gpu": False, "cpus_per_worker": 1, "val_scenes": VAL_SCENES,
                  "val_every_epochs": 4, "log_every_steps": 5, "num_to_keep": 2, "max_failures": 2,
                  "health_check_interval_s": 0.2, "shuffle_window": 64, "system_metrics_interval_s": 1.0,
                  **train},
    })


@pytest.fixture(scope="module")
def tracking_uri(tmp_path_factory):
    """One SQLite store for the module (its schema creation takes seconds); each fit has its own parent."""
    return f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"


def _parent(tracking_uri: str) -> str:
    return tracking.start_stage_run(tracking_uri, "train-tests", None, "pipeline", {"run": {"name": "t"}})


@pytest.fixture(scope="module")
def crashed_fit(ray_cluster, s3_server, tmp_path_factory, tracking_uri):
    tmp = tmp_path_factory.mktemp("crashed")
    cfg = _config(f"s3://{s3_server.bucket}/train-{uuid.uuid4().hex[:8]}", tracking_uri)
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    index = train_data.index_from_manifest(write_dataset(run_storage, SCENES, 30, 2, seed=0))
    parent = _parent(tracking_uri)
    flag = tmp / "crashed.flag"
    crash_step = 5 * STEPS_PER_EPOCH + 4  # in the middle of epoch 6 (checkpoints at each epoch end)
    t0 = time.monotonic()
    location = run_train(cfg, parent_run_id=parent, tracking_uri=tracking_uri,
                         fault_injection={"rank": 1, "step": crash_step, "flag": str(flag)})
    return {"cfg": cfg, "storage": run_storage, "index": index, "tracking_uri": tracking_uri, "parent": parent,
            "flag": flag, "crash_step": crash_step, "location": location, "seconds": time.monotonic() - t0}


def _train_runs(mlc, parent):
    runs = mlc.search_runs([mlc.get_run(parent).info.experiment_id],
                           f"tags.mlflow.parentRunId = '{parent}' and tags.`marepo.stage` = 'train'")
    return runs


def test_training_converges_below_an_untrained_model(crashed_fit):
    storage, cfg = crashed_fit["storage"], crashed_fit["cfg"]
    val_index = train_data.subset(crashed_fit["index"], set(VAL_SCENES), keep=True)
    torch.manual_seed(0)
    untrained = validate(MarepoRegressor(cfg.regressor), storage, val_index, WorkerEnv(), 8)["average"]
    # What the training learned: its last checkpoint (the model is the best-validated one, which scores
    # translation only and may be an earlier step).
    last = latest_checkpoint(storage, cfg.train)
    end = MarepoRegressor(cfg.regressor)
    end.load_state_dict(torch.load(io_bytes(storage.read_bytes(f"{last['key']}/state.pt")), weights_only=True)["model"])
    assert untrained["median_r_deg"] > UNTRAINED_MIN_R_DEG
    assert validate(end, storage, val_index, WorkerEnv(), 8)["average"]["median_r_deg"] < TRAINED_MAX_R_DEG
    summary = storage.read_json("train/_SUCCESS")
    assert summary["epochs"] == EPOCHS and summary["global_step"] == EPOCHS * STEPS_PER_EPOCH
    # The model validated here gives the numbers recorded for it (the job validated in DDP batches of its
    # own: float sums may differ in the last digits).
    model = load_marepo_regressor(io_bytes(storage.read_bytes("train/regressor/regressor.pt")))
    trained = validate(model, storage, val_index, WorkerEnv(), 8)["average"]
    assert summary["validation"]["median_r_deg"] == pytest.approx(trained["median_r_deg"], abs=1e-3)
    assert summary["selection"]["val_median_t_m"] == pytest.approx(trained["median_t_m"], abs=1e-4)


def io_bytes(data: bytes):
    return io.BytesIO(data)


def test_ddp_replicas_stay_identical(crashed_fit):
    meta = latest_checkpoint(crashed_fit["storage"], crashed_fit["cfg"].train)
    state = torch.load(io_bytes(crashed_fit["storage"].read_bytes(f"{meta['key']}/state.pt")), weights_only=True)
    digests = state["replica_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    # ... and they are digests of the trained weights, not of some constant.
    model = MarepoRegressor(crashed_fit["cfg"].regressor)
    model.load_state_dict(state["model"])
    assert parameter_digest(model) == digests[0]


def test_worker_crash_resumes_from_checkpoint_with_one_mlflow_history(crashed_fit):
    assert crashed_fit["flag"].exists(), "the injected worker exit did not happen"
    mlc = tracking.client(crashed_fit["tracking_uri"])
    runs = _train_runs(mlc, crashed_fit["parent"])
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert crashed_fit["storage"].read_json(mlflow_record_key(crashed_fit["cfg"].train))["mlflow_run_id"] == run.info.run_id
    resumed = mlc.get_metric_history(run.info.run_id, "resumed_from_step")
    # Resumed from an epoch-end checkpoint before the crash, not from scratch.
    assert len(resumed) == 1
    assert 0 < resumed[0].value <= crashed_fit["crash_step"] and resumed[0].value % STEPS_PER_EPOCH == 0
    total = EPOCHS * STEPS_PER_EPOCH
    expected = sorted(set(range(5, total + 1, 5)) | set(range(STEPS_PER_EPOCH, total + 1, STEPS_PER_EPOCH)))
    for key in ("train_loss", "lr", "samples_per_s", "train_t_2", "train_r_2"):
        steps = [m.step for m in mlc.get_metric_history(run.info.run_id, key)]
        assert sorted(steps) == expected, key  # every step once: no gap, no duplicate after the replay
    # select best_val: the start (step 0) and every checkpoint (each epoch end) validated, once each.
    val_steps = [m.step for m in mlc.get_metric_history(run.info.run_id, "val_median_r_deg")]
    assert sorted(val_steps) == [e * STEPS_PER_EPOCH for e in range(EPOCHS + 1)]


def test_checkpoints_carry_the_run_and_num_to_keep_holds(crashed_fit):
    storage, tcfg = crashed_fit["storage"], crashed_fit["cfg"].train
    run_id = storage.read_json(mlflow_record_key(tcfg))["mlflow_run_id"]
    folders = {k.rsplit("/", 1)[0] for k in storage.list("train/regressor/checkpoint_") if k.endswith("meta.json")}
    # num_to_keep=2 best by validation and the latest; Ray Train may leave one uncommitted checkpoint of
    # the crashed attempt behind.
    assert 2 <= len(folders) <= 4
    meta = latest_checkpoint(storage, tcfg)
    assert meta["global_step"] == EPOCHS * STEPS_PER_EPOCH and meta["epoch"] == EPOCHS
    assert meta["mlflow_run_id"] == run_id


def _selected(run_storage: Storage, mlc, run_id: str) -> int:
    """The selected step, checked to agree everywhere it is recorded; the model is that checkpoint's."""
    summary = run_storage.read_json("train/_SUCCESS")["selection"]
    run = mlc.get_run(run_id)
    assert run.data.tags["marepo.select"] == summary["select"] == "best_val"
    assert int(run.data.tags["marepo.selected_step"]) == summary["global_step"]
    assert float(run.data.tags["marepo.selected_val_median_t_m"]) == pytest.approx(summary["val_median_t_m"], rel=1e-5)
    state = torch.load(io_bytes(run_storage.read_bytes(
        f"train/regressor/{checkpoint_dir_name(summary['global_step'])}/state.pt")), weights_only=True)
    model = load_marepo_regressor(io_bytes(run_storage.read_bytes("train/regressor/regressor.pt")))
    chosen = MarepoRegressor(model.cfg)
    chosen.load_state_dict(state["model"])
    assert parameter_digest(model) == parameter_digest(chosen)
    return summary["global_step"]


def test_the_model_is_the_checkpoint_of_the_lowest_validation_error(crashed_fit):
    mlc = tracking.client(crashed_fit["tracking_uri"])
    run_id = _train_runs(mlc, crashed_fit["parent"])[0].info.run_id
    history = {m.step: m.value for m in mlc.get_metric_history(run_id, SCORE)}
    best = min(history.values())
    assert _selected(crashed_fit["storage"], mlc, run_id) == max(s for s, v in history.items() if v == best)


def test_artifacts_registry_and_no_credentials(crashed_fit, s3_server):
    mlc = tracking.client(crashed_fit["tracking_uri"])
    run = _train_runs(mlc, crashed_fit["parent"])[0]
    artifacts = {a.path for folder in ("", "plots", "checkpoint", "validation")
                 for a in mlc.list_artifacts(run.info.run_id, folder or None)}
    for path in ("config.yaml", "plots/curves.png", "plots/error_cdf.png", "plots/trajectories.png",
                 "checkpoint/regressor.pt", "validation/validation.json"):
        assert path in artifacts
    name = crashed_fit["cfg"].mlflow.registered_model_name
    versions = mlc.search_model_versions(f"name = '{name}'")
    assert [v.run_id for v in versions] == [run.info.run_id]
    model_uri = mlc.get_model_version_download_uri(name, versions[0].version)
    requirements = Path(mlflow.artifacts.download_artifacts(
        artifact_uri=f"{model_uri}/requirements.txt", dst_path=str(crashed_fit["flag"].parent),
        tracking_uri=crashed_fit["tracking_uri"])).read_text().split()
    assert f"torch=={torch.__version__.split('+')[0]}" in requirements
    assert any(r.startswith("marepo-scale==") for r in requirements)
    # The registry holds a signature and an input example; every training points `candidate` at its model.
    assert str(mlc.get_model_version_by_alias(name, registry.CANDIDATE).version) == str(versions[0].version)
    info = mlflow.models.Model.load(mlflow.artifacts.download_artifacts(
        artifact_uri=f"{model_uri}/MLmodel", dst_path=str(crashed_fit["flag"].parent),
        tracking_uri=crashed_fit["tracking_uri"]))
    assert [s.name for s in info.signature.inputs.inputs] == ["sc_b3hw", "K_b33", "mask_b1hw", "map_mean_b3"]
    assert info.saved_input_example_info is not None
    assert versions[0].tags["marepo.dataset_digest"] == run.data.tags["marepo.dataset_digest"]
    # System metrics of rank 0's machine beside the training curves; source tags on a create_run run.
    assert "system/cpu_utilization_percentage" in run.data.metrics and "system/system_memory_usage_megabytes" in \
        run.data.metrics
    assert run.data.tags["mlflow.source.git.commit"] and run.data.tags["mlflow.user"]
    assert run.inputs.dataset_inputs and run.inputs.dataset_inputs[0].dataset.digest == \
        run.data.tags["marepo.dataset_digest"]
    assert run.data.params["train.num_workers"] == "2" and run.data.params["regressor.d_model"] == "32"
    secret = s3_server.env()["AWS_SECRET_ACCESS_KEY"]
    key_id = s3_server.env()["AWS_ACCESS_KEY_ID"]
    config_text = Path(mlc.download_artifacts(run.info.run_id, "config.yaml", str(crashed_fit["flag"].parent))).read_text()
    for value in list(run.data.params.values()) + [config_text]:
        assert secret not in value and key_id not in value


def test_best_validation_checkpoint_survives_a_crash(ray_cluster, tmp_path, tracking_uri):
    cfg = _config(str(tmp_path / "runs"), tracking_uri, num_to_keep=1)
    cfg.ray.address = ray_cluster.get_runtime_context().gcs_address
    cfg.regressor.optim.epochs = 4
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    write_dataset(run_storage, SCENES, 30, 1, seed=2)
    steps = STEPS_PER_EPOCH
    # The best after epoch 2; epoch 3 worse (the latest when the worker dies in epoch 4), epoch 4 worse still.
    scores = {0: 0.9, steps: 0.5, 2 * steps: 0.3, 3 * steps: 0.6, 4 * steps: 0.7}
    flag = tmp_path / "crashed.flag"
    parent = _parent(tracking_uri)
    run_train(cfg, parent_run_id=parent, tracking_uri=tracking_uri,
              fault_injection={"rank": 0, "step": 3 * steps + 2, "flag": str(flag), "val_t_m": scores})
    assert flag.exists(), "the injected worker exit did not happen"
    mlc = tracking.client(tracking_uri)
    run_id = _train_runs(mlc, parent)[0].info.run_id
    assert _selected(run_storage, mlc, run_id) == 2 * steps
    assert run_storage.read_json("train/_SUCCESS")["selection"]["val_median_t_m"] == 0.3
    # Ray Train kept the best (one) and the latest: the others were deleted by score, not by age.
    kept = {run_storage.read_json(k)["global_step"] for k in run_storage.list("train/regressor/checkpoint_")
            if k.endswith("/meta.json")}
    assert {2 * steps, 4 * steps} <= kept and not {0, steps} & kept


def _driver_script(cfg: PipelineConfig, parent: str, tracking_uri: str, tmp: Path) -> Path:
    (tmp / "cfg.yaml").write_text(yaml.safe_dump(to_dict(cfg)))
    script = tmp / "driver.py"
    script.write_text(
        "import sys, yaml\n"
        "from pipelines.config import config_from_dict\n"
        "from orchestration.train_runner import run_train\n"
        f"cfg = config_from_dict(yaml.safe_load(open({str(tmp / 'cfg.yaml')!r})))\n"
        f"run_train(cfg, parent_run_id={parent!r}, tracking_uri={tracking_uri!r})\n")
    return script


def test_killed_driver_rerun_resumes(ray_cluster, tmp_path, tracking_uri):
    # One worker: resuming after a lost driver does not depend on DDP (crashed_fit covers 2 workers).
    cfg = _config(str(tmp_path / "runs"), tracking_uri, val_scenes=[], checkpoint_every_steps=3, num_workers=1)
    cfg.ray.address = ray_cluster.get_runtime_context().gcs_address
    cfg.regressor.optim.epochs = 3
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    write_dataset(run_storage, SCENES[:4], 24, 1, seed=1)
    parent = _parent(tracking_uri)
    script = _driver_script(cfg, parent, tracking_uri, tmp_path)
    root = Path(__file__).resolve().parents[1]
    driver = subprocess.Popen([sys.executable, str(script)], cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 600  # generous: a loaded 2-core machine is slow to start Ray Train
        while latest_checkpoint(run_storage, cfg.train) is None:
            assert driver.poll() is None, "the driver ended before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within 600 s"
            time.sleep(0.2)
        first = latest_checkpoint(run_storage, cfg.train)
    finally:
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
    assert not run_storage.exists("train/_SUCCESS")
    run_id = run_storage.read_json(mlflow_record_key(cfg.train))["mlflow_run_id"]
    assert first["mlflow_run_id"] == run_id

    run_train(cfg, parent_run_id=parent, tracking_uri=tracking_uri)

    mlc = tracking.client(tracking_uri)
    runs = _train_runs(mlc, parent)
    assert [r.info.run_id for r in runs] == [run_id]
    resumed = [m.value for m in mlc.get_metric_history(run_id, "resumed_from_step")]
    assert resumed and min(resumed) >= first["global_step"] > 0
    steps = [m.step for m in mlc.get_metric_history(run_id, "train_loss")]
    assert len(steps) == len(set(steps)) and max(steps) == run_storage.read_json("train/_SUCCESS")["global_step"]
    # Idempotent: a finished stage is not run again (no new checkpoint, MLflow run or summary).
    before = (run_storage.read_bytes("train/_SUCCESS"), run_storage.list("train/"))
    run_train(cfg, parent_run_id=parent, tracking_uri=tracking_uri)
    assert (run_storage.read_bytes("train/_SUCCESS"), run_storage.list("train/")) == before
    assert [r.info.run_id for r in _train_runs(mlc, parent)] == [run_id]
