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
* Workers that never get their nodes: the stage fails after ``ray.schedule_timeout_s`` (:func:`_fit`).

The trained model is the checkpoint ``train.select`` picks (:func:`selected_checkpoint`): with
``best_val`` Ray Train keeps checkpoints by their validation score (``CheckpointConfig`` with
``checkpoint_score_attribute``: the ``num_to_keep`` best and the latest) and the best complete one on
storage is registered; with ``last``, the final one. Both a finished fit and a finish redone without Ray
read the choice from the checkpoints' ``meta.json`` (each holds its score), so they agree.

The layout under ``<run>/train/`` is in docs/architecture.md ("Run layout on storage").
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import ray.train
import ray.train.torch
import torch
import torch.distributed as dist
from ray.train import CheckpointConfig, ControllerError, FailureConfig, RunConfig, ScalingConfig
from ray.train.torch import TorchConfig, TorchTrainer
from ray.train.v2._internal.exceptions import WorkerGroupStartupTimeoutError

from marepo.config import to_dict
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import save_marepo_regressor
from orchestration import registry, tracking
from orchestration.executor import StageUnschedulable, describe_cluster, resources_shown
from orchestration.runtime import init_ray, tracking_uri_for
from orchestration.schedule_wait import overdue_message
from orchestration.train_follow import MetricFollower
from pipelines.config import PipelineConfig, config_from_dict
from pipelines.stages import plots
from pipelines.stages.train import (SCORE, TrainConfig, WorkerEnv, load_state, per_worker_batch, train_worker,
                                    training_scenes)
from pipelines.stages.train_init import (TrainingStart, claim_training, is_trained, load_init, read_init_bytes,
                                         training_start)
from pipelines.stages.train_data import index_from_manifest, steps_per_epoch, subset
from pipelines.stages.train_progress import TrainProgress
from pipelines.store import faults, markers
from pipelines.store import manifest as manifest_lib
from pipelines.store.run_config import train_prefix
from pipelines.store.shards import decode_batch
from pipelines.store.storage import Storage, file_blocks, sha256_of

log = logging.getLogger(__name__)

STAGE = "train"
HEALTH_CHECK_ENV = "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S"
# How long one start of the worker group waits for its placement group; Ray Train passes it from the
# driver's environment to its controller (``ENV_VARS_TO_PROPAGATE``), on a cluster as on a local Ray.
START_TIMEOUT_ENV = "RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S"


def mlflow_record_key(train_cfg: TrainConfig) -> str:
    return f"{train_prefix(train_cfg)}/mlflow_run.json"


def model_key(train_cfg: TrainConfig) -> str:
    return f"{train_prefix(train_cfg)}/regressor.pt"


def checkpoint_dir_name(global_step: int) -> str:
    return f"checkpoint_{global_step:09d}"


def _stored_checkpoints(run_storage: Storage, train_cfg: TrainConfig) -> list[dict]:
    """``meta.json`` of every checkpoint on storage with a ``state.pt`` (its folder as ``key``), newest first."""
    metas = [k for k in run_storage.list(f"{train_prefix(train_cfg)}/checkpoint_") if k.endswith("/meta.json")]
    out = []
    for key in sorted(metas, reverse=True):
        folder = key.rsplit("/", 1)[0]
        try:
            meta = run_storage.read_json(key)
        except ValueError:
            continue
        if run_storage.exists(f"{folder}/state.pt"):
            out.append({**meta, "key": folder})
    return out


def _complete(run_storage: Storage, meta: dict) -> bool:
    """Whether the checkpoint's ``state.pt`` is whole (its sha256 is in ``meta.json``): a driver or worker
    killed during an upload leaves a partial folder behind."""
    if run_storage.sha256(f"{meta['key']}/state.pt") == meta.get("state_sha256"):
        return True
    log.warning("%s: incomplete checkpoint, skipped", run_storage.uri_of(meta["key"]))
    return False


def latest_checkpoint(run_storage: Storage, train_cfg: TrainConfig, verify: bool = False) -> dict | None:
    """``meta.json`` of the newest checkpoint on storage (its folder as ``key``), or None. With
    ``verify``, only one whose ``state.pt`` is complete counts."""
    return next((m for m in _stored_checkpoints(run_storage, train_cfg) if not verify or _complete(run_storage, m)),
                None)


def selected_checkpoint(run_storage: Storage, train_cfg: TrainConfig) -> dict | None:
    """``meta.json`` of the complete checkpoint that becomes the trained model: with ``select`` best_val the
    one of the lowest validation score (:data:`SCORE`; the later of equal ones, as Ray Train ranks them;
    one without a finite score never), else the newest."""
    if train_cfg.selection() == "last":
        return latest_checkpoint(run_storage, train_cfg, verify=True)
    scored = [m for m in _stored_checkpoints(run_storage, train_cfg) if m.get(SCORE) is not None]
    ranked = sorted(scored, key=lambda m: (m[SCORE], -m["global_step"]))
    return next((m for m in ranked if _complete(run_storage, m)), None)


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
        # Ray Train's run snapshot stores NaN and inf as null, which it cannot rank after a restart: a
        # diverged validation reports no score (Ray ranks such a checkpoint worst, and so does selection).
        metrics = {k: v for k, v in metrics.items() if math.isfinite(v)}
        if state is None:  # every rank reports; only rank 0 holds the state
            ray.train.report(metrics, checkpoint=None, checkpoint_dir_name=name)
            return
        # Every step up to the checkpoint is stored before it exists: a restart from it replays only
        # later steps, so no point is lost and none is logged twice.
        logger.flush()
        with tempfile.TemporaryDirectory() as tmp:
            torch.save(state, Path(tmp) / "state.pt")
            meta = {"state_sha256": sha256_of(file_blocks(Path(tmp) / "state.pt")),
                    "global_step": state["global_step"], "epoch": state["epoch"],
                    "step_in_epoch": state["step_in_epoch"], "mlflow_run_id": config["mlflow_run_id"],
                    "world_size": state["world_size"], "time": time.time(), SCORE: metrics.get(SCORE)}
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
                    after_step=lambda step: faults.train_step_point(config.get("fault_injection"), rank, step),
                    after_validation=lambda step, result: faults.validation_point(config.get("fault_injection"),
                                                                                  step, result))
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

def _worker_resources(tcfg: TrainConfig) -> dict[str, float]:
    return {"CPU": tcfg.cpus_per_worker, **({"GPU": 1} if tcfg.use_gpu else {}), **tcfg.resources}


def _trainer(cfg: PipelineConfig, run_storage: Storage, loop_config: dict):
    tcfg = cfg.train
    return TorchTrainer(
        _train_loop, train_loop_config=loop_config,
        torch_config=TorchConfig(backend="nccl" if tcfg.use_gpu else "gloo"),
        scaling_config=ScalingConfig(num_workers=tcfg.num_workers, use_gpu=tcfg.use_gpu,
                                     resources_per_worker=_worker_resources(tcfg),
                                     placement_strategy=tcfg.placement_strategy),
        run_config=RunConfig(name=tcfg.name, storage_path=run_storage.arrow_path(STAGE),
                             storage_filesystem=run_storage.arrow_fs,
                             checkpoint_config=_checkpoint_config(tcfg),
                             # No controller retries: a worker group start that timed out (it waited the
                             # whole ray.schedule_timeout_s, see _fit) fails the stage at once.
                             failure_config=FailureConfig(max_failures=tcfg.max_failures,
                                                          controller_failure_limit=0)))


def _fit(cfg: PipelineConfig, run_storage: Storage, loop_config: dict):
    """``fit()`` whose worker group waits at most ``ray.schedule_timeout_s`` for its nodes.

    Ray Train's own bound is one start's wait for its placement group (60 s by default), and its
    controller retries a start that timed out without limit. Here each start (the first, and each after a
    worker failure) may wait the whole ``ray.schedule_timeout_s``, and the first start that waited that
    long fails the stage (:class:`StageUnschedulable`). A count of timed-out starts under a shorter wait
    would be cumulative over the whole run (Ray never resets it), so a long training would die of a
    few slow restarts days apart. The price: a worker that dies while its group starts
    (``WorkerGroupStartupFailedError``) is not retried by Ray Train either; the stage fails and a rerun
    continues from the last checkpoint. Failures during training still count against ``max_failures``.
    """
    tcfg = cfg.train
    os.environ[START_TIMEOUT_ENV] = f"{cfg.ray.schedule_timeout_s:g}"  # this config's, not an earlier one's
    try:
        return _trainer(cfg, run_storage, loop_config).fit()
    except ControllerError as exc:
        if not isinstance(exc.controller_failure, WorkerGroupStartupTimeoutError):
            raise
        what = f"{tcfg.num_workers} worker(s) of {resources_shown(_worker_resources(tcfg))}"
        raise StageUnschedulable(overdue_message(
            STAGE, what, cfg.ray.schedule_timeout_s, cfg.ray.schedule_timeout_s,
            lambda: describe_cluster(cfg.ray.autoscaling_config), "Checkpoints are kept")) from exc


def _checkpoint_config(tcfg: TrainConfig) -> CheckpointConfig:
    """Ray Train keeps the ``num_to_keep`` best checkpoints by validation score (best_val) or the newest
    (last); the latest is always kept, for resume."""
    if tcfg.selection() == "best_val":
        return CheckpointConfig(num_to_keep=tcfg.num_to_keep, checkpoint_score_attribute=SCORE,
                                checkpoint_score_order="min")
    return CheckpointConfig(num_to_keep=tcfg.num_to_keep)


def run_train(cfg: PipelineConfig, parent_run_id: str | None = None, run_storage: Storage | None = None,
              tracking_uri: str | None = None, fault_injection: dict | None = None) -> str:
    """Train the regressor on ``<run>/generate``'s shards; returns the location of ``train/``.

    Idempotent: a finished stage (``train/_SUCCESS``) returns at once, an interrupted one resumes.
    ``fault_injection`` (tests only): ``{"rank", "step", "flag"}`` makes that rank exit at that step
    once (while the ``flag`` file does not exist); ``{"val_t_m": {step: metres}}`` sets the validation
    score at those steps (:func:`pipelines.store.faults.validation_point`).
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
    steps = training_steps_per_epoch(cfg, index)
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
        log.info("train: trained to the end before (%s); finishing from the selected checkpoint",
                 run_storage.uri_of(latest["key"]))
        _finish(cfg, run_storage, tracking_uri, run_id, start)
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
            result = _fit(cfg, run_storage, loop_config)
    except Exception:
        tracking.finish_run(tracking_uri, run_id, "FAILED")
        raise
    if result.checkpoint is None:
        raise RuntimeError("train: Ray Train finished without a checkpoint")
    _finish(cfg, run_storage, tracking_uri, run_id, start)
    return run_storage.uri_of(STAGE)


def training_steps_per_epoch(cfg: PipelineConfig, index) -> int:
    """Optimisation steps per epoch of ``cfg``'s training on the run's dataset ``index`` (its
    ``train.scenes`` without its ``train.val_scenes``, the global batch over ``train.num_workers``)."""
    tcfg = cfg.train
    training = subset(training_scenes(index, tcfg), set(tcfg.val_scenes), keep=False)
    batch = per_worker_batch(cfg.regressor.optim.batch_size, tcfg.num_workers)
    return steps_per_epoch(training, tcfg.num_workers, batch)


def _init_bytes(cfg: PipelineConfig, tracking_uri: str) -> bytes | None:
    """The weights ``regressor.init`` names (None when unset); a ``models:/`` URI from the registry."""
    init = cfg.regressor.init
    if not init.startswith("models:/"):
        return read_init_bytes(init, cfg) if init else None
    with tempfile.TemporaryDirectory() as tmp:
        return registry.resolve_regressor(init, tracking_uri, Path(tmp), setting="regressor.init").read_bytes()


def _selection(run_storage: Storage, tcfg: TrainConfig) -> tuple[dict, dict]:
    """The selected checkpoint's state and the record of the choice: ``select``, its step and epoch, its
    validation medians where it was validated, and the last step trained."""
    last = latest_checkpoint(run_storage, tcfg, verify=True)
    chosen = selected_checkpoint(run_storage, tcfg)
    if last is None or chosen is None:
        raise RuntimeError(f"train: no complete {'scored ' if last else ''}checkpoint under "
                           f"{run_storage.uri_of(train_prefix(tcfg))} to select (select {tcfg.selection()})")
    state = load_state(io.BytesIO(run_storage.read_bytes(f"{chosen['key']}/state.pt")))
    record = {"select": tcfg.selection(), "global_step": state["global_step"], "epoch": state["epoch"],
              "last_step": last["global_step"]}
    validation = state.get("validation") or {}
    if validation.get("global_step") == state["global_step"]:  # validated at this very step
        record.update(val_median_t_m=validation["average"]["median_t_m"],
                      val_median_r_deg=validation["average"]["median_r_deg"])
    log.info("train: selected the checkpoint of step %d of %d (select %s%s)", record["global_step"],
             record["last_step"], record["select"],
             f", validation median {record['val_median_t_m']:.3f} m" if "val_median_t_m" in record else "")
    return state, record


def selection_tags(record: dict) -> dict[str, str]:
    """MLflow tags of the selection record (run and registered version)."""
    return {"marepo.select": record["select"], "marepo.selected_step": str(record["global_step"]),
            **{f"marepo.selected_{k}": f"{record[k]:.6g}" for k in ("val_median_t_m", "val_median_r_deg")
               if k in record}}


def _finish(cfg: PipelineConfig, run_storage: Storage, tracking_uri: str, run_id: str, start: TrainingStart) -> None:
    """The selected checkpoint as the model, report artifacts, registry entry, then ``train/_SUCCESS``."""
    tcfg = cfg.train
    state, selection = _selection(run_storage, tcfg)
    model = MarepoRegressor(cfg.regressor)
    model.load_state_dict(state["model"])
    model.eval()
    buf = io.BytesIO()
    save_marepo_regressor(model, buf, meta={"mlflow_run_id": run_id, "global_step": state["global_step"],
                                            "epochs": state["epoch"], "started_from": start.started_from,
                                            "fingerprint": start.fingerprint, "selection": selection})
    outputs = [("model", markers.put(run_storage, model_key(tcfg), buf.getvalue()))]
    tracking.log_artifact_bytes(tracking_uri, run_id, buf.getvalue(), "checkpoint/regressor.pt")
    mlc = tracking.client(tracking_uri)
    for key, value in selection_tags(selection).items():
        mlc.set_tag(run_id, key, value)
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
    version = _register(cfg, run_storage, tracking_uri, run_id, buf.getvalue(), selection_tags(selection))
    outputs += [("model", {**outputs[0][1], "key": registry.entry_uri(cfg.mlflow.registered_model_name, version)}),
                ("checkpoint", _final_checkpoint_record(run_storage, tcfg, state["global_step"]))]
    summary = {"stage": STAGE, "name": tcfg.name, "model": model_key(tcfg), "mlflow_run_id": run_id,
               "registered_model": cfg.mlflow.registered_model_name, "model_version": version,
               "global_step": selection["last_step"], "epochs": cfg.regressor.optim.epochs, "selection": selection,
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


def _register(cfg: PipelineConfig, run_storage: Storage, tracking_uri: str, run_id: str, checkpoint: bytes,
              extra_tags: dict[str, str]) -> str:
    """Register the selected checkpoint (alias ``candidate``), its input example one sample of the dataset."""
    first_shard = manifest_lib.read_manifest(run_storage, "generate").column("key")[0].as_py()
    example = registry.input_example(decode_batch(run_storage.read_parquet(first_shard).slice(0, 1)))
    tags = {"marepo.run": cfg.run.name, "marepo.train": cfg.train.name,
            registry.CHECKPOINT_SHA_TAG: hashlib.sha256(checkpoint).hexdigest(),
            "marepo.dataset_digest": tracking.client(tracking_uri).get_run(run_id).data.tags.get("marepo.dataset_digest", ""),
            **extra_tags}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "regressor.pt"
        path.write_bytes(checkpoint)
        return registry.register_regressor(tracking_uri, run_id, path, example, cfg.mlflow.registered_model_name, tags)
