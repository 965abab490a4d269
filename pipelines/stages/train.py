"""Regressor training: the per-worker loop, independent of Ray.

:func:`train_worker` is what every DDP rank runs. Everything distributed reaches it through a
:class:`WorkerEnv` of plain callables (model wrapping, reporting checkpoints, metric logging,
gathering validation results), so the same loop runs inside Ray Train
(``orchestration/train_runner.py``) and in a single process without Ray.

Hyper-parameters of the method (epochs, global batch, one-cycle max lr, weight decay, jitter) are the
regressor's ``regressor.optim`` section; this section holds how the training job runs.

Checkpoint selection (``select``): with ``best_val`` (the default where ``val_scenes`` is set) every
checkpoint is validated and scored by :data:`SCORE` (the validation rooms' median translation error,
lower is better), the start (``regressor.init``, or the fresh initialisation) is validated and
checkpointed as step 0, and the driver makes the best one the trained model; with ``last``, the last.

Resume is exact: the epoch's data order is a pure function of (seed, epoch, world size) (see
:mod:`pipelines.stages.train_data`) and the jitter generator is re-seeded from (seed, rank, global step) at
every step, so a checkpoint only needs the model, optimizer and scheduler states and the position
``(epoch, step_in_epoch)`` to continue bit for bit as if never stopped.
"""

from __future__ import annotations

import hashlib
import logging
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from marepo.config import require_at_least
from marepo.device import uses_grad_scaler
from marepo.metrics import average_over_scenes, pose_errors, scene_metrics
from marepo.regressor import (MarepoRegressor, RegressorConfig, RegressorOptimConfig, build_optimizer,
                              build_scheduler, train_step)
from marepo.regressor.optim import batch_to_tensors
from pipelines.stages import train_data
from pipelines.store.shard_cache import ShardCache
from pipelines.store.units import check_custom_resources

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
# What best_val checkpoints are scored by (lower is better): the mean over the validation scenes of their
# median camera-position error (marepo.metrics.average_over_scenes).
SCORE = "val_median_t_m"


@dataclass
class TrainConfig:
    """How the regressor training job runs (the paper's: 8 GPU workers, validation every 5 epochs,
    a checkpoint every epoch). The method's hyper-parameters live in ``regressor.optim``; the global
    batch ``regressor.optim.batch_size`` is split evenly over the workers."""

    # Ray Train run name: checkpoints under <run>/train/<name>/.
    name: str = "regressor"
    num_workers: int = 8
    use_gpu: bool = True
    cpus_per_worker: int = 4
    # Custom Ray resources per worker (e.g. {marepo_map: 1}): only nodes that declare them take it, so
    # a node group runs only its own stages (infra/k8s/raycluster.yaml declares them per worker group).
    resources: dict[str, float] = field(default_factory=dict)
    # Ray Train's placement group strategy; STRICT_PACK keeps every worker on one node (NVLink, no
    # DDP over the network), as the paper's 8-GPU machine.
    placement_strategy: Literal["PACK", "SPREAD", "STRICT_PACK", "STRICT_SPREAD"] = "PACK"
    seed: int = 0
    # Samples shuffled together within a rank's part of an epoch (memory ~ window x decoded sample).
    shuffle_window: int = 2048
    prefetch_batches: int = 4
    # Node-local cache of whole shards in GB (0 = off), so that epochs after the first read local disk
    # instead of storage; checked against the manifest's sha256 (pipelines/store/shard_cache.py). The
    # paper's dataset is ~97 GB: give it the node's NVMe (shard_cache_dir) and room for all of it. The
    # ranks of a node share it; a dataset larger than the cache is read by version beyond it.
    shard_cache_gb: float = 0.0
    # Where the cache lives ("" = <system temp dir>/marepo-shard-cache); on the cluster a local NVMe path.
    shard_cache_dir: str = ""
    checkpoint_every_epochs: int = 1
    # Also checkpoint every N steps inside an epoch (0 = only at epoch ends).
    checkpoint_every_steps: int = 0
    num_to_keep: int = 3
    max_failures: int = 3
    # Training scenes whose shards this training reads (empty = every training scene of the run,
    # run.train_scenes as resolved): several trainings of one run folder (a train.name each) on subsets
    # of one generate stage's shards, e.g. a data axis that maps and generates once
    # (docs/benchmarks/accuracy.md, "The data x capacity study"). Part of the training's fingerprint.
    # train.val_scenes are validated as always, listed here or not.
    scenes: list[str] = field(default_factory=list)
    # Held-out scenes: removed from training, their originals (variant -1) validated every N epochs.
    val_scenes: list[str] = field(default_factory=list)
    val_every_epochs: int = 5
    val_batch_size: int = 8
    # Which checkpoint becomes the trained model: best_val (the lowest validation error, the start
    # counted as step 0; every checkpoint is then validated), last, or auto (best_val where val_scenes
    # is set, else last).
    select: Literal["auto", "best_val", "last"] = "auto"
    log_every_steps: int = 10
    # Ray Train polls its workers this often; each report waits for a poll (Ray's default is 2 s).
    health_check_interval_s: float = 2.0
    # MLflow system metrics (CPU, memory, GPU) of rank 0's machine, sampled this often (0 = off).
    system_metrics_interval_s: float = 10.0

    def validate(self) -> None:
        require_at_least(self, 1, "num_workers", "cpus_per_worker", "shuffle_window", "prefetch_batches",
                         "checkpoint_every_epochs", "num_to_keep", "val_every_epochs", "val_batch_size",
                         "log_every_steps")
        require_at_least(self, 0, "checkpoint_every_steps", "max_failures")
        check_custom_resources(self.resources)
        if self.shard_cache_gb < 0:
            raise ValueError(f"shard_cache_gb: expected >= 0 (0 = no cache), got {self.shard_cache_gb}")
        if self.system_metrics_interval_s < 0:
            raise ValueError(f"system_metrics_interval_s: expected >= 0, got {self.system_metrics_interval_s}")
        if self.health_check_interval_s <= 0:
            raise ValueError(f"health_check_interval_s: expected > 0, got {self.health_check_interval_s}")
        repeated = sorted({s for s in self.scenes if self.scenes.count(s) > 1})
        if repeated:
            raise ValueError(f"scenes: {repeated} named twice")
        if self.select == "best_val" and not self.val_scenes:
            raise ValueError("select: best_val scores checkpoints on train.val_scenes, which is empty "
                             "(name held-out training scenes, or select: last)")

    def selection(self) -> str:
        """``best_val`` or ``last``: what ``select`` means with these ``val_scenes``."""
        if self.select == "auto":
            return "best_val" if self.val_scenes else "last"
        return self.select


def shard_cache(cfg: TrainConfig, index: train_data.DatasetIndex) -> ShardCache | None:
    """The node-local shard cache of ``cfg`` (None when ``shard_cache_gb`` is 0); entries of shards
    outside ``index`` may be evicted to make room."""
    if cfg.shard_cache_gb <= 0:
        return None
    root = cfg.shard_cache_dir or f"{tempfile.gettempdir()}/marepo-shard-cache"
    return ShardCache(root, int(cfg.shard_cache_gb * 1e9), keep=[h for h in index.shard_sha256 if h])


def per_worker_batch(global_batch: int, num_workers: int) -> int:
    if global_batch % num_workers:
        raise ValueError(f"regressor.optim.batch_size={global_batch} must be divisible by "
                         f"train.num_workers={num_workers} (each worker takes an equal share)")
    return global_batch // num_workers


@dataclass
class WorkerEnv:
    """What a rank needs from its distributed runtime (Ray Train, or nothing for one process)."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    # The checkpoint to continue from (a dict from :func:`load_state`), or None for a fresh start.
    resume: dict | None = None
    # DDP wrapping (gradient all-reduce); identity for one process.
    wrap_model: Callable[[nn.Module], nn.Module] = lambda m: m
    # Called by every rank at epoch ends and checkpoint steps: (metrics, state); state is only built on
    # rank 0 and None elsewhere.
    report: Callable[[dict, dict | None], None] = lambda metrics, state: None
    # Rank 0's MLflow logging: (metrics, step). None on other ranks.
    log_metrics: Callable[[dict, int], None] | None = None
    # all_gather of a picklable object over ranks (validation errors); [obj] for one process.
    all_gather: Callable[[Any], list] = lambda obj: [obj]
    # Called after every step with the global step (fault injection in tests).
    after_step: Callable[[int], None] = lambda step: None
    # (global step, validation result) -> the result to use (injected scores in tests).
    after_validation: Callable[[int, dict], dict] = lambda step, result: result


def step_seed(seed: int, rank: int, global_step: int) -> int:
    """The jitter generator's seed at one step: resumable without saving generator states."""
    return int(np.random.default_rng([seed, rank, global_step]).integers(2**62))


def build_state(model: nn.Module, optimizer, scheduler, epoch: int, step_in_epoch: int, global_step: int,
                world_size: int, extra: dict) -> dict:
    """A checkpoint: loadable with ``torch.load(weights_only=True)`` (tensors, numbers, strings)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        # Position of the next step to run: the data plan is replayed from here.
        "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": global_step,
        "world_size": world_size,
        "torch_rng_state": torch.get_rng_state(),
        **extra,
    }


def load_state(path_or_file) -> dict:
    state = torch.load(path_or_file, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path_or_file}: not a marepo training checkpoint (format {CHECKPOINT_FORMAT})")
    return state


def _unwrap(model: nn.Module) -> nn.Module:
    return getattr(model, "module", model)


def validate(model: nn.Module, storage, index: train_data.DatasetIndex, env: WorkerEnv,
             batch_size: int, cache: ShardCache | None = None) -> dict:
    """Pose errors of the originals of the held-out scenes (each rank a share, gathered): per-scene
    metrics, their mean over scenes (:mod:`marepo.metrics`), and per frame the errors and the
    estimated and true camera centres (mean-relative). Every rank gets the same result."""
    net = _unwrap(model)
    net.eval()
    plan = train_data.originals_plan(index, env.world_size, env.rank)
    rows: list[dict] = []
    with torch.no_grad():
        for batch in train_data.iterate_batches(storage, index, plan, batch_size, cache=cache):
            data = batch_to_tensors(batch, env.device)
            zero_mean = torch.zeros(len(batch["frame"]), 3, device=env.device)
            pose = net(data["sc_b3hw"], data["K_b33"], None, zero_mean).double().cpu().numpy()
            t_err, r_err = pose_errors(pose, batch["pose_c2w_b44"])
            for i in range(len(t_err)):
                rows.append({"scan": f"{batch['scene'][i]}.{batch['direction'][i]}", "scene": str(batch["scene"][i]),
                             "frame": str(batch["frame"][i]), "t_err_m": float(t_err[i]), "r_err_deg": float(r_err[i]),
                             "est_centre": pose[i, :3, 3].tolist(),
                             "true_centre": batch["pose_c2w_b44"][i, :3, 3].astype(float).tolist()})
    frames = sorted((r for part in env.all_gather(rows) for r in part), key=lambda r: (r["scan"], r["frame"]))
    per_scene = []
    for scene in sorted({r["scene"] for r in frames}):
        mine = [r for r in frames if r["scene"] == scene]
        per_scene.append(scene_metrics(scene, np.array([r["t_err_m"] for r in mine]),
                                       np.array([r["r_err_deg"] for r in mine])))
    return {"scenes": [s.to_dict() for s in per_scene], "average": average_over_scenes(per_scene), "frames": frames}


def parameter_digest(model: nn.Module) -> str:
    """sha256 of the exact bytes of every parameter and buffer, in state-dict order."""
    h = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def check_replicas(model: nn.Module, env: WorkerEnv) -> list[str]:
    """Every rank's :func:`parameter_digest`; raises if DDP replicas are not bit-identical (they get the
    same all-reduced gradients from the same initial weights, so any difference is a bug)."""
    digests = env.all_gather(parameter_digest(model))
    if len(set(digests)) != 1:
        raise RuntimeError(f"DDP replicas diverged: parameter digests per rank {digests}")
    return digests


def validation_metrics(result: dict) -> dict[str, float]:
    avg = result["average"]
    out = {"val_median_t_m": avg["median_t_m"], "val_median_r_deg": avg["median_r_deg"]}
    out.update({f"val_pct_{name}": value for name, value in avg["pct"].items()})
    return out


def train_worker(regressor_cfg: RegressorConfig, train_cfg: TrainConfig, storage,
                 index: train_data.DatasetIndex, env: WorkerEnv, extra_state: dict | None = None,
                 init_weights: dict | None = None) -> tuple[nn.Module, dict]:
    """Train on the shards of ``index`` (all ranks call this with the same arguments but their own
    ``env``); ``extra_state`` is stored in every checkpoint; ``init_weights`` (a state dict) starts from
    trained weights instead of a fresh initialisation (fine-tuning). Returns the model as trained to the
    end (unwrapped; which checkpoint becomes the model is the driver's choice, ``select``) and the last
    validation result (``{}`` without validation scenes)."""
    batch_size = per_worker_batch(regressor_cfg.optim.batch_size, env.world_size)
    train_index, val_index = _split_held_out(training_scenes(index, train_cfg), train_cfg.val_scenes)
    steps = train_data.steps_per_epoch(train_index, env.world_size, batch_size)
    if steps == 0:
        raise ValueError(f"{train_index.n_frames} training frames are fewer than the {env.world_size} workers")
    run = _start(regressor_cfg, train_cfg, env, steps, extra_state, init_weights)
    run.cache = shard_cache(train_cfg, index)
    run.scored = train_cfg.selection() == "best_val"
    if run.scored and env.resume is None:
        _checkpoint_start(run, storage, val_index)
    for epoch in range(run.start_epoch, regressor_cfg.optim.epochs):
        _train_epoch(run, storage, train_index, val_index, batch_size, epoch,
                     run.start_step if epoch == run.start_epoch else 0)
        _end_epoch(run, storage, val_index, epoch)
    return _unwrap(run.net), run.last_val


def training_scenes(index: train_data.DatasetIndex, train_cfg: TrainConfig) -> train_data.DatasetIndex:
    """The part of the run's dataset ``index`` this training reads: the scenes of ``train_cfg.scenes``
    (all of them where empty) and of ``train_cfg.val_scenes``."""
    if not train_cfg.scenes:
        return index
    unknown = sorted(set(train_cfg.scenes) - set(index.scenes()))
    if unknown:
        raise ValueError(f"train.scenes: {unknown} are not training scenes of the run (run.train_scenes; "
                         f"the generate stage's shards hold {index.scenes()})")
    return train_data.subset(index, set(train_cfg.scenes) | set(train_cfg.val_scenes), keep=True)


def _split_held_out(index: train_data.DatasetIndex, val_scenes: list[str]
                    ) -> tuple[train_data.DatasetIndex, train_data.DatasetIndex]:
    """The training and the held-out (validation) part of ``index``."""
    held_out = set(val_scenes)
    unknown = held_out - set(index.scenes())
    if unknown:
        raise ValueError(f"train.val_scenes: {sorted(unknown)} have no shards in the dataset "
                         f"(scenes: {index.scenes()})")
    return train_data.subset(index, held_out, keep=False), train_data.subset(index, held_out, keep=True)


@dataclass
class _Run:
    """One rank's training: its configs, model (wrapped), optimisation state and where it starts."""

    cfg: TrainConfig
    optim_cfg: RegressorOptimConfig
    env: WorkerEnv
    steps: int  # per epoch
    net: nn.Module
    optimizer: Any
    scheduler: Any
    scaler: torch.amp.GradScaler | None
    generator: torch.Generator
    extra: dict  # stored in every checkpoint (validation and replica digests are added as they come)
    last_val: dict
    start_epoch: int = 0
    start_step: int = 0
    cache: ShardCache | None = None  # node-local shard cache (train.shard_cache_gb)
    scored: bool = False  # select best_val: every checkpoint is validated (its score is reported with it)

    def state(self, epoch: int, step_in_epoch: int) -> dict | None:
        """The checkpoint at this position (rank 0 only; None elsewhere)."""
        if self.env.rank != 0:
            return None
        return build_state(_unwrap(self.net), self.optimizer, self.scheduler, epoch, step_in_epoch,
                           epoch * self.steps + step_in_epoch, self.env.world_size, self.extra)


def _start(regressor_cfg: RegressorConfig, train_cfg: TrainConfig, env: WorkerEnv, steps: int,
           extra_state: dict | None, init_weights: dict | None) -> _Run:
    """The model and its optimiser, fresh (or from ``init_weights``) or resumed from ``env.resume``."""
    optim_cfg = regressor_cfg.optim
    torch.manual_seed(train_cfg.seed)  # identical initial weights on every rank
    model = MarepoRegressor(regressor_cfg).to(env.device)
    if init_weights is not None:
        model.load_state_dict(init_weights)
    optimizer = build_optimizer(model, optim_cfg)
    scheduler = build_scheduler(optimizer, optim_cfg, steps * optim_cfg.epochs)
    start_epoch, start_step = 0, 0
    if env.resume is not None:
        model.load_state_dict(env.resume["model"])
        optimizer.load_state_dict(env.resume["optimizer"])
        scheduler.load_state_dict(env.resume["scheduler"])
        torch.set_rng_state(env.resume["torch_rng_state"])
        start_epoch, start_step = env.resume["epoch"], env.resume["step_in_epoch"]
        if env.resume["world_size"] != env.world_size and start_step:
            log.warning("resuming with %d workers a checkpoint taken with %d: epoch %d restarts from its "
                        "first step", env.world_size, env.resume["world_size"], start_epoch)
            start_step = 0
        log.info("rank %d resumes at epoch %d step %d", env.rank, start_epoch, start_step)
    net = env.wrap_model(model)
    scaler = torch.amp.GradScaler("cuda") if uses_grad_scaler(env.device, regressor_cfg.precision) else None
    extra = dict(extra_state or {})
    last_val: dict = dict(env.resume.get("validation", {})) if env.resume is not None else {}
    if last_val:
        extra["validation"] = last_val
    return _Run(train_cfg, optim_cfg, env, steps, net, optimizer, scheduler, scaler, torch.Generator(), extra,
                last_val, start_epoch, start_step)


def _validate(run: _Run, storage, val_index: train_data.DatasetIndex, global_step: int) -> dict[str, float]:
    """Validate the weights after ``global_step`` steps: the result (with its step) goes into the following
    checkpoints and rank 0's MLflow metrics; returns its metrics (:func:`validation_metrics`)."""
    result = validate(run.net, storage, val_index, run.env, run.cfg.val_batch_size, run.cache)
    run.last_val = {**run.env.after_validation(global_step, result), "global_step": global_step}
    run.extra["validation"] = run.last_val  # the checkpoints carry it to the driver's report
    metrics = validation_metrics(run.last_val)
    if run.env.log_metrics is not None:
        run.env.log_metrics(metrics, global_step)
    return metrics


def _checkpoint_start(run: _Run, storage, val_index: train_data.DatasetIndex) -> None:
    """The start (``regressor.init`` or the fresh initialisation), validated and checkpointed as step 0:
    a candidate like every later checkpoint, so training never makes the selected model worse than its
    start on the validation scenes."""
    metrics = {"epoch": 0, "global_step": 0, **_validate(run, storage, val_index, 0)}
    run.extra["replica_digests"] = check_replicas(_unwrap(run.net), run.env)
    run.env.report(metrics, run.state(0, 0))


def _train_epoch(run: _Run, storage, train_index: train_data.DatasetIndex, val_index: train_data.DatasetIndex,
                 batch_size: int, epoch: int, start_step: int) -> None:
    """The steps of ``epoch`` from ``start_step`` on: one optimiser step per batch of this rank's plan,
    rank 0's losses logged every ``log_every_steps``, checkpoints every ``checkpoint_every_steps``
    (validated first where checkpoints are scored)."""
    cfg, env, steps = run.cfg, run.env, run.steps
    plan = train_data.epoch_plan(train_index, cfg.seed, epoch, env.world_size, env.rank, cfg.shuffle_window)
    t_log, n_log, k_log = time.perf_counter(), 0, 0
    sums: dict[str, float] = {}
    batches = train_data.iterate_batches(storage, train_index, plan, batch_size, start_step, cfg.prefetch_batches,
                                         window=cfg.shuffle_window, cache=run.cache)
    for step_in_epoch, batch in enumerate(batches, start=start_step):
        global_step = epoch * steps + step_in_epoch
        run.generator.manual_seed(step_seed(cfg.seed, env.rank, global_step))
        terms = train_step(run.net, batch, run.optimizer, run.scheduler, run.generator, run.optim_cfg, run.scaler)
        env.after_step(global_step)
        n_log, k_log = n_log + len(batch["frame"]), k_log + 1
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + v
        done = step_in_epoch + 1
        if env.log_metrics is not None and ((global_step + 1) % cfg.log_every_steps == 0 or done == steps):
            # Rank 0's losses averaged over the steps since the last point; lr of the last step.
            metrics = {f"train_{k}": v / k_log for k, v in sums.items() if k != "lr"}
            metrics["lr"] = terms["lr"]
            metrics["samples_per_s"] = n_log * env.world_size / max(time.perf_counter() - t_log, 1e-9)
            # The step as a value too: a follower reads the newest point from the run's latest values
            # alone (orchestration.train_follow), never the growing history.
            metrics["global_step"] = global_step + 1
            env.log_metrics(metrics, global_step + 1)
            t_log, n_log, k_log, sums = time.perf_counter(), 0, 0, {}
        if cfg.checkpoint_every_steps and (global_step + 1) % cfg.checkpoint_every_steps == 0 and done < steps:
            metrics = {"epoch": epoch, "global_step": global_step + 1}
            if run.scored:
                metrics.update(_validate(run, storage, val_index, global_step + 1))
            env.report(metrics, run.state(epoch, done))


def _end_epoch(run: _Run, storage, val_index: train_data.DatasetIndex, epoch: int) -> None:
    """After ``epoch``: validation every ``val_every_epochs``, after the last and, where checkpoints are
    scored, at every checkpoint; the replica check and a checkpoint every ``checkpoint_every_epochs`` (and
    after the last), the epoch's report."""
    cfg, env, steps = run.cfg, run.env, run.steps
    epoch_metrics: dict[str, float] = {"epoch": epoch + 1, "global_step": (epoch + 1) * steps}
    last_epoch = epoch + 1 == run.optim_cfg.epochs
    checkpoint = (epoch + 1) % cfg.checkpoint_every_epochs == 0 or last_epoch
    due = (epoch + 1) % cfg.val_every_epochs == 0 or last_epoch or (checkpoint and run.scored)
    if val_index.n_frames and due:
        epoch_metrics.update(_validate(run, storage, val_index, (epoch + 1) * steps))
    if checkpoint:
        run.extra["replica_digests"] = check_replicas(_unwrap(run.net), env)
    env.report(epoch_metrics, run.state(epoch + 1, 0) if checkpoint else None)
