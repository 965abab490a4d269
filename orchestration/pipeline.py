"""The whole pipeline for one run folder: ``map -> generate -> train -> finetune -> evaluate``.

:func:`run_pipeline` is what ``marepo run`` (and a submitted Ray Job) executes:

0. the run's driver lease is taken (:mod:`pipelines.store.driver_lease`): a second driver on the same
   run folder is refused, naming the one at work;
1. the resolved config is compared with ``<storage>/<run>/config.yaml`` if the run exists: a change in
   an output-determining setting stops the run with the changed keys listed (``--force`` continues;
   the stages' own fingerprints then decide which units are stale), else the config is written;
2. Ray is started or joined (:func:`orchestration.runtime.init_ray`);
3. the pipeline's MLflow parent run is created, or reopened from the record in the run folder;
4. the stages run in order. A stage whose ``_SUCCESS`` is on storage, that has no open failure and
   whose manifest still matches storage (:mod:`pipelines.store.verify`: every listed object present with its
   size, every unit marker present) is skipped; any other stage is called (each stage is idempotent,
   skips its finished units itself and redoes the damaged ones, in the same MLflow runs);
5. the summary says what ran, what was skipped, what failed, where the outputs are, the evaluation
   table and how to open MLflow and the Ray dashboard. Nothing is reported as done that storage does
   not show as done: a stage that raised, or left failed/quarantined units, makes the exit code 1.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from hashlib import sha256
from typing import Any

import yaml

from marepo.config import ConfigError, to_dict
from marepo.logs import Progress
from pipelines.store import driver_lease, placement, verify
from pipelines.config import PipelineConfig

log = logging.getLogger(__name__)

STAGES: tuple[str, ...] = ("map", "generate", "train", "finetune", "evaluate")
# Folder of each stage in the run layout (docs/architecture.md); its ``_SUCCESS`` marks completion.
STAGE_FOLDER: dict[str, str] = {"map": "map", "generate": "generate", "train": "train",
                                "finetune": "finetune", "evaluate": "eval"}
CONFIG_KEY = "config.yaml"
MLFLOW_RECORD_KEY = "_pipeline/mlflow_run.json"


class PipelineError(RuntimeError):
    """The pipeline cannot start (e.g. the run folder holds a different config); nothing was run."""


# --- config identity ---------------------------------------------------------------------------------

def output_config(cfg: PipelineConfig | dict) -> dict:
    """The resolved config without its placement settings (:mod:`pipelines.store.placement`): what determines
    the run's outputs."""
    return placement.without_placement(to_dict(cfg) if not isinstance(cfg, dict) else json.loads(json.dumps(cfg)))


def config_fingerprint(cfg: PipelineConfig | dict) -> str:
    """12 hex digits identifying the output-determining config (stable across key order)."""
    canonical = json.dumps(output_config(cfg), sort_keys=True, separators=(",", ":"))
    return sha256(canonical.encode()).hexdigest()[:12]


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: data}


def config_diff(saved: dict, current: dict) -> list[str]:
    """``key: saved -> current`` lines for every output-determining leaf that differs."""
    old, new = _flatten(output_config(saved)), _flatten(output_config(current))
    lines = []
    for key in sorted(set(old) | set(new)):
        if old.get(key, "<absent>") != new.get(key, "<absent>"):
            lines.append(f"{key}: {old.get(key, '<absent>')!r} -> {new.get(key, '<absent>')!r}")
    return lines


def check_and_write_config(run_storage, cfg: PipelineConfig, force: bool) -> list[str]:
    """Write the resolved config as the run's ``config.yaml``; refuse (PipelineError) if the run was
    made with different output-determining settings, unless ``force``. Returns the differing keys."""
    current = to_dict(cfg)
    changed: list[str] = []
    if run_storage.exists(CONFIG_KEY):
        where = run_storage.uri_of(CONFIG_KEY)
        try:
            saved = yaml.safe_load(run_storage.read_bytes(CONFIG_KEY))
        except yaml.YAMLError as exc:
            raise PipelineError(f"{where}: not valid YAML ({exc}); fix or remove it") from None
        if not isinstance(saved, dict):
            raise PipelineError(f"{where}: expected a mapping of config sections")
        changed = config_diff(saved, current)
        if changed and not force:
            raise PipelineError(
                f"run '{cfg.run.name}' at {run_storage.uri_of('')} was made with a different config "
                f"({where}); changed output-determining settings:\n  " + "\n  ".join(changed) +
                "\nUse a new run name (--set run.name=...) or pass --force to continue this run with the "
                "new settings (stale units are then detected by their fingerprints).")
        if changed:
            log.warning("--force: continuing run '%s' with changed settings: %s", cfg.run.name, "; ".join(changed))
    run_storage.write_bytes(CONFIG_KEY, yaml.safe_dump(current, sort_keys=False).encode())
    return changed


# --- stages ------------------------------------------------------------------------------------------

@dataclass
class StageContext:
    """What every stage call gets besides the config."""

    run_storage: Any  # pipelines.store.storage.Storage rooted at <storage>/<run>
    tracking_uri: str
    parent_run_id: str
    force: bool


def _run_map(cfg: PipelineConfig, ctx: StageContext) -> str:
    from orchestration.executor import run_map
    from orchestration.stage_tracking import run_tracked
    return run_tracked(cfg, ctx, "map", lambda on_report: run_map(cfg, force=ctx.force, on_report=on_report))


def _run_generate(cfg: PipelineConfig, ctx: StageContext) -> str:
    from orchestration.executor import run_generate
    from orchestration.stage_tracking import run_tracked
    return run_tracked(cfg, ctx, "generate",
                       lambda on_report: run_generate(cfg, force=ctx.force, on_report=on_report))


def _run_train(cfg: PipelineConfig, ctx: StageContext) -> str:
    from orchestration.train_runner import run_train
    return run_train(cfg, parent_run_id=ctx.parent_run_id, run_storage=ctx.run_storage,
                     tracking_uri=ctx.tracking_uri)


def _run_finetune(cfg: PipelineConfig, ctx: StageContext) -> str:
    from orchestration.eval_runner import run_finetune
    return run_finetune(cfg, parent_run_id=ctx.parent_run_id, run_storage=ctx.run_storage,
                        tracking_uri=ctx.tracking_uri)


def _run_evaluate(cfg: PipelineConfig, ctx: StageContext) -> str:
    from orchestration.eval_runner import run_evaluate
    return run_evaluate(cfg, parent_run_id=ctx.parent_run_id, run_storage=ctx.run_storage,
                        tracking_uri=ctx.tracking_uri)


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


@dataclass
class StageOutcome:
    stage: str
    # "ran", "skipped" (already done before this invocation), "incomplete" (returned but left failed
    # units or no _SUCCESS), "failed" (raised), "not run" (an earlier stage failed).
    status: str
    output: str = ""
    seconds: float = 0.0
    error: str = ""
    failures: list[str] = field(default_factory=list)
    # unit key -> retries Ray needed (a worker died or the unit raised), from the stage's _SUCCESS
    retried: dict[str, int] = field(default_factory=dict)


@dataclass
class PipelineResult:
    run_name: str
    run_uri: str
    config_fingerprint: str
    outcomes: list[StageOutcome]
    tracking_uri: str
    experiment: str
    mlflow_run_id: str
    dashboard_url: str
    eval_table: str

    @property
    def ran(self) -> list[str]:
        return [o.stage for o in self.outcomes if o.status == "ran"]

    @property
    def skipped(self) -> list[str]:
        return [o.stage for o in self.outcomes if o.status == "skipped"]

    @property
    def ok(self) -> bool:
        return all(o.status in ("ran", "skipped") for o in self.outcomes)

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1

    def summary(self) -> str:
        lines = [f"\n== marepo run '{self.run_name}' (config {self.config_fingerprint}) at {self.run_uri}"]
        for o in self.outcomes:
            where = f" -> {o.output}" if o.output else ""
            took = f" in {o.seconds:.1f}s" if o.status in ("ran", "incomplete", "failed") else ""
            lines.append(f"  {o.stage:<9} {o.status.upper():<10}{took}{where}")
            if o.error:
                lines.append("            error: " + o.error.strip().replace("\n", "\n            "))
            for failure in o.failures:
                lines.append(f"            unit {failure}")
            if o.retried:
                lines.append(f"            {len(o.retried)} unit(s) retried by Ray after a worker died or the "
                             "unit raised: " + ", ".join(f"{k} ({n}x)" for k, n in sorted(o.retried.items())))
        lines.append(f"  ran: {', '.join(self.ran) or 'nothing'}; skipped as already done: "
                     f"{', '.join(self.skipped) or 'nothing'}")
        if self.eval_table:
            lines += ["", self.eval_table.rstrip()]
        lines.append("")
        lines.append(f"MLflow: experiment '{self.experiment}', pipeline run {self.mlflow_run_id}; "
                     + mlflow_open_hint(self.tracking_uri))
        lines.append(f"Ray dashboard: {self.dashboard_url or 'off for this local run (--set ray.include_dashboard=true)'}")
        if not self.ok:
            lines += next_steps(self.outcomes, self.run_name)
        return "\n".join(lines) + "\n"


# Errors a plain rerun repeats: the input or the settings must change first.
_NEEDS_A_FIX = ("DatasetError", "ConfigError", "FingerprintMismatch", "PipelineError", "HeadQualityError")


def next_steps(outcomes: list[StageOutcome], run_name: str) -> list[str]:
    """What to do about an incomplete run: "rerun" only where a rerun can help (a crash, a lost worker,
    damaged objects), "fix, then rerun" where it repeats the failure (bad input, changed settings)."""
    quarantined = [f for o in outcomes for f in o.failures if "(quarantined," in f]
    needs_fix = [o for o in outcomes if o.status == "failed" and o.error.startswith(_NEEDS_A_FIX)]
    # A damaged shard (pipelines.stages.train_data.ShardUnreadable, possibly wrapped by Ray Train): only a run
    # that includes generate repairs it; with generate among the stages, the plain rerun does.
    damaged = [o for o in outcomes if o.status == "failed" and "ShardUnreadable" in o.error]
    if damaged and not any(o.stage == "generate" for o in outcomes):
        needs_fix += damaged
    rerunnable = [o for o in outcomes if o.status in ("failed", "incomplete") and o not in needs_fix
                  and (o.status == "failed" or len(o.failures) > sum("(quarantined," in f for f in o.failures))]
    lines = []
    if quarantined:
        lines.append(f"QUARANTINED: {len(quarantined)} unit(s) have bad input (the first root problem of each is "
                     "listed above): fix the dataset (`marepo datasets validate DATASET` lists every problem; "
                     "a head below the map.* quality gates needs other mapping settings), then rerun; "
                     "a rerun without a fix quarantines them again. The other scenes' results are kept.")
    if needs_fix:
        what = ("rerun with generate among --stages (it redoes the damaged units)" if needs_fix[0] in damaged
                else "fix the cause named in its error, then rerun")
        lines.append(f"PIPELINE STOPPED at {needs_fix[0].stage}: {what}; the same command alone repeats it.")
    if rerunnable or not lines:
        lines.append(f"PIPELINE INCOMPLETE: rerun the same command to continue run '{run_name}' "
                     "(finished units are kept; damaged ones are found and redone).")
    return lines


def shown_uri(uri: str) -> str:
    """A tracking URI fit for logs: a server's user-info removed (a local SQLite path has none)."""
    from orchestration.tracking import redact_value
    return redact_value(uri) if uri.startswith(("http://", "https://")) else uri


def mlflow_open_hint(tracking_uri: str) -> str:
    if tracking_uri.startswith(("http://", "https://")):
        return f"open {shown_uri(tracking_uri)}"
    return f"view with: mlflow ui --backend-store-uri {tracking_uri} --host 127.0.0.1"


def _read_eval_table(run_storage) -> str:
    key = f"{STAGE_FOLDER['evaluate']}/table.md"
    return run_storage.read_bytes(key).decode() if run_storage.exists(key) else ""


def _completion_records(run_storage, stage: str) -> tuple[dict[str, bytes], bytes | None]:
    """The stage's unit markers (by key) and its ``_SUCCESS``: what changes when it does work."""
    markers = {key: run_storage.read_bytes(key) for key in run_storage.list(f"_markers/{stage}/")}
    success_key = f"{STAGE_FOLDER[stage]}/_SUCCESS"
    return markers, (run_storage.read_bytes(success_key) if run_storage.exists(success_key) else None)


def _did_work(before: tuple[dict, bytes | None], after: tuple[dict, bytes | None]) -> bool:
    (markers_0, success_0), (markers_1, success_1) = before, after
    if markers_0 or markers_1:
        # Unit markers are create-only: a new or redone unit changes them. A stage that only had its
        # manifest/_SUCCESS left to write also did work.
        return markers_0 != markers_1 or success_0 is None
    return success_0 != success_1


def _run_one(stage: str, cfg: PipelineConfig, ctx: StageContext) -> StageOutcome:
    before = _completion_records(ctx.run_storage, stage)
    t0 = time.monotonic()
    try:
        output = STAGE_RUNNERS[stage](cfg, ctx)
    except Exception as exc:  # noqa: BLE001 - reported in the summary and the exit code, not swallowed
        log.exception("stage %s failed", stage)
        return StageOutcome(stage, "failed", seconds=time.monotonic() - t0, error=f"{type(exc).__name__}: {exc}",
                            failures=open_failures(ctx.run_storage, stage))
    seconds = time.monotonic() - t0
    failures = open_failures(ctx.run_storage, stage)
    success_key = f"{STAGE_FOLDER[stage]}/_SUCCESS"
    if not ctx.run_storage.exists(success_key):
        return StageOutcome(stage, "incomplete", str(output or ""), seconds,
                            error=f"no {STAGE_FOLDER[stage]}/_SUCCESS written", failures=failures)
    if failures:
        status = "incomplete"
    else:
        # Called because an earlier stage changed, but everything was already done: say so.
        status = "ran" if _did_work(before, _completion_records(ctx.run_storage, stage)) else "skipped"
    retried = {}
    if status != "skipped" and stage in verify.MANIFEST_STAGES:  # _SUCCESS carries the executor's count
        retried = ctx.run_storage.read_json(success_key).get("retried", {})
    return StageOutcome(stage, status, str(output or ""), seconds, failures=failures, retried=retried)


def run_pipeline(cfg: PipelineConfig, stages: list[str] | tuple[str, ...] = STAGES,
                 force: bool = False) -> PipelineResult:
    """Run ``stages`` (in pipeline order) for ``cfg``'s run folder; see the module docstring."""
    from pipelines.store.storage import Storage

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
        return _run_with_lease(cfg, stages, force, run_storage, lease)
    finally:
        lease.release()


def _run_with_lease(cfg: PipelineConfig, stages: list[str], force: bool, run_storage,
                    lease: driver_lease.DriverLease) -> PipelineResult:
    from orchestration import tracking
    from orchestration.runtime import init_ray, tracking_uri_for

    check_and_write_config(run_storage, cfg, force)
    fingerprint = config_fingerprint(cfg)

    tracking_uri = tracking_uri_for(cfg, run_storage)
    tracking.experiment_id(tracking_uri, cfg.mlflow.experiment)  # created beside a local store
    if force and run_storage.exists(MLFLOW_RECORD_KEY):
        # The parent run's params describe the old settings; forcing new ones starts a new parent run.
        run_storage.delete(MLFLOW_RECORD_KEY)
    parent_run_id, resumed = tracking.resume_or_start(
        run_storage, MLFLOW_RECORD_KEY, tracking_uri, cfg.mlflow.experiment, None, "pipeline",
        output_config(cfg), run_name=f"pipeline:{cfg.run.name}")
    mlc = tracking.client(tracking_uri)
    mlc.set_tag(parent_run_id, tracking.RUN_TAG, cfg.run.name)
    mlc.set_tag(parent_run_id, "marepo.config_fingerprint", fingerprint)
    log.info("%s MLflow pipeline run %s (%s)", "resumed" if resumed else "started", parent_run_id,
             shown_uri(tracking_uri))

    ray_handle = init_ray(cfg.ray)
    dashboard_url = _dashboard_url(ray_handle)
    ctx = StageContext(run_storage, tracking_uri, parent_run_id, force)
    outcomes: list[StageOutcome] = []
    blocked = ""
    # Once a stage has produced something new, later stages are called even if their _SUCCESS exists:
    # they decide themselves (from their fingerprints) whether the new inputs change anything.
    upstream_changed = False
    try:
        with Progress("pipeline stages", total=len(stages), logger=log) as bar:
            for stage in stages:
                lease.check()
                if blocked:
                    outcomes.append(StageOutcome(stage, "not run", error=f"stage {blocked} did not complete"))
                elif not force and not upstream_changed and stage_done(run_storage, stage) and \
                        verify.stage_intact(run_storage, stage, deep=_verifies_checksums(cfg, stage)):
                    log.info("stage %s: already done (%s/_SUCCESS), skipping", stage, STAGE_FOLDER[stage])
                    outcomes.append(StageOutcome(stage, "skipped",
                                                 run_storage.uri_of(STAGE_FOLDER[stage])))
                else:
                    log.info("stage %s: running", stage)
                    outcome = _run_one(stage, cfg, ctx)
                    outcomes.append(outcome)
                    upstream_changed = upstream_changed or outcome.status != "skipped"
                    if outcome.status == "failed" or (outcome.status == "incomplete" and not outcome.failures):
                        blocked = stage
                bar.update()
                mlc.set_tag(parent_run_id, f"marepo.stage.{stage}", outcomes[-1].status)
                if outcomes[-1].status in ("ran", "incomplete"):
                    mlc.log_metric(parent_run_id, f"units_retried.{stage}", len(outcomes[-1].retried))
    finally:
        ok = all(o.status in ("ran", "skipped") for o in outcomes) and len(outcomes) == len(stages)
        tracking.finish_run(tracking_uri, parent_run_id, "FINISHED" if ok else "FAILED")
        ray_handle.shutdown()

    return PipelineResult(cfg.run.name, run_storage.uri_of(""), fingerprint, outcomes, tracking_uri,
                          cfg.mlflow.experiment, parent_run_id, dashboard_url, _read_eval_table(run_storage))


def _dashboard_url(ray_handle) -> str:
    url = getattr(ray_handle, "dashboard_url", "") or ""
    if url and "://" not in url:
        url = f"http://{url}"
    return url


# --- status across all stages ------------------------------------------------------------------------

def pipeline_status(cfg: PipelineConfig, run_storage) -> dict:
    """:func:`pipelines.store.status.run_status` (the unit-based stages) completed with an entry for every
    stage of the pipeline that has no unit records, e.g. ``train``: done from its ``_SUCCESS``, progress
    and ETA from its checkpoints. Read-only: safe while a run or job is in progress."""
    from pipelines.store.status import run_status
    report = run_status(cfg, run_storage)
    present = {st["stage"] for st in report["stages"]}
    report["stages"] += [_whole_stage_status(cfg, run_storage, s, report["driver"]) for s in STAGES
                         if s not in present]
    order = {stage: i for i, stage in enumerate(STAGES)}
    report["stages"].sort(key=lambda st: order.get(st["stage"], len(STAGES)))
    return report


def _whole_stage_status(cfg: PipelineConfig, run_storage, stage: str, driver: dict | None) -> dict:
    """The schema of :func:`pipelines.store.status.stage_status` for a stage that is one unit of work: done
    (``_SUCCESS``), pending (nothing written yet), else running while the run's driver lives and
    interrupted once it is gone (no ETA then)."""
    from pipelines.store.status import STATES, driver_gone
    success_key = f"{STAGE_FOLDER[stage]}/_SUCCESS"
    done = run_storage.exists(success_key)
    detail, eta_s, rate = "", (0.0 if done else None), 0.0
    if stage == "train" and not done:
        detail, eta_s, rate = _train_progress(cfg, run_storage)
    if done:
        state = "done"
    elif not run_storage.list(f"{STAGE_FOLDER[stage]}/"):
        state = "pending"
    else:
        state = "running" if driver is not None and not driver_gone(driver) else "interrupted"
    if state != "running":
        eta_s = 0.0 if done else None
    counts = {s: int(s == state) for s in STATES}
    return {"stage": stage, "total": 1, "counts": counts, "rows": 0, "bytes": 0, "units_per_s": rate,
            "eta_s": eta_s, "success": done, "units": {stage: {"state": state}}, "problems": {},
            "detail": detail}


def _train_progress(cfg: PipelineConfig, run_storage) -> tuple[str, float | None, float]:
    """``(detail, eta_s, epochs_per_s)`` from the training checkpoints on storage."""
    from orchestration.train_runner import train_prefix
    prefix = f"{train_prefix(cfg.train)}/checkpoint_"
    metas = sorted(k for k in run_storage.list(prefix) if k.endswith("/meta.json"))
    if not metas:
        return "no checkpoint yet", None, 0.0
    points = [run_storage.read_json(k) for k in metas[-2:]]
    last, total = points[-1], cfg.regressor.optim.epochs
    age_s = time.time() - float(last["time"])
    detail = (f"last checkpoint: epoch {last['epoch']}/{total}, step {last['global_step']}, "
              f"{age_s:.0f}s ago")
    if len(points) < 2 or points[1]["time"] <= points[0]["time"] or points[1]["epoch"] <= points[0]["epoch"]:
        return detail, None, 0.0
    rate = (points[1]["epoch"] - points[0]["epoch"]) / (points[1]["time"] - points[0]["time"])
    return detail, max(total - last["epoch"], 0) / rate, rate
