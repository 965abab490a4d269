"""The background-thread helpers of :mod:`pipelines.stages.prefetch`: order, error rule, early stop."""

import threading
import traceback
from contextlib import closing

import pytest

from pipelines.stages.prefetch import prefetch, write_behind


def _failing(n_good: int):
    yield from range(n_good)
    raise KeyError("producer broke")


def test_prefetch_keeps_order_and_ends():
    assert list(prefetch(range(50), depth=3)) == list(range(50))
    assert list(prefetch([], depth=1)) == []


def test_prefetch_reraises_the_producers_error_with_its_traceback_after_the_good_items():
    got = []
    with pytest.raises(KeyError, match="producer broke") as info:
        for item in prefetch(_failing(4), depth=2):
            got.append(item)
    assert got == [0, 1, 2, 3]
    assert "_failing" in "".join(traceback.format_tb(info.value.__traceback__))


def test_consumer_leaving_early_stops_the_producer():
    produced = []

    def endless():
        while True:
            produced.append(len(produced))
            yield produced[-1]

    with closing(prefetch(endless(), depth=2, name="test-endless")) as items:
        assert next(items) == 0
        (producer,) = [t for t in threading.enumerate() if t.name == "test-endless"]
    assert not producer.is_alive()  # closing the generator joined it
    # It made at most: the item taken, the queue's depth, and the one it was handing over.
    assert len(produced) <= 4


def test_prefetch_rejects_a_depth_below_one():
    with pytest.raises(ValueError, match="depth"):
        next(prefetch(range(3), depth=0))


def test_write_behind_consumes_every_item_in_order():
    seen = []
    with write_behind(lambda items: seen.extend(items), depth=2) as put:
        for k in range(20):
            put(k)
    assert seen == list(range(20))


def test_write_behind_reraises_the_consumers_error_at_a_put_or_the_end():
    def consume(items):
        for item in items:
            if item == 3:
                raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        with write_behind(consume, depth=1) as put:
            for k in range(1000):
                put(k)
    with pytest.raises(OSError, match="disk full"):
        with write_behind(consume, depth=10) as put:
            for k in range(4):  # all fit in the queue: the error comes at the block's end
                put(k)


def test_an_error_in_the_block_stops_the_consumer_without_finishing():
    finished = []

    def consume(items):
        for _ in items:
            pass
        finished.append(True)  # the normal end; must not run when the block failed

    with pytest.raises(ZeroDivisionError):
        with write_behind(consume, depth=2) as put:
            put(1)
            1 / 0
    assert finished == []
