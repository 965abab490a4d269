"""marepo.timing: interleaved repeats, medians with their spread, and the beyond-the-spread rule."""

from __future__ import annotations

import pytest

from marepo.timing import Timing, faster_beyond_spread, interleaved, spread_text


class StepClock:
    """A clock that advances only when a timed call ends: by the next of ``durations`` (cycled)."""

    def __init__(self, durations: list[float]) -> None:
        self.durations, self.now, self.calls = durations, 0.0, 0

    def __call__(self) -> float:
        if self.calls % 2:  # every second reading ends a timed call
            self.now += self.durations[(self.calls // 2) % len(self.durations)]
        self.calls += 1
        return self.now


def test_variants_run_in_turn_after_the_warmup():
    order: list[str] = []
    timings = interleaved({"a": lambda: order.append("a"), "b": lambda: order.append("b")}, repeats=3, warmup=1)
    assert order == ["a", "b"] * 4  # one warm-up round, then A, B, A, B, A, B
    assert [len(t.wall_s) for t in timings.values()] == [3, 3]
    assert all(len(t.cpu_s) == 3 for t in timings.values())


def test_each_variant_gets_its_own_durations():
    wall = StepClock([0.010, 0.004, 0.012, 0.005, 0.011, 0.006])  # a, b per round
    cpu = StepClock([0.001])
    timings = interleaved({"a": lambda: None, "b": lambda: None}, repeats=3, warmup=0, wall_clock=wall, cpu_clock=cpu)
    a, b = timings["a"].stats("wall"), timings["b"].stats("wall")
    assert a == pytest.approx({"median": 0.011, "min": 0.010, "max": 0.012, "repeats": 3})
    assert b == pytest.approx({"median": 0.005, "min": 0.004, "max": 0.006, "repeats": 3})
    assert timings["a"].stats("cpu")["median"] == pytest.approx(0.001)
    assert faster_beyond_spread(b, a) and not faster_beyond_spread(a, b)
    assert spread_text(a) == "11.0 ms (10.0-12.0)"


def test_overlapping_spreads_are_equal_within_noise():
    fast = {"median": 0.9, "min": 0.8, "max": 1.05}
    slow = {"median": 1.0, "min": 1.0, "max": 1.3}
    assert not faster_beyond_spread(fast, slow) and not faster_beyond_spread(slow, fast)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="repeats >= 1"):
        interleaved({"a": lambda: None}, repeats=0)
    with pytest.raises(ValueError, match="no repeat"):
        Timing().stats()
