"""A background thread beside a loop, through a bounded queue: reading ahead of it (:func:`prefetch`)
or writing behind it (:func:`write_behind`), with one error rule for both.

The rule: an exception in the background thread is re-raised in the loop's thread (the same exception
object, so its traceback shows where the background thread failed) at the next hand-over or when the
loop ends; the loop leaving early (a ``break``, an exception, a closed generator) makes the background
thread stop at its next hand-over and is waited for, so no thread outlives its loop. Items keep their
order; at most ``depth`` of them wait in the queue.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import TypeVar

T = TypeVar("T")

_POLL_S = 0.2  # how often a blocked hand-over checks whether the other side has left
_END = object()


class _Failed:
    """A producer's exception, travelling to the consumer in the place of the item it failed on."""

    def __init__(self, exc: BaseException):
        self.exc = exc


class _Left(Exception):
    """The loop's side has left: the background consumer ends without finishing its work."""


class _Channel:
    """A bounded queue that the loop's side can close (it left); the blocked side then gives up."""

    def __init__(self, depth: int):
        if depth < 1:
            raise ValueError(f"depth: expected >= 1, got {depth}")
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self.closed = threading.Event()

    def put(self, item) -> bool:
        """Hand ``item`` over; False (item dropped) once the channel is closed."""
        while not self.closed.is_set():
            try:
                self._queue.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def get(self):
        """The next item; raises :class:`_Left` once the channel is closed."""
        while not self.closed.is_set():
            try:
                return self._queue.get(timeout=_POLL_S)
            except queue.Empty:
                continue
        raise _Left()


def prefetch(items: Iterable[T], depth: int, name: str = "prefetch") -> Iterator[T]:
    """``items``, produced in a background thread up to ``depth`` ahead of the consumer.

    Close the generator when leaving a loop early (``with contextlib.closing(prefetch(...))``, or
    ``yield from`` it inside a generator) so the producer stops at once, not when garbage collected.
    """
    channel = _Channel(depth)

    def produce() -> None:
        try:
            for item in items:
                if not channel.put(item):
                    return
            channel.put(_END)
        except BaseException as exc:  # re-raised in the consumer, with this thread's traceback
            channel.put(_Failed(exc))

    thread = threading.Thread(target=produce, name=name, daemon=True)
    thread.start()
    try:
        while (item := channel.get()) is not _END:
            if isinstance(item, _Failed):
                raise item.exc
            yield item
    finally:
        channel.closed.set()
        thread.join()


@contextmanager
def write_behind(consume: Callable[[Iterator[T]], None], depth: int,
                 name: str = "write-behind") -> Iterator[Callable[[T], None]]:
    """Run ``consume(items)`` in a background thread over the items handed to the yielded ``put``
    inside the ``with`` block; the block's end waits for ``consume`` to finish. A failure of
    ``consume`` is raised by the next ``put`` or at the block's end; the block leaving by an exception
    stops ``consume`` at its next item without letting it finish."""
    channel = _Channel(depth)
    errors: list[BaseException] = []

    def items() -> Iterator[T]:
        while (item := channel.get()) is not _END:
            yield item

    def run() -> None:
        try:
            consume(items())
        except _Left:
            pass
        except BaseException as exc:  # re-raised in the loop's thread
            errors.append(exc)
        finally:
            channel.closed.set()  # a put still waiting gives up

    def put(item: T) -> None:
        if not channel.put(item):
            raise errors[0] if errors else RuntimeError(f"{name}: the consumer stopped before the end of its items")

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    try:
        yield put
    except BaseException:
        channel.closed.set()
        thread.join()
        raise
    put(_END)
    thread.join()
    if errors:
        raise errors[0]
