"""Runs the units of a stage on Ray: skip what is done, submit the rest, retry, quarantine, report.

The executor knows nothing of the data (it sees :class:`pipelines.store.units.StageDef` and units); the
stage functions know nothing of Ray (datatrove style). One Ray task per unit runs
:func:`pipelines.store.markers.run_unit` with the stage's resources. Ray retries a task whose worker died
(SIGKILL, OOM, node loss) and, with ``retry_exceptions=True``, one that raised, up to
``max_retries`` times; exceptions meaning "bad input" are quarantined by ``run_unit`` without retry.

A bounded window of tasks is submitted at a time, the next one as each returns (:func:`in_flight_window`):
waiting on a window keeps the scheduling loop O(units) (a wait on every pending task after each
completion is O(units^2)). The window is twice the units the cluster can run at once, its autoscaler's
node groups at their ``max_workers`` counted in (their demand is what makes it launch nodes), between
:data:`MIN_IN_FLIGHT` and :data:`MAX_IN_FLIGHT`: every slot stays busy, and the driver's memory does not
grow with the stage. Ray's core worker holds ~16 KB of native memory per submitted, unfinished task
(measured: ``benchmarks/ray_driver_memory.py``), and a window of 1,024 on a 2-slot cluster was ~16 MB of
driver RSS that grew with the units up to the window.

Task workers are reused between tasks (``max_calls=0``, also for GPU tasks, where Ray's default is 1),
so per-process caches in the stage functions (e.g. the encoder of ``generate``) are loaded once per
worker. What the driver frees while it plans and collects goes back to the OS after the planning, every
window of results and at the stage's end, its unreachable cycles freed first after the planning and at
the end (:func:`orchestration.runtime.release_free_memory`).
"""

from __future__ import annotations

import itertools
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import ray

from marepo.logs import Progress
from orchestration.autoscaler import NodeType, autoscaler_word
from orchestration.preflight import StageRequest, cluster_node_types, shape, slots
from orchestration.runtime import forward_s3_env, init_ray, release_free_memory
from orchestration.schedule_wait import ScheduleWatch
from pipelines.stages import generate, map_stage
from pipelines.store import faults, markers
from pipelines.store.dataset_source import RunDatasets
from pipelines.store.manifest import settled_units, write_manifest
from pipelines.store.storage import Storage
from pipelines.store.units import StageDef, Unit, resolve_scenes

log = logging.getLogger(__name__)

MAX_IN_FLIGHT = 1024  # tasks submitted and not yet returned, at most (a node group without max_workers)
MIN_IN_FLIGHT = 32  # at least: a small cluster's next units are queued before its running ones return


class StageFailed(RuntimeError):
    """Some units of a stage failed after their retries (their records are under ``_failures/``)."""


class StageUnschedulable(StageFailed):
    """No unit of a stage (or the train stage's worker group, :func:`orchestration.train_runner._fit`)
    started within ``ray.schedule_timeout_s``: the cluster cannot (or did not) give them a node. Finished
    units and checkpoints are kept; a rerun continues."""


class AllQuarantined(StageFailed):
    """Every unit of a stage was quarantined (bad input): the stage made nothing and is not complete."""


@dataclass
class StageReport:
    stage: str
    done_now: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)       # unit key -> reason
    quarantined: dict[str, str] = field(default_factory=dict)  # unit key -> reason
    redone: dict[str, str] = field(default_factory=dict)       # unit key -> why it was pending
    rows: int = 0
    bytes: int = 0
    seconds: float = 0.0
    attempts: dict[str, int] = field(default_factory=dict)
    # unit key -> attempts Ray made beyond the first in this invocation (a worker died, or the unit
    # raised and was retried): the number a stage's MLflow run logs and the run summary shows.
    retried: dict[str, int] = field(default_factory=dict)
    # unit key -> marker of every done unit (skipped or done now), read or returned once per stage
    markers: dict[str, dict] = field(default_factory=dict)

    @property
    def units_per_s(self) -> float:
        return len(self.done_now) / self.seconds if self.seconds > 0 else 0.0

    @property
    def rows_per_s(self) -> float:
        return self.rows / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        return (f"[{self.stage}] done now {len(self.done_now)}, skipped {len(self.skipped)}, "
                f"failed {len(self.failed)}, quarantined {len(self.quarantined)}, "
                f"retried {len(self.retried)}; {self.rows} rows, "
                f"{self.bytes / 2**20:.1f} MiB in {self.seconds:.1f}s ({self.units_per_s:.2f} units/s, "
                f"{self.rows_per_s:.1f} rows/s)")


def _run_unit_task(stage: StageDef, unit: Unit, storage) -> dict:
    # The Ray node goes into the unit's marker: which node did which unit, for audits and the cluster test.
    return markers.run_unit(stage, unit, storage, where={"ray_node_id": ray.get_runtime_context().get_node_id()})


def _reason(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[-1] if text else type(exc).__name__


def _count_retries(report: StageReport, key: str, last_attempt: int, first_attempt: dict[str, int]) -> None:
    retries = last_attempt - first_attempt[key]
    if retries > 0:
        report.retried[key] = retries
        log.warning("[%s] %s needed %d retr%s (a worker died or the unit raised; see %s)", report.stage, key,
                    retries, "y" if retries == 1 else "ies", markers.failure_key(report.stage, key.split("/", 1)[1]))


def _first_attempts(storage, stage: str, pending: list[Unit]) -> dict[str, int]:
    """The attempt number each pending unit starts with (to count Ray's retries): records are read only
    for the units that have one (two listings, not two reads per unit)."""
    recorded = set(storage.list(f"{markers.RUNNING}/{stage}/")) | set(storage.list(f"{markers.FAILURES}/{stage}/"))
    return {unit.key: 1 + (markers.previous_attempts(storage, unit)
                           if {markers.running_key(stage, unit.name), markers.failure_key(stage, unit.name)} & recorded
                           else 0)
            for unit in pending}


def unit_request(stage: StageDef) -> dict[str, float]:
    """What one unit of ``stage`` asks Ray for: CPU, GPU and its custom resources."""
    return {"CPU": stage.num_cpus, "GPU": stage.num_gpus, **(stage.resources or {})}


def request_shown(stage: StageDef) -> str:
    """What one unit of ``stage`` asks Ray for, as people read it, e.g. ``1 CPU, 1 marepo_map``."""
    return resources_shown(unit_request(stage))


def resources_shown(asked: dict[str, float]) -> str:
    """A Ray resource request as people read it, e.g. ``1 CPU, 1 marepo_map`` (zeros left out)."""
    return ", ".join(f"{v:g} {k}" for k, v in asked.items() if v) or "nothing"


def describe_cluster(autoscaling_config: str = "") -> tuple[str, str]:
    """``(node types, what the autoscaler says)`` of the connected cluster, for a stage that waits."""
    try:
        nodes, _ = cluster_node_types(autoscaling_config)
        shown = "; ".join(shape(n) for n in nodes) or "none"
    except Exception as exc:  # noqa: BLE001 - the message of a failing stage must still be written
        shown = f"unknown ({exc})"
    return shown, autoscaler_word(ray.get_runtime_context().gcs_address)


def in_flight_window(stage: StageDef, nodes: list[NodeType]) -> int:
    """How many of ``stage``'s tasks to keep submitted on a cluster of ``nodes`` (live nodes count once,
    an autoscaler group ``count`` times, one without a bound makes it :data:`MAX_IN_FLIGHT`): twice the
    units they run at once, between :data:`MIN_IN_FLIGHT` and :data:`MAX_IN_FLIGHT`."""
    request = StageRequest(stage.name, 1, unit_request(stage))
    at_once = 0
    for node in nodes:
        fits = slots(request, node)
        if fits and node.count < 0:
            return MAX_IN_FLIGHT
        at_once += fits * node.count
    return min(MAX_IN_FLIGHT, max(MIN_IN_FLIGHT, 2 * at_once))


def _cluster_nodes(autoscaling_config: str) -> list[NodeType] | None:
    """The connected cluster's node types (:func:`orchestration.preflight.cluster_node_types`); None
    where they cannot be read (the window is then :data:`MAX_IN_FLIGHT`)."""
    try:
        return cluster_node_types(autoscaling_config)[0]
    except Exception as exc:  # noqa: BLE001 - a stage runs without knowing its cluster's size
        log.warning("the cluster's node types could not be read (%s): up to %d tasks in flight", exc, MAX_IN_FLIGHT)
        return None


def run_stage(stage: StageDef, units: list[Unit], storage, force: bool = False, verify: str = "size",
              runtime_env: dict | None = None, schedule_timeout_s: float = 900.0,
              autoscaling_config: str = "") -> StageReport:
    """Run ``units`` of ``stage`` on the connected Ray cluster; returns what happened.

    Raises :class:`pipelines.store.markers.FingerprintMismatch` (before running anything) when finished
    units were made from different inputs, unless ``force``, and :class:`StageUnschedulable` when the
    units in flight wait ``schedule_timeout_s`` with none started (:mod:`orchestration.schedule_wait`).
    """
    report = StageReport(stage.name)
    pending: list[Unit] = []
    mismatches: list[tuple[str, list[str]]] = []
    listing = markers.StageListing.read(storage, stage.name, [unit.name for unit in units])
    for unit in units:
        try:
            state, why = markers.inspect_unit(storage, unit, stage.outputs(unit), verify=verify, force=force,
                                              listing=listing)
        except markers.FingerprintMismatch as exc:
            mismatches.extend(exc.mismatches)
            continue
        if state == "done":
            report.skipped.append(unit.key)
            report.markers[unit.key] = listing.markers[unit.name]
        else:
            pending.append(unit)
            if why != "not started":
                report.redone[unit.key] = why
    if mismatches:
        raise markers.FingerprintMismatch(mismatches)
    log.info("[%s] %d units: %d done, %d to run", stage.name, len(units), len(report.skipped), len(pending))
    if pending:  # the stage's completion summary no longer holds (pipelines.store.manifest writes it again)
        storage.delete(f"{stage.name}/_SUCCESS")

    options = dict(num_cpus=stage.num_cpus, num_gpus=stage.num_gpus, max_retries=stage.max_retries,
                   retry_exceptions=True)
    if stage.resources:
        options["resources"] = dict(stage.resources)
    if runtime_env:
        options["runtime_env"] = runtime_env
    task = ray.remote(max_calls=0)(_run_unit_task).options(**options)
    nodes = _cluster_nodes(autoscaling_config) if pending else None
    window = MAX_IN_FLIGHT if nodes is None else in_flight_window(stage, nodes)
    t0 = time.monotonic()
    first_attempt = _first_attempts(storage, stage.name, pending)
    watch = ScheduleWatch(storage, stage.name, request_shown(stage), schedule_timeout_s, first_attempt,
                          lambda: describe_cluster(autoscaling_config))
    try:
        _run_units(stage, task, storage, report, pending, first_attempt, watch, len(units), window)
    finally:
        watch.clear()
    report.seconds = time.monotonic() - t0
    log.info("%s", report.summary())
    return report


def _run_units(stage: StageDef, task, storage, report: StageReport, pending: list[Unit],
               first_attempt: dict[str, int], watch: ScheduleWatch, total: int, window: int) -> None:
    """Submit ``pending``'s units, at most ``window`` in flight, and collect each outcome into ``report``;
    the units still waiting are cancelled when ``watch`` finds the wait overdue (:class:`StageUnschedulable`)."""
    queue = iter(pending)
    inflight: dict = {}
    done = 0
    if pending:
        log.info("[%s] up to %d units in flight", stage.name, window)
        release_free_memory()  # the planning's transient (listing, manifests, the encoder's hash)
    with Progress(f"{stage.name} units", total=total, logger=log, initial=len(report.skipped)) as bar:
        while True:
            for unit in itertools.islice(queue, window - len(inflight)):
                inflight[task.remote(stage, unit, storage)] = unit
            if not inflight:
                break
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=watch.poll_s)
            if not ready:
                message = watch.overdue({unit.key for unit in inflight.values()})
                if message:
                    for ref in inflight:
                        ray.cancel(ref)
                    raise StageUnschedulable(message)
                continue
            unit = inflight.pop(ready[0])
            watch.progress()
            _record_result(report, storage, unit, ready[0], first_attempt)
            bar.update()
            done += 1
            if done % window == 0:  # what the driver freed meanwhile goes back to the OS (the collector
                release_free_memory(collect_garbage=False)  # runs by itself: freeze_startup_objects)
    release_free_memory()


def _record_result(report: StageReport, storage, unit: Unit, ref, first_attempt: dict[str, int]) -> None:
    """Add the outcome of ``unit``'s returned task ``ref`` to ``report``."""
    try:
        result = ray.get(ref)
    except Exception as exc:  # the task failed after all its retries
        reason = _reason(exc)
        report.failed[unit.key] = reason
        _count_retries(report, unit.key, markers.previous_attempts(storage, unit), first_attempt)
        # A killed worker could not write its own record; the driver writes the final one.
        markers.record_failure(storage, unit, markers.previous_attempts(storage, unit),
                               f"{type(exc).__name__}: {exc}", quarantined=False)
        log.error("[%s] %s failed: %s", report.stage, unit.key, reason)
        return
    report.attempts[unit.key] = result["attempt"]
    _count_retries(report, unit.key, result["attempt"], first_attempt)
    if result["status"] == "quarantined":
        report.quarantined[unit.key] = result["reason"]
        log.error("[%s] %s quarantined: %s", report.stage, unit.key, result["reason"])
    else:
        report.done_now.append(unit.key)
        report.markers[unit.key] = result["marker"]
        report.rows += result["rows"]
        report.bytes += result["bytes"]


# --- the dataset stages ------------------------------------------------------------------------------

def _task_runtime_env() -> dict | None:
    """Per-task env: the fault-injection switch of the tests, when the driver has it set."""
    value = os.environ.get(faults.FAULT_ENV)
    return forward_s3_env({"env_vars": {faults.FAULT_ENV: value}}) if value else None


# Called with the stage's report before the stage is finished or refused (the tracking of the stage).
OnReport = Callable[[StageReport], None] | None


def _finish(storage, stage: str, units: list[Unit], report: StageReport, made: str,
            on_report: OnReport = None) -> None:
    """Write the stage's manifest and ``_SUCCESS``, or raise when it is not complete. ``made``: what
    a finished unit gives, plural (``heads``), for the message of a stage whose units all failed."""
    if on_report is not None:
        on_report(report)
    # Every unit has returned and deleted its running record: the folders left empty record nothing.
    storage.remove_empty_folders(markers.RUNNING)
    if report.failed:
        lines = "\n".join(f"  {key}: {why}" for key, why in sorted(report.failed.items()))
        raise StageFailed(f"stage {stage}: {len(report.failed)} unit(s) failed after retries "
                          f"(records under {storage.uri_of('_failures/' + stage)}):\n{lines}\n"
                          "Rerun the same command to retry them; finished units are kept.")
    if report.quarantined and not report.done_now and not report.skipped:
        # A _SUCCESS here would call a stage complete that made nothing for the next one to read.
        records = sorted(storage.uri_of(markers.failure_key(stage, key.split("/", 1)[1]))
                         for key in report.quarantined)
        where = (f"record {records[0]}" if len(records) == 1
                 else f"records under {storage.uri_of(f'{markers.FAILURES}/{stage}')}")
        raise AllQuarantined(f"stage {stage}: 0 {made}, {len(records)} quarantined ({where})")
    write_manifest(storage, stage, units, report.quarantined, retried=report.retried, found=report.markers)


def _with_ray(cfg, fn):
    handle = init_ray(cfg.ray)
    try:
        return fn()
    finally:
        handle.shutdown()


def run_map(cfg, force: bool = False, on_report: OnReport = None, source: RunDatasets | None = None) -> str:
    """Stage ``map`` of ``cfg``'s run: every head on Ray, resumable. Returns the heads' location.
    ``on_report(report)`` sees the :class:`StageReport` before the stage's outcome is decided; ``source``:
    the run's datasets, listed already (``marepo run`` shares one listing), else listed here."""
    storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    source = source or RunDatasets(cfg.run)

    def go() -> str:
        train, evals = resolve_scenes(cfg.run, source)
        encoder_sha = map_stage.ensure_run_encoder(cfg, storage, force)
        units = map_stage.plan(cfg, train, evals, encoder_sha, source)
        report = run_stage(map_stage.stage_def(cfg), units, storage, force=force,
                           verify=cfg.map.verify, runtime_env=_task_runtime_env(),
                           schedule_timeout_s=cfg.ray.schedule_timeout_s,
                           autoscaling_config=cfg.ray.autoscaling_config)
        _finish(storage, map_stage.STAGE, units, report, "heads", on_report)
        return storage.uri_of("heads")

    return _with_ray(cfg, go)


def finished_map_markers(cfg, storage, source=None) -> dict[str, dict]:
    """Map markers (fingerprint, parts, objects) of the training scenes' heads that are done for the
    current config: from the finished map stage's manifest where it settles a head
    (:func:`pipelines.store.manifest.settled_units`: listings, no read per head), else from its marker."""
    source = source or RunDatasets(cfg.run)
    train, _ = resolve_scenes(cfg.run, source)
    encoder_sha = map_stage.ensure_run_encoder(cfg, storage, force=False)
    units = map_stage.plan(cfg, train, [], encoder_sha, source)
    done = settled_units(storage, map_stage.STAGE, units)
    rest = [unit for unit in units if unit.name not in done]
    if rest:
        listing = markers.StageListing.read(storage, map_stage.STAGE, [unit.name for unit in rest])
        for unit in rest:
            if markers.is_done(storage, unit.stage, unit.name, unit.fingerprint, listing=listing):
                done[unit.name] = listing.markers[unit.name]
    if not done:
        raise StageFailed(f"stage generate: no finished heads under {storage.uri_of('heads')}; run `map` first")
    return done


def run_generate(cfg, force: bool = False, on_report: OnReport = None, source: RunDatasets | None = None) -> str:
    """Stage ``generate`` of ``cfg``'s run: shards of every finished head. Returns the shards' location
    (``on_report`` and ``source`` as in :func:`run_map`)."""
    storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    source = source or RunDatasets(cfg.run)

    def go() -> str:
        train, _ = resolve_scenes(cfg.run, source)
        units = generate.plan(cfg, storage, train, finished_map_markers(cfg, storage, source), source)
        report = run_stage(generate.stage_def(cfg), units, storage, force=force, verify=cfg.generate.verify,
                           runtime_env=_task_runtime_env(), schedule_timeout_s=cfg.ray.schedule_timeout_s,
                           autoscaling_config=cfg.ray.autoscaling_config)
        _finish(storage, generate.STAGE, units, report, "units of shards", on_report)
        return storage.uri_of("shards")

    return _with_ray(cfg, go)


def run_generate_from_depth(cfg, force: bool = False) -> str:
    """Stage ``generate`` with true scene coordinates from the rendered depth instead of heads
    (:func:`pipelines.stages.generate.run_depth_unit`; no map stage needed): the same units, shards and
    manifest, so ``train`` runs on them unchanged. The upper-bound ablation of ``benchmarks/accuracy.py
    --coordinates depth``. Returns the shards' location."""
    storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)

    def go() -> str:
        source = RunDatasets(cfg.run)
        train, _ = resolve_scenes(cfg.run, source)
        units = generate.plan_depth(cfg, train, source)
        report = run_stage(generate.depth_stage_def(cfg), units, storage, force=force, verify=cfg.generate.verify,
                           runtime_env=_task_runtime_env(), schedule_timeout_s=cfg.ray.schedule_timeout_s,
                           autoscaling_config=cfg.ray.autoscaling_config)
        _finish(storage, generate.STAGE, units, report, "units of shards")
        return storage.uri_of("shards")

    return _with_ray(cfg, go)
