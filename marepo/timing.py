"""Repeated, interleaved timing: medians with their spread (min-max), for a machine whose speed drifts.

One helper for every speed figure of the project (the benchmarks and the ACE head's run-time choice of
formulation): each variant runs ``repeats`` times, the variants in turn (A, B, A, B, ...), so a slow
minute of a shared or throttled machine hits every variant alike, and each figure is reported as the
median with the fastest and slowest repeat beside it. Two variants differ only when their spreads do
not overlap (:func:`faster_beyond_spread`).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

DEFAULT_REPEATS = 5  # the least a reported speed figure is the median of


@dataclass
class Timing:
    """Per-repeat seconds of one variant, by wall clock and by process CPU time."""

    wall_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)

    def stats(self, clock: str = "wall", scale: float = 1.0) -> dict:
        """``{"median", "min", "max", "repeats"}`` of ``clock`` (``wall`` or ``cpu``) times ``scale``."""
        values = [v * scale for v in (self.wall_s if clock == "wall" else self.cpu_s)]
        if not values:
            raise ValueError("Timing.stats: no repeat was timed")
        return {"median": statistics.median(values), "min": min(values), "max": max(values),
                "repeats": len(values)}


def interleaved(variants: dict[str, Callable[[], object]], repeats: int = DEFAULT_REPEATS, warmup: int = 1,
                wall_clock: Callable[[], float] = time.perf_counter,
                cpu_clock: Callable[[], float] = time.process_time) -> dict[str, Timing]:
    """Time every variant ``repeats`` times, in turn, after ``warmup`` untimed rounds (allocator, oneDNN
    primitives). The clocks are parameters so that a test can drive the order and the times."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"interleaved: expected repeats >= 1 and warmup >= 0, got {repeats}, {warmup}")
    for _ in range(warmup):
        for fn in variants.values():
            fn()
    timings = {name: Timing() for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            w0, c0 = wall_clock(), cpu_clock()
            fn()
            timings[name].cpu_s.append(cpu_clock() - c0)
            timings[name].wall_s.append(wall_clock() - w0)
    return timings


def faster_beyond_spread(a: dict, b: dict) -> bool:
    """Whether ``a`` (a :meth:`Timing.stats` dict) is faster than ``b`` beyond the spread: ``a``'s slowest
    repeat beats ``b``'s fastest. Overlapping spreads mean equal within this machine's noise."""
    return a["max"] < b["min"]


def spread_text(stats: dict, unit: str = "ms", scale: float = 1e3, digits: int = 1) -> str:
    """``"123.4 ms (110.0-130.2)"``: the median and the min-max of a :meth:`Timing.stats` dict."""
    f = f"{{:.{digits}f}}"
    return (f"{f.format(stats['median'] * scale)} {unit} "
            f"({f.format(stats['min'] * scale)}-{f.format(stats['max'] * scale)})")
