"""A stage's wait for its units to be scheduled, with an end.

A unit has started once its task writes its running record (``_running/<stage>/<unit>.json``, attempt of
this invocation). While units are in flight and none of them has started, the stage waits for the cluster:
a node group being launched, or one that can never come (a group missing from the cluster, a quota, no
spot capacity, an image that cannot be pulled). :class:`ScheduleWatch` times that wait: while it lasts a
record under ``_pipeline/`` tells ``marepo status`` about it, and once it passes ``ray.schedule_timeout_s``
:meth:`ScheduleWatch.overdue` gives the message the stage fails with: the request, the node types and what
the autoscaler says (:func:`orchestration.autoscaler.autoscaler_word`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from pipelines.store import markers

log = logging.getLogger(__name__)

WAITING_PREFIX = "_pipeline/waiting-"
POLL_S = 5.0


def waiting_key(stage: str) -> str:
    return f"{WAITING_PREFIX}{stage}.json"


def overdue_message(stage: str, what: str, waited: float, timeout_s: float,
                    describe: Callable[[], tuple[str, str]], kept: str) -> str:
    """The message of a stage whose ``what`` (e.g. ``3 unit(s) of 1 CPU``) waited ``waited`` s with none
    started: what it asked for, the node types and the autoscaler's word, and what a rerun keeps."""
    nodes, word = describe()
    return (f"stage {stage}: {what} waited {waited:.0f} s and none started (ray.schedule_timeout_s = "
            f"{timeout_s:g}); node types: {nodes}; {word}. {kept}: fix the cluster or the stage's resources "
            "and rerun.")


class ScheduleWatch:
    """Times how long ``stage``'s in-flight units wait with none started. ``request`` says what each unit
    asks for; ``describe()`` returns ``(node types, autoscaler's word)`` lines, called only when the wait
    is written down or overdue (it asks the cluster)."""

    def __init__(self, storage, stage: str, request: str, timeout_s: float, first_attempt: dict[str, int],
                 describe: Callable[[], tuple[str, str]]):
        self.storage, self.stage, self.request = storage, stage, request
        self.timeout_s, self.first_attempt, self.describe = timeout_s, first_attempt, describe
        self.poll_s = min(POLL_S, max(timeout_s / 4, 0.2))
        self._started: set[str] = set()
        self._since: float | None = None
        self._recorded = False

    def _refresh_started(self, inflight_keys: set[str]) -> None:
        for key in self.storage.list(f"{markers.RUNNING}/{self.stage}/"):
            unit_key = f"{self.stage}/{key.rsplit('/', 1)[1].removesuffix('.json')}"
            if unit_key in inflight_keys and unit_key not in self._started:
                try:
                    attempt = int(self.storage.read_json(key).get("attempt", 0))
                except Exception as exc:  # noqa: BLE001 - a record gone between list and read: not started
                    log.debug("running record %s: %s", key, exc)
                    continue
                if attempt >= self.first_attempt.get(unit_key, 1):
                    self._started.add(unit_key)

    def progress(self) -> None:
        """A unit returned: a wait from now on is a new one."""
        self._since = None
        self.clear()

    def overdue(self, inflight_keys: set[str]) -> str | None:
        """Called each poll without a finished unit: the failure message once the units have waited past
        the timeout with none of them started, else None (the wait record kept up to date)."""
        if not self._started & inflight_keys:  # a unit known to run is still running: no need to look
            self._refresh_started(inflight_keys)
        if self._started & inflight_keys:
            self.progress()
            return None
        now = time.monotonic()
        self._since = self._since or now
        waited = now - self._since
        if waited < self.timeout_s:
            if not self._recorded and waited >= self.poll_s:
                self._record(len(inflight_keys), time.time() - waited)
            return None
        return overdue_message(self.stage, f"{len(inflight_keys)} unit(s) of {self.request}", waited,
                               self.timeout_s, self.describe, "Finished units are kept")

    def _record(self, units: int, since: float) -> None:
        nodes, word = self.describe()
        self.storage.write_json(waiting_key(self.stage), {
            "stage": self.stage, "units": units, "request": self.request, "since": since,
            "timeout_s": self.timeout_s, "node_types": nodes, "autoscaler": word})
        self._recorded = True
        log.warning("[%s] %d unit(s) of %s wait for the cluster (none started); failing after %g s "
                    "(ray.schedule_timeout_s); %s", self.stage, units, self.request, self.timeout_s, word)

    def clear(self) -> None:
        if self._recorded:
            self.storage.delete(waiting_key(self.stage))
            self._recorded = False


def waiting_detail(storage, stage: str, now: float | None = None) -> str:
    """``marepo status``'s line for a stage whose units wait for the cluster, else ''."""
    key = waiting_key(stage)
    if not storage.exists(key):
        return ""
    record = storage.read_json(key)
    waited = (now or time.time()) - float(record["since"])
    return (f"waiting {waited:.0f} s for the cluster to start {record['units']} unit(s) of {record['request']} "
            f"(fails after {record['timeout_s']:g} s, ray.schedule_timeout_s); {record['autoscaler']}")
