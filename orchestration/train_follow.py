"""The train stage's progress line on the driver while Ray Train runs the workers.

The workers' own output stays in their Ray log files unless ``--verbose`` (:mod:`orchestration.console`),
so the driver prints the line itself (:class:`pipelines.stages.train_progress.TrainProgress`) from what
rank 0 already logs to MLflow every ``train.log_every_steps``: a thread reads the run's latest
``global_step``, ``train_loss`` and ``samples_per_s`` every ``poll_s`` seconds. MLflow is the channel
because it already receives exactly these points, a driver on another machine than the workers reads
it the same way, and a restarted worker group continues its history (no step is logged twice); a Ray
queue or actor would be a second channel for the same numbers, one more thing to start, and lost with
the worker group.
"""

from __future__ import annotations

import logging
import threading

from orchestration import tracking
from pipelines.stages.train_progress import TrainProgress

log = logging.getLogger(__name__)

POLL_S = 5.0


class MetricFollower:
    """While the ``with`` block runs, feeds ``progress`` the new points of ``run_id`` every ``poll_s``;
    at its end reads the last ones and closes ``progress``. A failed read is retried at the next poll:
    the progress line never stops the training."""

    def __init__(self, tracking_uri: str, run_id: str, progress: TrainProgress, poll_s: float = POLL_S):
        self._client = tracking.client(tracking_uri)
        self._run_id, self._progress, self._poll_s = run_id, progress, poll_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._follow, name="train-progress", daemon=True)

    def poll(self) -> None:
        """Observe the newest point (only it: a resumed run's history would otherwise arrive as a burst
        that the rate would count as progress made now). Reads the run's latest values, one small request
        whatever the run's length: rank 0 logs ``global_step``, ``train_loss`` and ``samples_per_s`` in
        one batch, so their latest values belong to the same point."""
        latest = self._client.get_run(self._run_id).data.metrics
        if "global_step" not in latest or "train_loss" not in latest:
            return
        step = int(latest["global_step"])
        if step <= self._progress.step:
            return
        self._progress.observe({"train_loss": latest["train_loss"], "samples_per_s": latest.get("samples_per_s")},
                               step)

    def _poll_quietly(self) -> None:
        try:
            self.poll()
        except Exception:  # noqa: BLE001 - a tracking hiccup only delays the line
            log.debug("reading the training metrics failed; retried at the next poll", exc_info=True)

    def _follow(self) -> None:
        while not self._stop.wait(self._poll_s):
            self._poll_quietly()

    def __enter__(self) -> "MetricFollower":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._poll_quietly()
        self._progress.close()
