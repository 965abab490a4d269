"""Logging and progress reporting.

One logger per module (``logging.getLogger(__name__)``). Long loops use :func:`progress`: a tqdm bar on a
terminal, and a periodic one-line ``[label] done/total (pct) rate ETA`` log record otherwise (CI, Ray
workers, job logs), so progress is visible in both without flooding either.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")
_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO), format=_FORMAT,
                        datefmt="%H:%M:%S", stream=sys.stderr)


def _is_tty() -> bool:
    return sys.stderr.isatty() and os.environ.get("CI") != "true"


class Progress:
    """Counts work; renders as tqdm on a TTY, else logs one line every ``interval_s`` seconds."""

    def __init__(self, label: str, total: int | None, logger: logging.Logger | None = None,
                 interval_s: float = 10.0, initial: int = 0, unit: str = ""):
        self.label, self.total, self.n = label, total, initial
        self._unit = f" {unit}" if unit else ""
        self._log = logger or logging.getLogger("marepo.progress")
        self._interval = interval_s
        self._t0 = time.monotonic()
        self._last = self._t0
        self._start_n = initial
        self._postfix = ""
        self._bar = None
        if _is_tty():
            self._bar = tqdm(total=total, initial=initial, desc=label, unit=unit or "it", dynamic_ncols=True,
                             leave=True)

    def update(self, k: int = 1) -> None:
        self.n += k
        if self._bar is not None:
            self._bar.update(k)
            return
        now = time.monotonic()
        if now - self._last >= self._interval or (self.total is not None and self.n >= self.total):
            self._last = now
            self._log.info("%s", self.line())

    def set_postfix(self, text: str) -> None:
        """Details appended to the line (tqdm's postfix on a terminal), shown from the next update on."""
        self._postfix = text
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)

    def line(self) -> str:
        elapsed = max(time.monotonic() - self._t0, 1e-9)
        rate = (self.n - self._start_n) / elapsed
        tail = f", {self._postfix}" if self._postfix else ""
        if self.total:
            left = max(self.total - self.n, 0)
            eta = left / rate if rate > 0 else (0.0 if left == 0 else float("inf"))
            eta_s = f"{eta:.0f}s" if eta != float("inf") else "?"
            return (f"[{self.label}] {self.n}/{self.total} ({100 * self.n / self.total:.0f}%) "
                    f"{rate:.2f}{self._unit}/s ETA {eta_s}{tail}")
        return f"[{self.label}] {self.n} done {rate:.2f}{self._unit}/s{tail}"

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress(items: Iterable[T], label: str, total: int | None = None,
             logger: logging.Logger | None = None) -> Iterator[T]:
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with Progress(label, total, logger) as bar:
        for item in items:
            yield item
            bar.update()
