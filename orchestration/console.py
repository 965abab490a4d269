"""What ``marepo`` prints: by default only its own lines; Ray's and MLflow's with ``--verbose``.

Quiet (the default): Ray workers' and actors' output (Ray Train's controller and workers, the map and
generate tasks) stays in the Ray session's log files (``ray.init(log_to_driver=False)``,
:func:`orchestration.runtime.init_ray`); a failing task or worker still reaches the console, as the
exception Ray raises on the driver. The Jobs client of ``marepo submit`` / ``marepo jobs`` shows only
Ray's errors (:func:`quiet_ray_client`). MLflow logs only warnings and errors, prints no artifact download
bars and its Python warnings are not shown. Verbose: all of them, as Ray and MLflow print them.

Either way no ANSI colour codes go to a stream that is not a terminal (or with ``NO_COLOR`` set): Ray
prints its prefixes uncoloured (``RAY_COLOR_PREFIX=0``) and what MLflow colours is stripped.

The choice travels in ``MAREPO_VERBOSE`` (``1`` = verbose), so that a submitted job's driver, which
gets the variable forwarded, makes the same one.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import re
import sys
import warnings
from typing import TextIO

VERBOSE_ENV = "MAREPO_VERBOSE"
ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def verbose() -> bool:
    """Whether Ray's and MLflow's own lines are shown (``--verbose`` or ``MAREPO_VERBOSE=1``)."""
    return os.environ.get(VERBOSE_ENV, "").strip().lower() in ("1", "true", "yes")


def configure(verbose_flag: bool = False) -> None:
    """Apply the choice (see the module docstring) to this process; call before Ray and MLflow start."""
    if verbose_flag:
        os.environ[VERBOSE_ENV] = "1"
    if not colour_allowed():
        os.environ.setdefault("RAY_COLOR_PREFIX", "0")
        sys.stdout, sys.stderr = without_ansi(sys.stdout), without_ansi(sys.stderr)
    if verbose():
        return
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    # Read when mlflow is imported; set on its logger as well for a process that imported it already.
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")
    logging.getLogger("mlflow").setLevel(logging.WARNING)
    _hide_mlflow_warnings()


def _hide_mlflow_warnings() -> None:
    """Python warnings issued from MLflow's own files are not displayed. A warnings filter is not enough:
    some MLflow functions reset the filters around themselves (``simplefilter("once")``), so the display
    (``warnings.showwarning``) skips them instead."""
    spec = importlib.util.find_spec("mlflow")  # locates the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return
    folder = os.path.join(os.path.realpath(next(iter(spec.submodule_search_locations))), "")
    show = warnings.showwarning
    if getattr(show, "hides", None) == folder:
        return

    def showwarning(message, category, filename, lineno, file=None, line=None):
        if not os.path.realpath(str(filename)).startswith(folder):
            show(message, category, filename, lineno, file, line)

    showwarning.hides = folder  # type: ignore[attr-defined]
    warnings.showwarning = showwarning


def quiet_ray_client() -> None:
    """Unless verbose, Ray's client-side loggers (``ray.*`` in this process: the Jobs SDK's packaging
    and upload notices such as "Directory '.git' is now ignored by default") show errors only; call
    after ``import ray``, which configures them."""
    if verbose():
        return
    ray_logger = logging.getLogger("ray")
    ray_logger.setLevel(logging.ERROR)
    # Some of them (the Jobs SDK's) set their own level INFO; their records reach the console through
    # the handler Ray puts on the "ray" logger.
    for handler in ray_logger.handlers:
        handler.setLevel(logging.ERROR)


def colour_allowed() -> bool:
    return sys.stdout.isatty() and sys.stderr.isatty() and "NO_COLOR" not in os.environ


class _WithoutAnsi:
    """A text stream that drops ANSI escape sequences from what is written and delegates the rest."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def write(self, text: str) -> int:
        self.stream.write(ANSI_ESCAPE.sub("", text))
        return len(text)

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


def without_ansi(stream: TextIO) -> TextIO:
    """``stream`` itself on a terminal (or already wrapped), else wrapped in :class:`_WithoutAnsi`."""
    if isinstance(stream, _WithoutAnsi) or stream.isatty():
        return stream
    return _WithoutAnsi(stream)  # type: ignore[return-value]
