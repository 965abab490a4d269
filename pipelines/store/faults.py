"""Test-only fault injection: the one seam through which tests kill a process at a precise point.

Production code calls the hooks below at the points worth killing; they do nothing unless a test
asked for a fault there. The faults are real process faults, not exceptions, so the tests see what a
lost machine or a hung worker does to the pipeline.

- Stage units (:func:`unit_point`): the environment variable :data:`FAULT_ENV` holds
  comma-separated ``<unit key>@<attempt>:<point>`` entries (SIGKILL of the process that runs that
  attempt when it reaches ``<point>``) or ``...:<point>:stop`` (SIGSTOP: a hung worker). The variable
  travels to Ray tasks with the stage's runtime environment.
- Training (:func:`train_step_point`): the ``fault_injection`` dict of the training job's config,
  ``{"rank", "step", "flag"}``, makes that rank exit after that global step once, on the first attempt
  that reaches it (while the ``flag`` file does not exist): Ray Train then restarts the workers.
- Validation (:func:`validation_point`): ``fault_injection["val_t_m"]``, ``{global step: metres}``, makes
  the validation at those steps report that median translation error: a known score sequence for the
  tests of checkpoint selection, through the real training, checkpointing and selection.
"""

from __future__ import annotations

import logging
import os
import signal
from pathlib import Path

from pipelines.store.units import Unit

log = logging.getLogger(__name__)

FAULT_ENV = "MAREPO_FAULT_INJECT"


def unit_point(unit: Unit, attempt: int, point: str) -> None:
    """SIGKILL (or SIGSTOP) this process if :data:`FAULT_ENV` names this unit, attempt and point."""
    specs = os.environ.get(FAULT_ENV, "").split(",")
    here = f"{unit.key}@{attempt}:{point}"
    for sig, spec in ((signal.SIGKILL, here), (signal.SIGSTOP, here + ":stop")):
        if spec in specs:
            log.warning("fault injection: %s at %s of %s attempt %d", sig.name, point, unit.key, attempt)
            os.kill(os.getpid(), sig)


def train_step_point(crash: dict | None, rank: int, global_step: int) -> None:
    """Exit this worker process like a lost machine if ``crash`` names this rank and step and its flag
    file does not exist yet (the file is written first, so the restarted attempt runs through)."""
    if (crash and "rank" in crash and rank == crash["rank"] and global_step == crash["step"]
            and not Path(crash["flag"]).exists()):
        Path(crash["flag"]).write_text(f"rank {rank} exited at step {global_step}\n")
        os._exit(1)


def validation_point(injection: dict | None, global_step: int, result: dict) -> dict:
    """``result`` (:func:`pipelines.stages.train.validate`), its mean median translation error replaced by
    the one ``injection["val_t_m"]`` names for this step, if any."""
    scores = (injection or {}).get("val_t_m", {})
    if global_step not in scores:
        return result
    log.warning("fault injection: validation at step %d reports median translation %s m", global_step,
                scores[global_step])
    return {**result, "average": {**result["average"], "median_t_m": float(scores[global_step])}}
