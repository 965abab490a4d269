"""One driver per run: a lease on ``<run>/_pipeline/driver.json`` held while ``marepo run`` works.

Two drivers on one run folder would keep the data correct (create-only markers) but repeat work, and
two Ray Train jobs would write checkpoints into the same folder under the same MLflow run. So
:func:`acquire` takes the lease with the storage seam's exclusive ``create_only`` (a local hard link,
an S3 ``If-None-Match`` put) and a heartbeat thread refreshes it; a second driver is refused with a
:class:`RunLocked` naming the holder. A lease whose driver is gone is taken over: at once when the
holder ran on this host and its process no longer exists, otherwise once its heartbeat is older than
``stale_after_s`` (wall clocks of different hosts are compared, hence the generous default).

Takeover is not atomic on object storage (read, delete, create): if two drivers take over the same
stale lease at the same moment, both may believe they hold it. The heartbeat then finds the other's
token and marks this lease lost, and :meth:`DriverLease.check` (called between stages) stops the
driver that lost it.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field

from pipelines.store import markers

log = logging.getLogger(__name__)

LEASE_KEY = "_pipeline/driver.json"
STALE_AFTER_S = 90.0  # a heartbeat this old means the driver is gone (hosts' clocks are compared)


class RunLocked(RuntimeError):
    """Another driver holds (or took over) the run's lease."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def process_gone(record: dict) -> bool:
    """Whether the process of a ``host``/``pid`` record (a lease, a unit heartbeat) is known to be gone:
    it ran on this host and no longer exists, or the record names no valid process."""
    pid = record.get("pid")
    if not isinstance(pid, int) or pid <= 0:  # malformed: no process to wait for (and kill(<=0) means groups)
        return True
    return record.get("host") == socket.gethostname() and not _pid_alive(pid)


def holder_state(record: dict, now: float, stale_after_s: float) -> str:
    """``"alive"``, ``"dead"`` (same host, process gone) or ``"stale"`` (heartbeat too old) for a lease record."""
    if process_gone(record):
        return "dead"
    if now - float(record.get("heartbeat", 0.0)) >= stale_after_s:
        return "stale"
    return "alive"


def lease_status(storage, now: float | None = None, stale_after_s: float = STALE_AFTER_S) -> dict | None:
    """The run's lease for ``marepo status``: the record plus ``state`` (alive/dead/stale), or None."""
    now = time.time() if now is None else now
    try:
        record = storage.read_json(LEASE_KEY)
    except FileNotFoundError:
        return None
    except ValueError:
        return {"state": "unreadable"}
    return {**{k: record.get(k) for k in ("host", "pid", "started", "heartbeat")},
            "state": holder_state(record, now, stale_after_s), "summary": describe(record, now)}


def describe(record: dict, now: float) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(record.get("started", 0.0))))
    return (f"pid {record.get('pid')} on host {record.get('host')!r}, started {started}, "
            f"last heartbeat {now - float(record.get('heartbeat', 0.0)):.0f} s ago")


@dataclass
class DriverLease:
    storage: object  # pipelines.store.storage.Storage of the run
    record: dict
    interval_s: float
    lost: threading.Event = field(default_factory=threading.Event)
    _heartbeat: markers.Heartbeat | None = None

    def _beat(self) -> bool:
        held = self.storage.read_json(LEASE_KEY)
        if held.get("token") != self.record["token"]:
            log.error("%s: another driver took over this run (%s); stopping after this stage",
                      self.storage.uri_of(LEASE_KEY), describe(held, time.time()))
            self.lost.set()
            return False
        self.record["heartbeat"] = time.time()
        self.storage.write_json(LEASE_KEY, self.record)
        return True

    def start(self) -> DriverLease:
        self._heartbeat = markers.Heartbeat(self._beat, self.interval_s, "driver-lease heartbeat").start()
        return self

    def check(self) -> None:
        """Raise :class:`RunLocked` if another driver has taken the lease over."""
        if self.lost.is_set():
            raise RunLocked(f"{self.storage.uri_of(LEASE_KEY)}: another driver took over this run while it "
                            "was running; this driver stops (its finished work is kept)")

    def release(self) -> None:
        """Stop the heartbeat and delete the lease if it is still ours."""
        if self._heartbeat is not None:
            self._heartbeat.stop(timeout_s=self.interval_s + 5)
        try:
            if self.storage.read_json(LEASE_KEY).get("token") == self.record["token"]:
                self.storage.delete(LEASE_KEY)
        except (FileNotFoundError, ValueError):  # gone, or not ours to judge: left for the next acquire
            pass

    def __enter__(self) -> DriverLease:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def acquire(storage, interval_s: float = 15.0, stale_after_s: float = STALE_AFTER_S) -> DriverLease:
    """Take the run's lease (``storage``: the run's Storage) or raise :class:`RunLocked`; the returned
    lease is heartbeating. Use it as a context manager, or call :meth:`DriverLease.release`."""
    if not 0 < interval_s < stale_after_s:
        raise ValueError(f"driver lease: expected 0 < interval_s < stale_after_s, got {interval_s}, {stale_after_s}")
    for _ in range(3):
        now = time.time()
        record = {"token": uuid.uuid4().hex, "host": socket.gethostname(), "pid": os.getpid(),
                  "started": now, "heartbeat": now}
        if storage.create_json(LEASE_KEY, record):
            return DriverLease(storage, record, interval_s).start()
        try:
            held = storage.read_json(LEASE_KEY)
        except FileNotFoundError:
            continue  # released between our two calls
        except ValueError:  # unreadable (a crash mid-write on a store without atomic puts): no holder
            held = {}
        state = holder_state(held, now, stale_after_s) if held else "dead"
        if state == "alive":
            raise RunLocked(f"{storage.uri_of(LEASE_KEY)}: this run is being driven by {describe(held, now)}. "
                            "Wait for it to finish or stop it; a lease whose driver died is taken over once "
                            f"its heartbeat is {stale_after_s:.0f} s old (at once on the same host)")
        log.warning("%s: taking over the lease of a driver that is gone (%s: %s)", storage.uri_of(LEASE_KEY),
                    state, describe(held, now) if held else "unreadable record")
        storage.delete(LEASE_KEY)
    raise RunLocked(f"{storage.uri_of(LEASE_KEY)}: other drivers keep taking this run's lease; try again")
