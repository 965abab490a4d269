"""Stage ``train`` on Ray Train: a ``TorchTrainer`` running :func:`pipelines.stages.train.train_worker` on
every DDP rank (gloo on CPU, NCCL on GPU), tracked in MLflow, resumable at two levels.

* A failed worker: Ray Train replaces the worker group (``FailureConfig(max_failures)``) and every rank
  restarts from the last reported checkpoint (``ray.train.get_checkpoint``). A crash may repeat the
  steps since that checkpoint; the MLflow logger skips steps it already holds, so curves continue
  without forks or duplicated points.
* A dead driver: rerunning the same command finds the same Ray Train run (same name and storage path:
  Train V2 reloads its checkpoint list from storage), the newest complete checkpoint on storage
  (``meta.json`` holds its state's sha256; it wins if Ray's list is older, as after a driver killed
  between an upload and the list update) and the same MLflow run (its id is recorded under
  ``train/<name>/mlflow_run.json`` before training starts and carried in every checkpoint).

The layout under ``<run>/train/`` is in docs/architecture.md ("Run layout on storage").
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import ray.train
import ray.train.torch
import torch
import torch.distributed as dist
from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig
from ray.train.torch import TorchConfig, TorchTrainer

from marepo.config import to_dict
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import save_marepo_regressor
from orchestration import registry, tracking
from orchestration.runtime import init_ray, tracking_uri_for
from orchestration.train_follow import MetricFollower
from pipelines.config import PipelineConfig, config_from_dict
from pipelines.stages import plots
from pipelines.stages.train import TrainConfig, WorkerEnv, load_state, per_worker_batch, train_worker
from pipelines.stages.train_init import (TrainingStart, claim_training, is_trained, load_init, read_init_bytes,
                                         training_start)
from pipelines.stages.train_data import index_from_manifest, steps_per_epoch, subset
from pipelines.stages.train_progress import TrainProgress
from pipelines.store import faults, markers
from pipelines.store import manifest as manifest_lib
from pipelines.store.run_config import train_prefix
from pipelines.store.shards import decode_batch
from pipelines.store.storage import Storage

log = logging.getLogger(__name__)

STAGE = "train"
HEALTH_CHECK_ENV = "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S"


def mlflow_record_key(train_cfg: TrainConfig) -> str:
    return f"{train_prefix(train_cfg)}/mlflow_run.json"


def model_key(train_cfg: TrainConfig) -> str:
    return f"{train_prefix(train_cfg)}/regressor.pt"


def checkpoint_dir_name(global_step: int) -> str:
    return f"checkpoint_{global_step:09d}"


def latest_checkpoint(run_storage: Storage, train_cfg: TrainConfig, verify: bool = False) -> dict | None:
    """``meta.json`` of the newest checkpoint on storage (its folder as ``key``), or None. With
    ``verify``, only one whose ``state.pt`` is complete (its sha256 is in ``meta.json``) counts: a
    driver or worker killed during an upload leaves a partial folder behind."""
    metas = [k for k in run_storage.list(f"{train_prefix(train_cfg)}/checkpoint_") if k.endswith("/meta.json")]
    for key in sorted(metas, reverse=True):
        folder = key.rsplit("/", 1)[0]
        try:
            meta = run_storage.read_json(key)
        except ValueError:
            continue
        state_key = f"{folder}/state.pt"
        if not run_storage.exists(state_key):
            continue
        if verify and hashlib.sha256(run_storage.read_bytes(state_key)).hexdigest() != meta.get("state_sha256"):
            log.warning("%s: incomplete checkpoint, skipped", run_storage.uri_of(folder))
            continue
        return {**meta, "key": folder}
    return None


# --- what runs on every Ray Train worker -------------------------------------------------------------

def _train_loop(config: dict) -> None:
    cfg = config_from_dict(config["cfg"])
    storage: Storage = config["storage"]
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    torch.set_num_threads(max(1, cfg.train.cpus_per_worker))
    resume = None
    checkpoint = ray.train.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as folder:
            resume = load_state(Path(folder) / "state.pt")
    stored = config.get("stored_checkpoint")
    if stored and (resume is None or stored["global_step"] > resume["global_step"]):
        # The driver found a newer complete checkpoint on storage than Ray Train's run snapshot lists
        # (a driver killed between a checkpoint's upload and the snapshot's update).
        resume = load_state(io.BytesIO(storage.read_bytes(f"{stored['key']}/state.pt")))
    # Rank 0 logs for the run, asynchronously: the step loop never waits for the tracking server.
    logger = (tracking.MetricLogger(config["tracking_uri"], config["mlflow_run_id"], synchronous=False)
              if rank == 0 else None)
    if logger is not None and resume is not None:
        # One point per restart, at the step training continues from: restarts are visible in MLflow.
        logger.log({"resumed_from_step": resume["global_step"]}, step=resume["global_step"])

    def report(metrics: dict, state: dict | None) -> None:
        name = checkpoint_dir_name(int(metrics["global_step"]))
        if state is None:  # every rank reports; only rank 0 holds the state
            ray.train.report(metrics, checkpoint=None, checkpoint_dir_name=name)
            return
        # Every step up to the checkpoint is stored before it exists: a restart from it replays only
        # later steps, so no point is lost and none is logged twice.
        logger.flush()
        with tempfile.TemporaryDirectory() as tmp:
            torch.save(state, Path(tmp) / "state.pt")
            meta = {"state_sha256": hashlib.sha256((Path(tmp) / "state.pt").read_bytes()).hexdigest(),
                    "global_step": state["global_step"], "epoch": state["epoch"],
                    "step_in_epoch": state["step_in_epoch"], "mlflow_run_id": config["mlflow_run_id"],
                    "world_size": state["world_size"], "time": time.time()}
            (Path(tmp) / "meta.json").write_text(json.dumps(meta))
            ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(tmp),
                             checkpoint_dir_name=name)

    def all_gather(obj):
        if world == 1 or not dist.is_initialized():
            return [obj]
        out = [None] * world
        dist.all_gather_object(out, obj)
        return out

    env = WorkerEnv(rank=rank, world_size=world, device=ray.train.torch.get_device(), resume=resume,
                    wrap_model=lambda m: ray.train.torch.prepare_model(m, move_to_device=False),
                    report=report, log_metrics=logger.log if logger is not None else None,
                    all_gather=all_gather,
                    after_step=lambda step: faults.train_step_point(config.get("fault_injection"), rank, step))
    index = index_from_manifest(manifest_lib.read_manifest(storage, "generate"), where=config["manifest_uri"])
    monitor = (tracking.system_metrics_monitor(config["tracking_uri"], config["mlflow_run_id"],
                                               cfg.train.system_metrics_interval_s)
               if rank == 0 and cfg.train.system_metrics_interval_s > 0 else None)
    try:
        # A resumed training loads its checkpoint over these: it continues, it does not restart from init.
        train_worker(cfg.regressor, cfg.train, storage, index, env,
                     extra_state={"mlflow_run_id": config["mlflow_run_id"], "fingerprint": config["fingerprint"]},
                     init_weights=load_init(storage, cfg))
    finally:
        if monitor is not None:
            monitor.finish()
        if logger is not None:
            logger.flush()


# --- the driver ----------------------------------------------------------------------------------------

def _trainer(cfg: PipelineConfig, run_storage: Storage, loop_config: dict):
    tcfg = cfg.train
    resources = {"CPU": tcfg.cpus_per_worker, **({"GPU": 1} if tcfg.use_gpu else {}), **tcfg.resources}
    return TorchTrainer(
        _train_loop, train_loop_config=loop_config,
        torch_config=TorchConfig(backend="nccl" if tcfg.use_gpu else "gloo"),
        scaling_config=ScalingConfig(num_workers=tcfg.num_workers, use_gpu=tcfg.use_gpu,
                                     resources_per_worker=resources,
                                     placement_strategy=tcfg.placement_strategy),
        run_config=RunConfig(name=tcfg.name, storage_path=run_storage.arrow_path(STAGE),
                             storage_filesystem=run_storage.arrow_fs,
                             checkpoint_config=CheckpointConfig(num_to_keep=tcfg.num_to_keep),
                             failure_config=FailureConfig(max_failures=tcfg.max_failures)))


def run_train(cfg: PipelineConfig, parent_run_id: str | None = None, run_storage: Storage | None = None,
              tracking_uri: str | None = None, fault_injection: dict | None = None) -> str:
    """Train the regressor on ``<run>/generate``'s shards; returns the location of ``train/``.

    Idempotent: a finished stage (``train/_SUCCESS``) returns at once, an interrupted one resumes.
    ``fault_injection`` (tests only): ``{"rank", "step", "flag"}`` makes that rank exit at that step
    once (while the ``flag`` file does not exist).
    """
    run_storage = run_storage or Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    tcfg = cfg.train
    tracking_uri = tracking_uri or tracking_uri_for(cfg, run_storage)
    init_bytes = _init_bytes(cfg, tracking_uri)
    start = training_start(cfg, init_bytes)
    if is_trained(run_storage, cfg, start):
        log.info("train: already done (%s)", run_storage.uri_of(f"{STAGE}/_SUCCESS"))
        return run_storage.uri_of(STAGE)
    if not run_storage.exists(manifest_lib.manifest_key("generate")):
        raise FileNotFoundError(f"{run_storage.uri_of(manifest_lib.manifest_key('generate'))}: no dataset "
                                "manifest; run the generate stage first")
    manifest = manifest_lib.read_manifest(run_storage, "generate")
    manifest_uri = run_storage.uri_of(manifest_lib.manifest_key("generate"))
    index = index_from_manifest(manifest, where=manifest_uri)
    batch = per_worker_batch(cfg.regressor.optim.batch_size, tcfg.num_workers)
    steps = steps_per_epoch(subset(index, set(tcfg.val_scenes), keep=False), tcfg.num_workers, batch)
    claim_training(run_storage, cfg, start, init_bytes)
    run_id, resumed = tracking.resume_or_start(run_storage, mlflow_record_key(tcfg), tracking_uri,
                                               cfg.mlflow.experiment, parent_run_id, STAGE, cfg,
                                               run_name=f"train:{tcfg.name}")
    latest = latest_checkpoint(run_storage, tcfg, verify=True)
    if latest is not None and latest["mlflow_run_id"] != run_id:
        raise RuntimeError(f"{run_storage.uri_of(latest['key'])} belongs to MLflow run {latest['mlflow_run_id']}, "
                           f"but {run_storage.uri_of(mlflow_record_key(tcfg))} records {run_id}")
    tracking.log_params(tracking.client(tracking_uri), run_id,
                        {"regressor.init_sha256": start.init_sha256 or "none", "train.fingerprint": start.fingerprint})
    if latest is not None and latest["epoch"] >= cfg.regressor.optim.epochs:
        # Trained to the end before (a driver lost after fit(), or the final model or registry entry
        # damaged since): only the finish is redone, from the final checkpoint, without Ray.
        log.info("train: finishing from the final checkpoint %s", run_storage.uri_of(latest["key"]))
        _finish(cfg, run_storage, tracking_uri, run_id, load_state(io.BytesIO(
            run_storage.read_bytes(f"{latest['key']}/state.pt"))), start)
        return run_storage.uri_of(STAGE)
    if not resumed:
        digest = tracking.log_manifest_input(tracking_uri, run_id, manifest, manifest_uri, name="generate-manifest")
        tracking.client(tracking_uri).set_tag(run_id, "marepo.dataset_digest", digest)
    log.info("train: %s MLflow run %s; %d frames, ~%d steps/epoch on %d workers, %s", "resuming" if resumed else "new",
             run_id, index.n_frames, steps, tcfg.num_workers,
             f"from checkpoint at step {latest['global_step']}" if latest else f"starting from {start.started_from}")

    # Propagated by Ray Train to its controller and workers; reports wait for the controller's poll.
    os.environ.setdefault(HEALTH_CHECK_ENV, str(tcfg.health_check_interval_s))
    init_ray(cfg.ray)
    loop_config = {"cfg": to_dict(cfg), "storage": run_storage, "tracking_uri": tracking_uri,
                   "mlflow_run_id": run_id, "manifest_uri": manifest_uri, "fault_injection": fault_injection,
                   "fingerprint": start.fingerprint,
                   "stored_checkpoint": latest and {"key": latest["key"], "global_step": latest["global_step"]}}
    progress = TrainProgress(f"train {tcfg.name}", steps, cfg.regressor.optim.epochs, log)
    try:
        with MetricFollower(tracking_uri, run_id, progress):
            result = _trainer(cfg, run_storage, loop_config).fit()
    except Exception:
        tracking.finish_run(tracking_uri, run_id, "FAILED")
        raise
    if result.checkpoint is None:
        raise RuntimeError("train: Ray Train finished without a checkpoint")
    with result.checkpoint.as_directory() as folder:
        state = load_state(Path(folder) / "state.pt")
    _finish(cfg, run_storage, tracking_uri, run_id, state, start)
    return run_storage.uri_of(STAGE)


def _init_bytes(cfg: PipelineConfig, tracking_uri: str) -> bytes | None:
    """The weights ``regressor.init`` names (None when unset); a ``models:/`` URI from the registry."""
    init = cfg.regressor.init
    if not init.startswith("models:/"):
        return read_init_bytes(init, cfg) if init else None
    with tempfile.TemporaryDirectory() as tmp:
        return registry.resolve_regressor(init, tracking_uri, Path(tmp), setting="regressor.init").read_bytes()


def _finish(cfg: PipelineConfig, run_storage: Storage, tracking_uri: str, run_id: str, state: dict,
            start: TrainingStart) -> None:
    """Final model, report artifacts, registry entry, then ``train/_SUCCESS``."""
    tcfg = cfg.train
    model = MarepoRegressor(cfg.regressor)
    model.load_state_dict(state["model"])
    model.eval()
    buf = io.BytesIO()
    save_marepo_regressor(model, buf, meta={"mlflow_run_id": run_id, "global_step": state["global_step"],
                                            "epochs": state["epoch"], "started_from": start.started_from,
                                            "fingerprint": start.fingerprint})
    outputs = [("model", markers.put(run_storage, model_key(tcfg), buf.getvalue()))]
    tracking.log_artifact_bytes(tracking_uri, run_id, buf.getvalue(), "checkpoint/regressor.pt")
    mlc = tracking.client(tracking_uri)
    keys = [key for key in mlc.get_run(run_id).data.metrics
            if key != "resumed_from_step" and not key.startswith("system/")]
    series = tracking.metric_curves(tracking_uri, run_id, keys)
    if series:
        tracking.log_artifact_bytes(tracking_uri, run_id, plots.loss_curves_png(series, f"train {tcfg.name}"),
                                    "plots/curves.png")
    validation = state.get("validation") or {}
    if validation:
        outputs.append(("model", markers.put(run_storage, f"{train_prefix(tcfg)}/validation.json",
                                             json.dumps(validation).encode())))
        tracking.log_artifact_bytes(tracking_uri, run_id, json.dumps(validation, indent=1).encode(),
                                    "validation/validation.json")
        frames = validation["frames"]
        t = [f["t_err_m"] for f in frames]
        r = [f["r_err_deg"] for f in frames]
        tracking.log_artifact_bytes(tracking_uri, run_id, plots.error_cdf_png(
            {"marepo (validation)": (np.array(t), np.array(r))}, "validation errors"), "plots/error_cdf.png")
        tracks = {}
        for f in frames:
            est, gt = tracks.setdefault(f["scan"], ([], []))
            est.append(f["est_centre"])
            gt.append(f["true_centre"])
        tracking.log_artifact_bytes(tracking_uri, run_id, plots.trajectory_png(
            {k: (np.array(e), np.array(g)) for k, (e, g) in tracks.items()}, "validation scans: estimated vs true"),
            "plots/trajectories.png")
    version = _register(cfg, run_storage, tracking_uri, run_id, buf.getvalue())
    outputs += [("model", {**outputs[0][1], "key": registry.entry_uri(cfg.mlflow.registered_model_name, version)}),
                ("checkpoint", _final_checkpoint_record(run_storage, tcfg, state["global_step"]))]
    summary = {"stage": STAGE, "name": tcfg.name, "model": model_key(tcfg), "mlflow_run_id": run_id,
               "registered_model": cfg.mlflow.registered_model_name, "model_version": version,
               "global_step": state["global_step"], "epochs": state["epoch"],
               "validation": validation.get("average", {}), "started_from": start.started_from,
               "init_sha256": start.init_sha256, "fingerprint": start.fingerprint, "created": time.time()}
    manifest_lib.write_outputs_manifest(run_storage, STAGE, outputs, summary)
    tracking.finish_run(tracking_uri, run_id, "FINISHED")
    log.info("train: done, model %s (registered %s v%s, alias %s)", run_storage.uri_of(model_key(tcfg)),
             cfg.mlflow.registered_model_name, version, registry.CANDIDATE)


def _final_checkpoint_record(run_storage: Storage, train_cfg: TrainConfig, global_step: int) -> dict:
    """The manifest record of the final checkpoint's ``state.pt`` (its sha256 from its ``meta.json``)."""
    folder = f"{train_prefix(train_cfg)}/{checkpoint_dir_name(global_step)}"
    key = f"{folder}/state.pt"
    return {"key": key, "bytes": run_storage.sizes(key)[key],
            "sha256": run_storage.read_json(f"{folder}/meta.json")["state_sha256"]}


def _register(cfg: PipelineConfig, run_storage: Storage, tracking_uri: str, run_id: str, checkpoint: bytes) -> str:
    """Register the final checkpoint (alias ``candidate``), its input example one sample of the dataset."""
    first_shard = manifest_lib.read_manifest(run_storage, "generate").column("key")[0].as_py()
    example = registry.input_example(decode_batch(run_storage.read_parquet(first_shard).slice(0, 1)))
    tags = {"marepo.run": cfg.run.name, "marepo.train": cfg.train.name,
            registry.CHECKPOINT_SHA_TAG: hashlib.sha256(checkpoint).hexdigest(),
            "marepo.dataset_digest": tracking.client(tracking_uri).get_run(run_id).data.tags.get("marepo.dataset_digest", "")}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "regressor.pt"
        path.write_bytes(checkpoint)
        return registry.register_regressor(tracking_uri, run_id, path, example, cfg.mlflow.registered_model_name, tags)
