"""The whole pipeline for one run folder: ``map -> generate -> train -> finetune -> evaluate``.

:func:`run_pipeline` is what ``marepo run`` (and a submitted Ray Job) executes; docs/architecture.md
describes its steps and the rules by which a stage is skipped, called or reported incomplete.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from marepo.config import ConfigError
from marepo.logs import Progress
from orchestration import registry, tracking
from orchestration.eval_runner import run_evaluate, run_finetune
from orchestration.executor import StageFailed, run_generate, run_map
from orchestration.run_summary import PipelineResult, StageOutcome
from orchestration.runtime import LazyRay
from orchestration.stage_tracking import run_tracked
from orchestration.train_runner import run_train
from pipelines.config import PipelineConfig
from pipelines.store import driver_lease, verify
from pipelines.store.dataset_source import RunDatasets, list_objects
from pipelines.store.run_config import STAGE_FOLDER, STAGES, check_and_write_config, config_fingerprint
from pipelines.store.storage import Storage

log = logging.getLogger(__name__)


# --- stages ------------------------------------------------------------------------------------------

@dataclass
class StageContext:
    """What every stage call gets besides the config."""

    run_storage: Storage  # rooted at <storage>/<run>
    tracking_uri: str
    parent_run_id: str
    force: bool
    ray: LazyRay  # started before the first RAY_STAGES stage that is called (a skipped one needs none)
    datasets: RunDatasets  # listed once per invocation, shared by every stage (and the preflight before)


def _run_map(cfg: PipelineConfig, ctx: StageContext) -> str:
    return run_tracked(cfg, ctx, "map", lambda on_report: run_map(cfg, force=ctx.force, on_report=on_report,
                                                                  source=ctx.datasets))


def _run_generate(cfg: PipelineConfig, ctx: StageContext) -> str:
    return run_tracked(cfg, ctx, "generate",
                       lambda on_report: run_generate(cfg, force=ctx.force, on_report=on_report,
                                                      source=ctx.datasets))


def _run_train(cfg: PipelineConfig, ctx: StageContext) -> str:
    return run_train(cfg, parent_run_id=ctx.parent_run_id, run_storage=ctx.run_storage,
                     tracking_uri=ctx.tracking_uri)


def _run_finetune(cfg: PipelineConfig, ctx: StageContext) -> str:
    return run_finetune(cfg, parent_run_id=ctx.parent_run_id, run_storage=ctx.run_storage,
                        tracking_uri=ctx.tracking_uri, source=ctx.datasets)


def _run_evaluate(cfg: PipelineConfig, ctx: StageContext) -> str:
    return run_evaluate(cfg, parent_run_id=ctx.parent_run_id, run_storage=ctx.run_storage,
                        tracking_uri=ctx.tracking_uri, source=ctx.datasets)


# The stages that run on Ray (units as tasks, Ray Train); finetune and evaluate run in the driver.
RAY_STAGES = ("map", "generate", "train")
# The stages that plan from the dataset's listing (train reads the shards only).
DATASET_STAGES = ("map", "generate", "finetune", "evaluate")

STAGE_RUNNERS: dict[str, Callable[[PipelineConfig, StageContext], str]] = {
    "map": _run_map, "generate": _run_generate, "train": _run_train,
    "finetune": _run_finetune, "evaluate": _run_evaluate,
}


def open_failures(run_storage, stage: str) -> list[str]:
    """Units of ``stage`` with a failure record and no completion marker: ``unit: reason`` lines."""
    lines = []
    for key in run_storage.list(f"_failures/{stage}/"):
        unit = key.rsplit("/", 1)[-1].removesuffix(".json")
        if run_storage.exists(f"_markers/{stage}/{unit}.json"):
            continue  # failed earlier, succeeded on a retry
        try:
            record = run_storage.read_json(key)
        except (ValueError, OSError) as exc:
            record = {"error": f"unreadable failure record {run_storage.uri_of(key)}: {exc}"}
        reason = str(record.get("error") or "no reason recorded")
        kind = "quarantined" if record.get("quarantined") else "failed"
        lines.append(f"{unit} ({kind}, {record.get('attempts', '?')} attempts): {reason}")
    return lines


def stage_done(run_storage, stage: str) -> bool:
    return run_storage.exists(f"{STAGE_FOLDER[stage]}/_SUCCESS") and not open_failures(run_storage, stage)


def _verifies_checksums(cfg: PipelineConfig, stage: str) -> bool:
    """Whether the stage's resume check reads checksums (``<stage>.verify: checksum``), not sizes only."""
    return getattr(getattr(cfg, stage, None), "verify", "size") == "checksum"


def _read_eval_table(run_storage) -> str:
    key = f"{STAGE_FOLDER['evaluate']}/table.md"
    return run_storage.read_bytes(key).decode() if run_storage.exists(key) else ""


def _completion_records(run_storage, stage: str) -> tuple[dict[str, str], bytes | None]:
    """The versions of the stage's unit markers (by key: the ETag on S3, the mtime in a folder) and its
    ``_SUCCESS``: what changes when it does work. Markers are create-only, so a new version is a
    new or redone unit: one listing tells, not a read of each marker."""
    markers = {key: info.version for key, info in list_objects(run_storage, f"_markers/{stage}/").items()}
    success_key = f"{STAGE_FOLDER[stage]}/_SUCCESS"
    return markers, (run_storage.read_bytes(success_key) if run_storage.exists(success_key) else None)


def _did_work(before: tuple[dict, bytes | None], after: tuple[dict, bytes | None]) -> bool:
    (markers_0, success_0), (markers_1, success_1) = before, after
    if markers_0 or markers_1:
        # Unit markers are create-only: a new or redone unit changes them. A stage that only had its
        # manifest/_SUCCESS left to write also did work (one that still has none did not).
        return markers_0 != markers_1 or (success_0 is None and success_1 is not None)
    return success_0 != success_1


def _run_one(stage: str, cfg: PipelineConfig, ctx: StageContext) -> StageOutcome:
    before = _completion_records(ctx.run_storage, stage)
    t0 = time.monotonic()
    try:
        output = STAGE_RUNNERS[stage](cfg, ctx)
    except Exception as exc:  # noqa: BLE001 - reported in the summary and the exit code, not swallowed
        if isinstance(exc, StageFailed):  # its message names the units and their records: no traceback
            log.error("stage %s failed: %s", stage, exc)
        else:
            log.exception("stage %s failed", stage)
        return StageOutcome(stage, "failed", seconds=time.monotonic() - t0, error=f"{type(exc).__name__}: {exc}",
                            failures=open_failures(ctx.run_storage, stage),
                            worked=_did_work(before, _completion_records(ctx.run_storage, stage)))
    seconds = time.monotonic() - t0
    failures = open_failures(ctx.run_storage, stage)
    # Called because an earlier stage changed, but everything was already done: "skipped" says so.
    worked = _did_work(before, _completion_records(ctx.run_storage, stage))
    success_key = f"{STAGE_FOLDER[stage]}/_SUCCESS"
    if not ctx.run_storage.exists(success_key):
        return StageOutcome(stage, "incomplete", str(output or ""), seconds,
                            error=f"no {STAGE_FOLDER[stage]}/_SUCCESS written", failures=failures, worked=worked)
    status = "incomplete" if failures else "ran" if worked else "skipped"
    retried = {}
    if status != "skipped" and stage in verify.MANIFEST_STAGES:  # _SUCCESS carries the executor's count
        retried = ctx.run_storage.read_json(success_key).get("retried", {})
    return StageOutcome(stage, status, str(output or ""), seconds, failures=failures, retried=retried,
                        worked=worked)


def run_pipeline(cfg: PipelineConfig, stages: list[str] | tuple[str, ...] = STAGES,
                 force: bool = False, datasets: RunDatasets | None = None) -> PipelineResult:
    """Run ``stages`` (in pipeline order) for ``cfg``'s run folder (docs/architecture.md, "The pipeline").
    ``datasets``: the run's datasets as the preflight listed them (listed here when not given)."""
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ConfigError(f"stages: unknown {unknown}; expected a subset of {', '.join(STAGES)}")
    stages = [s for s in STAGES if s in stages]
    if {"finetune", "evaluate"} & set(stages) and not cfg.run.all_eval_scenes():
        # Refused before any mapping, not after an hour of it at the last stage.
        raise ConfigError("run.eval_scenes: empty (and no run.eval_datasets), but finetune and evaluate run on "
                          "held-out scenes; name them (e.g. --set 'run.eval_scenes=[s00005]') or leave those "
                          "stages out with --stages")
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    # One driver per run folder: a second `marepo run` (or job) on it is refused with the holder named.
    lease = driver_lease.acquire(run_storage)
    try:
        return _run_with_lease(cfg, stages, force, run_storage, lease, datasets or RunDatasets(cfg.run))
    finally:
        lease.release()


def _run_with_lease(cfg: PipelineConfig, stages: list[str], force: bool, run_storage,
                    lease: driver_lease.DriverLease, datasets: RunDatasets) -> PipelineResult:
    precisions = cfg.resolved_precisions()
    log.info("precision on this machine (each unit records its own): %s",
             "; ".join(f"{k} {v}" for k, v in precisions.items()))
    # A config taken without --force (the run produced nothing) still gets a new MLflow pipeline run:
    # the old one's params describe the old settings.
    changed = check_and_write_config(run_storage, cfg, force,
                                     {f"precision of {k} on the driver's machine": v for k, v in precisions.items()})
    fingerprint = config_fingerprint(cfg)
    tracking_uri, parent_run_id = tracking.open_pipeline_run(cfg, run_storage, fingerprint, force or bool(changed))
    tracking.log_params(tracking.client(tracking_uri), parent_run_id,
                        {f"resolved_precision.{k}": v for k, v in precisions.items()})
    dataset_changes = _save_listing(datasets, run_storage, stages)
    ctx = StageContext(run_storage, tracking_uri, parent_run_id, force, LazyRay(cfg.ray), datasets)
    outcomes: list[StageOutcome] = []
    try:
        _run_stages(cfg, stages, ctx, lease, outcomes, inputs_changed=bool(dataset_changes))
    finally:
        ok = all(o.status in ("ran", "skipped") for o in outcomes) and len(outcomes) == len(stages)
        tracking.finish_run(tracking_uri, parent_run_id, "FINISHED" if ok else "FAILED")
        ctx.ray.shutdown()
    return PipelineResult(cfg.run.name, run_storage.uri_of(""), fingerprint, outcomes, tracking_uri,
                          cfg.mlflow.experiment, parent_run_id, ctx.ray.dashboard_url, _read_eval_table(run_storage),
                          ray_started=ctx.ray.started, dataset_changes=dataset_changes,
                          experiment_id=tracking.client(tracking_uri).get_run(parent_run_id).info.experiment_id)


def _save_listing(datasets: RunDatasets, run_storage, stages: list[str]) -> list[str]:
    """Save this invocation's dataset listing with the run (:meth:`RunDatasets.save`) where a stage plans
    from it; returns the datasets that changed since the last saved listing, each logged."""
    if not set(stages) & set(DATASET_STAGES):
        return []
    changes = datasets.save(run_storage)
    for line in changes:
        log.warning("dataset %s", line)
    return changes


def _run_stages(cfg: PipelineConfig, stages: list[str], ctx: StageContext, lease: driver_lease.DriverLease,
                outcomes: list[StageOutcome], inputs_changed: bool = False) -> None:
    """Skip, call or block each stage in order, appending its outcome to ``outcomes`` (also when a
    later one raises) and recording it on the pipeline's MLflow run. ``inputs_changed``: a dataset's
    listing differs from the last run's, so the stages that plan from it are called even if done (their
    units' fingerprints decide what is stale)."""
    mlc = tracking.client(ctx.tracking_uri)
    blocked = ""
    # Once a stage has produced something new, later stages are called even if their _SUCCESS exists:
    # they decide themselves (from their fingerprints) whether the new inputs change anything.
    upstream_changed = False
    with Progress("pipeline stages", total=len(stages), logger=log) as bar:
        for stage in stages:
            lease.check()
            if blocked:
                outcomes.append(StageOutcome(stage, "not run", error=f"stage {blocked} did not complete"))
            # Checked also when the stage is called anyway: a damaged stage is reopened, so that the
            # call redoes the damage instead of returning at its _SUCCESS.
            elif (_already_done(cfg, ctx, stage) and not ctx.force and not upstream_changed
                  and not (inputs_changed and stage in DATASET_STAGES)):
                log.info("stage %s: already done (%s/_SUCCESS), skipping", stage, STAGE_FOLDER[stage])
                outcomes.append(StageOutcome(stage, "skipped", ctx.run_storage.uri_of(STAGE_FOLDER[stage])))
            else:
                log.info("stage %s: running", stage)
                if stage in RAY_STAGES:
                    ctx.ray.start()
                outcome = _run_one(stage, cfg, ctx)
                outcomes.append(outcome)
                upstream_changed = upstream_changed or outcome.status != "skipped"
                if outcome.status == "failed" or (outcome.status == "incomplete" and not outcome.failures):
                    blocked = stage
            bar.update()
            mlc.set_tag(ctx.parent_run_id, f"marepo.stage.{stage}", outcomes[-1].status)
            if outcomes[-1].status in ("ran", "incomplete"):
                mlc.log_metric(ctx.parent_run_id, f"units_retried.{stage}", len(outcomes[-1].retried))


def _already_done(cfg: PipelineConfig, ctx: StageContext, stage: str) -> bool:
    """Done before this invocation: ``_SUCCESS``, no open failure, and its manifest still matches storage
    (and the registry; a damaged stage is reopened, :func:`pipelines.store.verify.stage_intact`)."""
    return stage_done(ctx.run_storage, stage) and verify.stage_intact(
        ctx.run_storage, stage, deep=_verifies_checksums(cfg, stage),
        external=lambda row: registry.entry_problem(ctx.tracking_uri, row))
