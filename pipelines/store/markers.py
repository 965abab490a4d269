"""Completion markers, failure records and heartbeats: what makes every stage resumable.

Protocol for one unit (datatrove / Hadoop ``_SUCCESS`` style):

1. ``_running/<stage>/<unit>.json`` is written with the attempt number and refreshed by a heartbeat
   thread, so ``marepo status`` can tell running from interrupted units, during a run and after a crash.
2. Stale outputs of an earlier, unfinished attempt are deleted (names are deterministic, but a
   different attempt may have written a different number of parts under ``--force``).
3. The stage function writes its data objects (each write atomic, see the storage seam) and returns
   their sha256 and sizes (:func:`put`).
4. Only then the create-only marker ``_markers/<stage>/<unit>.json`` is written: rows, bytes,
   per-object checksums, the fingerprint (with its named parts), timings and the attempt.

A unit is done iff its marker parses, its fingerprint matches and its objects exist with the
recorded sizes (and checksums, with ``verify="checksum"``). A corrupt marker or object makes the unit
pending again, after its marker and objects are deleted (marker first, so a crash during the cleanup
never leaves a marker pointing at missing data). A fingerprint mismatch raises
:class:`FingerprintMismatch` naming the unit and the changed parts unless ``force`` is given: results
are never silently reused or overwritten. A new run name starts a new dataset version.

Failures go to ``_failures/<stage>/<unit>.json`` (every attempt's traceback, the quarantine flag).

A stage that runs checks all of its units from one :class:`StageListing`: a listing of its markers,
the markers read in parallel, and the recorded objects' sizes from listings of their folders: about
one request per unit (the marker's GET), not a GET plus a HEAD per object. A finished stage is not
run again at all: the pipeline skips it from its ``_SUCCESS``, manifest and listings
(:func:`pipelines.store.verify.stage_intact`), so a complete rerun reads no marker; where a stage's
finished units are needed without running it (generate's planning of map's heads), the manifest
settles them (:func:`pipelines.store.manifest.settled_units`) and only the rest are read.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import socket
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

from pipelines.store.units import Fingerprint, StageDef, Unit, UnitResult

log = logging.getLogger(__name__)

MARKERS = "_markers"
FAILURES = "_failures"
RUNNING = "_running"
HEARTBEAT_S = 10.0
_MAX_TRACEBACKS = 5
MARKER_READ_THREADS = 16  # markers read at once when a stage reads all of its units' (small JSON GETs)
MEASURED_SAMPLE = 32  # markers read for a stage's measured cost per unit (preflight's plan)


class FingerprintMismatch(RuntimeError):
    """A unit's recorded fingerprint differs from the current one (inputs, config or code changed)."""

    def __init__(self, mismatches: list[tuple[str, list[str]]]):
        self.mismatches = mismatches
        lines = [f"{key}: changed {', '.join(parts)}" for key, parts in mismatches[:20]]
        more = f"\n... and {len(mismatches) - 20} more" if len(mismatches) > 20 else ""
        super().__init__("results exist for different inputs; rerun with --force to redo them or use a new "
                         "run name (dataset version):\n" + "\n".join(lines) + more)


def marker_key(stage: str, name: str) -> str:
    return f"{MARKERS}/{stage}/{name}.json"


def failure_key(stage: str, name: str) -> str:
    return f"{FAILURES}/{stage}/{name}.json"


def running_key(stage: str, name: str) -> str:
    return f"{RUNNING}/{stage}/{name}.json"


def put(storage, key: str, data: bytes) -> dict:
    """Write one data object and return its record for the marker."""
    storage.write_bytes(key, data)
    return {"key": key, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def read_marker(storage, stage: str, name: str) -> dict | None:
    """The marker, or None if absent; ``{"corrupt": reason}`` if it does not parse."""
    key = marker_key(stage, name)
    try:
        data = storage.read_bytes(key)
    except FileNotFoundError:
        return None
    try:
        marker = json.loads(data)
        if not isinstance(marker, dict) or not {"fingerprint", "parts", "objects", "rows"} <= set(marker):
            raise ValueError("missing fields")
        return marker
    except ValueError as exc:
        return {"corrupt": f"{storage.uri_of(key)}: unreadable marker ({exc})"}


def read_markers(storage, stage: str, names: list[str]) -> dict[str, dict | None]:
    """:func:`read_marker` of every unit ``names`` of ``stage``: one listing of the stage's markers, then
    the markers that exist read :data:`MARKER_READ_THREADS` at a time (one GET each, none for a unit
    that has none)."""
    present = set(storage.list(f"{MARKERS}/{stage}/"))
    found = _read_present(storage, stage, [name for name in names if marker_key(stage, name) in present])
    return {name: found.get(name) for name in names}


def _read_present(storage, stage: str, names: list[str]) -> dict[str, dict | None]:
    """:func:`read_marker` of ``names`` (listed as present), :data:`MARKER_READ_THREADS` at a time."""
    with ThreadPoolExecutor(MARKER_READ_THREADS, thread_name_prefix=f"markers-{stage}") as pool:
        return dict(zip(names, pool.map(lambda name: read_marker(storage, stage, name), names)))


def sampled_unit_seconds(storage, stage: str, at_most: int = MEASURED_SAMPLE) -> list[float]:
    """The measured ``timings.seconds`` of at most ``at_most`` finished units of ``stage``, drawn at
    random (a fixed seed: the same sample for the same markers; not every k-th key, which would follow
    the orig/flip alternation of the names). An estimate of a unit's cost needs a sample, not every
    marker: one listing and at most ``at_most`` GETs (in parallel), whatever the stage's size."""
    names = [name for name, _ in list_records(storage, MARKERS, stage)]
    found = _read_present(storage, stage, random.Random(0).sample(names, min(at_most, len(names)))).values()
    seconds = [m.get("timings", {}).get("seconds") for m in found if m and "corrupt" not in m]
    return [float(s) for s in seconds if s is not None]


def listed_sizes(storage, keys: Iterable[str]) -> dict[str, int]:
    """Sizes of ``keys`` from one listing per top-level folder they live in (one request per 1,000
    objects on S3, instead of a HEAD per object); a key absent from the result does not exist."""
    folders = sorted({key.split("/", 1)[0] + "/" if "/" in key else key for key in keys})
    sizes: dict[str, int] = {}
    for folder in folders:
        sizes.update(storage.sizes(folder))
    return sizes


def marker_object_sizes(storage, found: Iterable[dict | None]) -> dict[str, int]:
    """:func:`listed_sizes` of every object the valid markers among ``found`` record."""
    return listed_sizes(storage, [r["key"] for m in found if m and "corrupt" not in m for r in m["objects"]])


def _object_problem(storage, record: dict, verify: str, sizes: dict[str, int] | None = None) -> str | None:
    """What is wrong with a recorded object (None: intact); its size from ``sizes`` (a listing) when
    given, else from storage."""
    key = record["key"]
    try:
        size = storage.size(key) if sizes is None else sizes[key]
    except (FileNotFoundError, KeyError):
        return f"{key}: missing"
    if size != record["bytes"]:
        return f"{key}: {size} bytes, marker says {record['bytes']}"
    if verify == "checksum" and storage.sha256(key) != record["sha256"]:
        return f"{key}: checksum mismatch"
    return None


UnitState = Literal["done", "pending"]


@dataclass
class StageListing:
    """What :func:`inspect_unit` needs of storage for many units, read once for all of them: their
    markers (:func:`read_markers`), the sizes of the objects they record and the heartbeat records."""

    markers: dict[str, dict | None]
    sizes: dict[str, int]
    running: set[str]

    @classmethod
    def read(cls, storage, stage: str, names: list[str]) -> StageListing:
        found = read_markers(storage, stage, names)
        return cls(found, marker_object_sizes(storage, found.values()), set(storage.list(f"{RUNNING}/{stage}/")))


def inspect_unit(storage, unit: Unit, outputs: list[str], verify: str = "size",
                 force: bool = False, listing: StageListing | None = None) -> tuple[UnitState, str]:
    """``("done", "")`` or ``("pending", why)``; cleans stale results of pending units. ``listing``: the
    stage's markers and sizes read beforehand (else this unit's are read now).

    Raises :class:`FingerprintMismatch` when a valid marker has another fingerprint and not ``force``.
    """
    if listing is None:
        marker = read_marker(storage, unit.stage, unit.name)
        interrupted = marker is None and storage.exists(running_key(unit.stage, unit.name))
    else:
        marker = listing.markers[unit.name]
        interrupted = running_key(unit.stage, unit.name) in listing.running
    if marker is None:
        return "pending", "interrupted" if interrupted else "not started"
    if "corrupt" in marker:
        reason = marker["corrupt"]
    elif marker["fingerprint"] != unit.fingerprint.value:
        if not force:
            raise FingerprintMismatch([(unit.key, unit.fingerprint.changed(marker["parts"]))])
        reason = "forced: " + ", ".join(unit.fingerprint.changed(marker["parts"])) + " changed"
    else:
        sizes = None if listing is None else listing.sizes
        problems = [p for p in (_object_problem(storage, r, verify, sizes) for r in marker["objects"]) if p]
        if not problems:
            return "done", ""
        reason = "; ".join(problems)
    log.warning("%s: redoing (%s)", unit.key, reason)
    clean_unit(storage, unit, outputs)
    return "pending", reason


def is_done(storage, stage: str, name: str, fingerprint: Fingerprint, verify: str = "size",
            listing: StageListing | None = None) -> bool:
    """Whether ``<stage>/<name>`` has a valid marker for ``fingerprint`` whose objects are intact
    (``listing`` as for :func:`inspect_unit`).

    Read-only (no cleanup); raises :class:`FingerprintMismatch` on a different fingerprint.
    """
    marker = read_marker(storage, stage, name) if listing is None else listing.markers[name]
    if marker is None or "corrupt" in marker:
        return False
    if marker["fingerprint"] != fingerprint.value:
        raise FingerprintMismatch([(f"{stage}/{name}", fingerprint.changed(marker["parts"]))])
    sizes = None if listing is None else listing.sizes
    return not any(_object_problem(storage, r, verify, sizes) for r in marker["objects"])


def clean_unit(storage, unit: Unit, outputs: list[str]) -> None:
    """Delete a unit's marker, then every object under its output prefixes (sorted, deterministic)."""
    storage.delete(marker_key(unit.stage, unit.name))
    for prefix in outputs:
        for key in storage.list(prefix):
            storage.delete(key)


def previous_attempts(storage, unit: Unit) -> int:
    """Attempts recorded so far (heartbeat record of an interrupted attempt, or failure record)."""
    counts = [0]
    for key, field_name in ((running_key(unit.stage, unit.name), "attempt"),
                            (failure_key(unit.stage, unit.name), "attempts")):
        try:
            counts.append(int(storage.read_json(key).get(field_name, 0)))
        except (FileNotFoundError, ValueError, AttributeError):
            continue
    return max(counts)


def root_reason(exc: BaseException) -> str:
    """``Type: first line`` of an exception, its root cause (readers list the root problem first, the
    follow-on ones after it), with the count of the further lines; the traceback keeps them all."""
    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    more = f" (+{len(lines) - 1} more)" if len(lines) > 1 else ""
    return f"{type(exc).__name__}: {lines[0]}{more}"


def record_failure(storage, unit: Unit, attempt: int, error: str, quarantined: bool,
                   reason: str | None = None) -> None:
    """Write ``_failures/<stage>/<unit>.json``: the reason (``reason``, else the traceback's last line),
    attempts, quarantine flag, recent tracebacks."""
    key = failure_key(unit.stage, unit.name)
    try:
        history = list(storage.read_json(key).get("tracebacks", []))
    except (FileNotFoundError, ValueError, AttributeError):
        history = []
    history = (history + [{"attempt": attempt, "time": time.time(), "traceback": error}])[-_MAX_TRACEBACKS:]
    if reason is None:
        reason = error.strip().splitlines()[-1] if error.strip() else "unknown error"
    storage.write_json(key, {"unit": unit.key, "attempts": attempt, "quarantined": quarantined,
                             "error": reason, "tracebacks": history, "time": time.time()})


class Heartbeat:
    """Calls ``beat()`` every ``interval_s`` seconds in a daemon thread until :meth:`stop`, or until
    ``beat`` returns False. A beat that raises is logged and tried again at the next tick: a missed
    heartbeat only makes a record look older, it must not stop the work it describes."""

    def __init__(self, beat: Callable[[], bool | None], interval_s: float, name: str):
        self._fn, self.interval_s, self.name = beat, interval_s, name
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name=name)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                if self._fn() is False:
                    return
            except Exception as exc:
                log.warning("%s failed: %s", self.name, exc)

    def start(self) -> "Heartbeat":
        self._thread.start()
        return self

    def stop(self, timeout_s: float | None = None) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)


class _UnitHeartbeat:
    """Keeps ``_running/<stage>/<unit>.json`` fresh while the unit runs."""

    def __init__(self, storage, unit: Unit, attempt: int, interval_s: float, where: dict):
        self.storage, self.unit = storage, unit
        self.record = {"unit": unit.key, "attempt": attempt, "host": socket.gethostname(), "pid": os.getpid(),
                       **where, "started": time.time(), "heartbeat": time.time(), "heartbeat_s": interval_s}
        self._heartbeat = Heartbeat(self._beat, interval_s, f"heartbeat-{unit.name}")

    def _beat(self) -> None:
        self.record["heartbeat"] = time.time()
        self.storage.write_json(running_key(self.unit.stage, self.unit.name), self.record)

    def __enter__(self) -> "_UnitHeartbeat":
        self._beat()
        self._heartbeat.start()
        return self

    def __exit__(self, *exc) -> None:
        self._heartbeat.stop()


def run_unit(stage: StageDef, unit: Unit, storage, heartbeat_s: float = HEARTBEAT_S,
             where: dict | None = None) -> dict:
    """Run one unit end to end (heartbeat, clean, stage function, marker). No Ray in here: the caller
    says where it runs (``where``, e.g. the Ray node id), recorded in the marker with the host name.

    Returns a summary ``{"unit", "status": "done"|"quarantined", "rows", "bytes", "seconds",
    "attempt", "marker"}`` (the marker only when done: the stage's manifest and tracking take it from
    there instead of reading it back). Exceptions of ``stage.quarantine_on`` (bad input data) are
    recorded as quarantined and returned, not raised, so they are not retried; others are recorded and re-raised.
    """
    attempt = previous_attempts(storage, unit) + 1
    started = time.time()
    try:
        with _UnitHeartbeat(storage, unit, attempt, heartbeat_s, where or {}):
            clean_unit(storage, unit, stage.outputs(unit))
            result: UnitResult = stage.run(unit, storage, attempt)
            finished = time.time()
            marker = {"unit": unit.key, "fingerprint": unit.fingerprint.value, "parts": unit.fingerprint.parts,
                      "rows": result.rows, "bytes": sum(o["bytes"] for o in result.objects),
                      "objects": result.objects, "info": result.info, "attempt": attempt,
                      "where": {"host": socket.gethostname(), **(where or {})},
                      "timings": {"started": started, "finished": finished, "seconds": finished - started}}
            if not storage.create_json(marker_key(unit.stage, unit.name), marker):
                log.warning("%s: marker already written by a concurrent attempt; keeping it", unit.key)
                marker = read_marker(storage, unit.stage, unit.name)
    except stage.quarantine_on as exc:
        reason = root_reason(exc)
        record_failure(storage, unit, attempt, "".join(traceback.format_exception(exc)), quarantined=True,
                       reason=reason)
        storage.delete(running_key(unit.stage, unit.name))
        return {"unit": unit.key, "status": "quarantined", "reason": reason, "attempt": attempt}
    except BaseException as exc:
        record_failure(storage, unit, attempt, "".join(traceback.format_exception(exc)), quarantined=False,
                       reason=root_reason(exc))
        raise
    storage.delete(running_key(unit.stage, unit.name))
    return {"unit": unit.key, "status": "done", "rows": marker["rows"], "bytes": marker["bytes"],
            "seconds": marker["timings"]["seconds"], "attempt": attempt, "marker": marker}


def list_records(storage, root: str, stage: str) -> Iterable[tuple[str, str]]:
    """``(unit name, key)`` of every record under ``<root>/<stage>/``."""
    prefix = f"{root}/{stage}/"
    for key in storage.list(prefix):
        if key.endswith(".json"):
            yield key[len(prefix):-len(".json")], key
