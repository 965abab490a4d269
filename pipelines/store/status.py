"""Progress of a run's stages from storage alone: works during a run and after a crash.

Per stage, each unit is in exactly one state, decided from its records (see :mod:`pipelines.store.markers`):

* ``done``: a completion marker exists (a corrupt one counts as pending: the next run redoes it);
* ``running``: a heartbeat record younger than three heartbeat intervals, whose process is not known
  to be gone (same host, pid no longer exists) and whose run's driver is not known to be dead;
* ``quarantined`` / ``failed``: a failure record (bad input / retries exhausted), no marker;
* ``interrupted``: a stale heartbeat, or a fresh one of a dead worker or of a dead driver's run, no marker;
* ``pending``: expected but without any record.

The moment the run's driver is known dead (:func:`pipelines.store.driver_lease.holder_state`: its process
is gone on this host, or its lease heartbeat is stale), nothing of the run is shown as running and no
ETA is given. A stage is ``complete`` when its ``_SUCCESS`` exists, no unit is left to do and its
manifest still matches storage (:func:`pipelines.store.verify.check_stage`, sizes from listings: cheap);
damaged units show as pending, the damage is listed.

Expected units come from :data:`EXPECTED_UNITS` (stage -> function of config, the run's datasets and its
records); a stage without one shows the units that have records. The datasets are never listed: status
plans from the listing the run's last ``marepo run`` saved (:meth:`RunDatasets.saved`); only a run folder
without one (stages run without ``marepo run``) lists the dataset, and the report says so. Records are read
from one listing per record root (``_markers``, ``_failures``, ``_running``) for all stages, then
:data:`pipelines.store.markers.MARKER_READ_THREADS` at a time, except the completion markers of a finished
stage whose manifest matches storage: its done units, rows and bytes come from the manifest (O(1) requests
whatever the stage's size), and it shows no rate (the run's summary and MLflow have it). Throughput is
measured over the last completions (so a resumed run's pause does not dilute it) and the ETA divides the
remaining units by it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from marepo.datasets import DatasetError
from pipelines.store import driver_lease, markers, verify
from pipelines.store.dataset_source import LISTING_KEY, RunDatasets
from pipelines.store.manifest import read_manifest
from pipelines.store.units import DIRECTIONS, resolve_scenes, unit_name

STATES = ("done", "running", "failed", "quarantined", "interrupted", "pending")
_RATE_WINDOW = 50


ROOTS = (markers.MARKERS, markers.FAILURES, markers.RUNNING)
Records = dict[str, dict[str, dict[str, dict | None]]]  # stage -> record root -> unit name -> record


def _map_units(cfg, source, records: Records) -> list[str]:
    train, evals = resolve_scenes(cfg.run, source)
    return [unit_name(s, d) for s in train for d in DIRECTIONS] + [unit_name(s, "orig") for s in evals]


def _generate_units(cfg, source, records: Records) -> list[str]:
    """One unit per training head; heads quarantined in ``map`` get none."""
    train, _ = resolve_scenes(cfg.run, source)
    of_map = records.get("map") or {root: {} for root in ROOTS}
    quarantined = {name for name, record in of_map[markers.FAILURES].items()
                   if (record or {}).get("quarantined") and name not in of_map[markers.MARKERS]}
    return [unit_name(s, d) for s in train for d in DIRECTIONS if unit_name(s, d) not in quarantined]


EXPECTED_UNITS: dict[str, Callable] = {"map": _map_units, "generate": _generate_units}
STAGE_ORDER = ["map", "generate", "train", "finetune", "evaluate"]


def _read(storage, key: str) -> dict | None:
    try:
        record = json.loads(storage.read_bytes(key))
        return record if isinstance(record, dict) else None
    except (FileNotFoundError, ValueError):
        return None


def read_records(storage, stage: str | None = None, settled: dict[str, dict[str, dict]] | None = None) -> Records:
    """Every unit record of ``stage`` (all stages when None) by stage, root and unit: one listing per root,
    the records read :data:`pipelines.store.markers.MARKER_READ_THREADS` at a time (None: unreadable).
    The completion markers of a stage in ``settled`` (stage -> unit name -> what its manifest says:
    :func:`settled_stages`) are listed, not read: a listed marker's record is then the manifest's."""
    settled = settled or {}
    keys = []
    for root in ROOTS:
        prefix = f"{root}/{stage}/" if stage else f"{root}/"
        keys += [key for key in storage.list(prefix) if key.endswith(".json") and key.count("/") >= 2]
    from_manifest = {key: settled[_stage_of(key)][_name_of(key)] for key in keys
                     if key.startswith(f"{markers.MARKERS}/") and _name_of(key) in settled.get(_stage_of(key), {})}
    to_read = [key for key in keys if key not in from_manifest]
    with ThreadPoolExecutor(markers.MARKER_READ_THREADS, thread_name_prefix="status") as pool:
        found = dict(zip(to_read, pool.map(lambda key: _read(storage, key), to_read)))
    found.update(from_manifest)
    out: Records = {}
    for key in keys:
        root, stage_of, _ = key.split("/", 2)
        out.setdefault(stage_of, {r: {} for r in ROOTS})[root][_name_of(key)] = found[key]
    return out


def _stage_of(key: str) -> str:
    return key.split("/", 2)[1]


def _name_of(key: str) -> str:
    return key.split("/", 2)[2][:-len(".json")]


def settled_stages(storage, stages) -> tuple[dict[str, dict[str, dict]], dict[str, verify.StageCheck]]:
    """The unit stages among ``stages`` whose ``_SUCCESS`` and manifest match storage (sizes from
    listings, :func:`pipelines.store.verify.check_stage`): for each, its units as their manifest records
    them (fingerprint, rows, bytes: what status shows of a done unit), so their markers need not be read;
    and the check of every claimed stage (a damaged one is not settled, its markers are read)."""
    settled, checks = {}, {}
    for stage in stages:
        if stage not in verify.UNIT_STAGES:
            continue
        check = checks[stage] = verify.check_stage(storage, stage)
        if check.claimed and check.ok:
            settled[stage] = _manifest_units(storage, stage)
    return settled, checks


def _manifest_units(storage, stage: str) -> dict[str, dict]:
    """Each unit's fingerprint, rows and bytes from the stage's manifest. A unit whose objects carry no
    row counts (map: the head and its report) made one row, as its marker records it."""
    units: dict[str, dict] = {}
    for row in read_manifest(storage, stage).select(["unit", "rows", "bytes", "fingerprint"]).to_pylist():
        unit = units.setdefault(row["unit"].split("/", 1)[1], {"fingerprint": row["fingerprint"], "rows": 0, "bytes": 0})
        unit["rows"] += row["rows"] or 0
        unit["bytes"] += row["bytes"] or 0
    for unit in units.values():
        unit["rows"] = unit["rows"] or 1
    return units


def driver_gone(driver: dict | None) -> bool:
    """Whether the run's driver (a :func:`pipelines.store.driver_lease.lease_status` entry) is known dead."""
    return driver is not None and driver.get("state") in ("dead", "stale", "unreadable")


def _beating(beat: dict, now: float) -> bool:
    """A fresh heartbeat record whose process is not known to be gone."""
    fresh = now - float(beat.get("heartbeat", 0)) < 3 * float(beat.get("heartbeat_s", markers.HEARTBEAT_S))
    return fresh and not driver_lease.process_gone(beat)


def stage_status(storage, stage: str, expected: list[str] | None = None, now: float | None = None,
                 driver: dict | None = None, records: Records | None = None) -> dict:
    """States, totals, throughput and ETA of one stage (see the module docstring); ``driver``: the
    run's lease entry, if any; ``records``: :func:`read_records` already taken (else read here)."""
    now = time.time() if now is None else now
    driver_dead = driver_gone(driver)
    records = read_records(storage, stage) if records is None else records
    of_stage = records.get(stage) or {root: {} for root in ROOTS}
    done = {name: m for name, m in of_stage[markers.MARKERS].items() if m is not None and "fingerprint" in m}
    failures = {name: record or {} for name, record in of_stage[markers.FAILURES].items()}
    running = {name: record or {} for name, record in of_stage[markers.RUNNING].items()}
    names = sorted(set(expected or []) | set(done) | set(failures) | set(running))
    units: dict[str, dict] = {}
    for name in names:
        beat = running.get(name)
        if name in done:
            units[name] = {"state": "done", "attempt": done[name].get("attempt")}
        elif beat and not driver_dead and _beating(beat, now):
            units[name] = {"state": "running", "attempt": beat.get("attempt"), "host": beat.get("host"),
                           "since_s": round(now - float(beat.get("started", now)), 1)}
        elif name in failures:
            record = failures[name]
            units[name] = {"state": "quarantined" if record.get("quarantined") else "failed",
                           "attempts": record.get("attempts"), "reason": record.get("error", "")}
        elif beat:
            units[name] = {"state": "interrupted", "attempt": beat.get("attempt")}
        else:
            units[name] = {"state": "pending"}
    counts = {s: sum(1 for u in units.values() if u["state"] == s) for s in STATES}
    finished = sorted((m.get("timings", {}) for m in done.values()), key=lambda t: t.get("finished", 0))
    window = [t for t in finished if "finished" in t][-_RATE_WINDOW:]
    rate = None  # no finished unit: nothing measured yet ('-', not 0 units/s)
    if window:
        span = window[-1]["finished"] - min(t["started"] for t in window)
        rate = len(window) / span if span > 0 else None
    remaining = counts["running"] + counts["failed"] + counts["interrupted"] + counts["pending"]
    # An ETA needs something at work: a live driver, or (a stage run without a lease) a running unit.
    working = (driver is not None and not driver_dead) or (driver is None and counts["running"] > 0)
    eta_s = (remaining / rate if rate and working else None) if remaining else 0.0
    return {
        "stage": stage,
        "total": len(units),
        "counts": counts,
        "rows": int(sum(m.get("rows", 0) for m in done.values())),
        "bytes": int(sum(m.get("bytes", 0) for m in done.values())),
        "units_per_s": rate,
        "eta_s": eta_s,
        "success": storage.exists(f"{stage}/_SUCCESS") and not remaining,
        "units": units,
        "problems": {n: u["reason"] for n, u in units.items() if u["state"] in ("failed", "quarantined")},
    }


def run_status(cfg, storage, now: float | None = None) -> dict:
    """:func:`stage_status` of every stage with expected units or records, in pipeline order
    (``now``: the time to judge heartbeats against, default the current time)."""
    # A finished stage whose manifest matches storage is read from its manifest (O(1) requests), not from
    # one marker per unit: at 920 units that is most of status's requests and time.
    settled, checks = settled_stages(storage, EXPECTED_UNITS)
    records = read_records(storage, settled=settled)
    stages = set(EXPECTED_UNITS) | set(records)
    ordered = [s for s in STAGE_ORDER if s in stages] + sorted(stages - set(STAGE_ORDER))
    driver = driver_lease.lease_status(storage, now)
    report = {"run": cfg.run.name, "uri": storage.uri_of("config.yaml").rsplit("/", 1)[0], "time": time.time(),
              "driver": driver, "stages": []}
    source = _run_datasets(cfg, storage, report)
    for stage in ordered:
        try:
            expected = EXPECTED_UNITS[stage](cfg, source, records) if stage in EXPECTED_UNITS else None
        except DatasetError as exc:
            # Status reads the run, not the dataset: one that cannot be listed (moved, offline, empty)
            # leaves the stage with the units it has records of, and says so.
            expected = None
            report["dataset_problem"] = f"expected units unknown, the dataset cannot be listed: {exc}"
        st = stage_status(storage, stage, expected, now, driver, records)
        if st["success"] and stage in verify.MANIFEST_STAGES:
            mark_damaged(st, checks.get(stage) or verify.check_stage(storage, stage))
        report["stages"].append(st)
    return report


def _run_datasets(cfg, storage, report: dict) -> RunDatasets:
    """The run's datasets as its last ``marepo run`` listed them (saved with the run); a run folder without
    that listing gets a fresh listing (taken lazily, only if a stage needs it), noted in ``report``."""
    try:
        saved = RunDatasets.saved(cfg.run, storage)
    except ValueError as exc:
        saved, why = None, str(exc)
    else:
        why = f"no dataset listing saved in the run folder ({LISTING_KEY})"
    if saved is not None:
        return saved
    report["dataset_note"] = f"{why}: expected units planned from a new listing of the dataset"
    return RunDatasets(cfg.run)


def mark_damaged(st: dict, check: verify.StageCheck) -> None:
    """A claimed stage whose objects no longer match its manifest: the damaged units are pending again
    (what the next run redoes) and the stage is not complete."""
    if check.ok:
        return
    st["damaged"] = [str(d) for d in check.damage]
    st["success"] = False
    st["eta_s"] = None
    for unit in check.units:
        name = unit.split("/", 1)[1]
        if st["units"].get(name, {}).get("state") == "done":
            st["units"][name] = {"state": "pending", "reason": "damaged since the stage finished"}
    st["counts"] = {s: sum(1 for u in st["units"].values() if u["state"] == s) for s in STATES}


def _eta(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


def format_status(report: dict) -> str:
    """The human table of :func:`run_status`."""
    header = f"{'stage':<10}{'done':>6}{'running':>9}{'failed':>8}{'quar.':>7}{'interr.':>9}{'pending':>9}" \
             f"{'rows':>10}{'MiB':>9}{'units/s':>9}{'ETA':>9}  complete"
    driver = report.get("driver")
    lines = [f"run '{report['run']}' at {report['uri']}",
             *([f"config: {report['config']}"] if report.get("config") else []),
             "driver: " + ("none (no marepo run is working on it)" if driver is None else
                           f"{driver['state']}: {driver.get('summary', 'unreadable lease record')}"),
             header, "-" * len(header)]
    for key in ("dataset_note", "dataset_problem"):
        if report.get(key):
            lines.insert(2, f"dataset: {report[key]}")
    for st in report["stages"]:
        c = st["counts"]
        lines.append(f"{st['stage']:<10}{c['done']:>6}{c['running']:>9}{c['failed']:>8}{c['quarantined']:>7}"
                     f"{c['interrupted']:>9}{c['pending']:>9}{_shown(st['rows'], 'd'):>10}"
                     f"{_shown(st['bytes'] and st['bytes'] / 2**20, '.1f'):>9}{_shown(st['units_per_s'], '.3f'):>9}"
                     f"{_eta(st['eta_s']):>9}  {'yes' if st['success'] else 'no'}")
    lines += [f"  {st['stage']}: {st['detail']}" for st in report["stages"] if st.get("detail")]
    damaged = [(st["stage"], line) for st in report["stages"] for line in st.get("damaged", [])]
    if damaged:
        lines += ["", "damaged since the stage finished (the next `marepo run` redoes these units):"]
        lines += [f"  {stage}: {line}" for stage, line in damaged]
    problems = [(st["stage"], name, why) for st in report["stages"] for name, why in st["problems"].items()]
    if problems:
        lines.append("")
        lines.append("failures:")
        lines += [f"  {stage}/{name} ({report_state(report, stage, name)}): {why}" for stage, name, why in problems]
    return "\n".join(lines) + "\n"


def _shown(value: float | None, spec: str) -> str:
    """A table cell: ``-`` where the measure does not apply to the stage (None)."""
    return "-" if value is None else format(value, spec)


def report_state(report: dict, stage: str, name: str) -> str:
    return next(st["units"][name]["state"] for st in report["stages"] if st["stage"] == stage)
