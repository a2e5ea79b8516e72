"""An ordered, bounded map over threads: the codec's one way of using every core.

Chunks are independent, so they are coded (and decoded) in a thread pool while the caller
consumes results strictly in input order; at most ``in_flight`` items are submitted ahead,
which bounds memory. The heavy parts (numpy, the compiled coder) release the GIL.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

In = TypeVar("In")
Out = TypeVar("Out")


def ordered_map(fn: Callable[[In], Out], items: Iterable[In], threads: int,
                in_flight: int | None = None) -> Iterator[Out]:
    """``fn(item)`` for each item, in order, computed by ``threads`` workers.

    ``items`` is consumed in the caller's thread, at most ``in_flight`` (default
    ``threads + 1``) ahead of what was yielded. With one thread nothing is started. An
    exception raised by ``fn`` is re-raised when its item's turn comes; items after it are
    cancelled or waited for, never yielded.
    """
    if threads <= 1:
        for item in items:
            yield fn(item)
        return
    ahead = max(1, in_flight if in_flight is not None else threads + 1)
    pending: deque[Future[Out]] = deque()
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="vcm-chunk")
    closed = False
    try:
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= ahead:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    except GeneratorExit:
        closed = True
        raise
    finally:
        for f in pending:
            f.cancel()
        # A generator left half-read is closed by the garbage collector, which may run inside
        # another thread's start-up (threading's _shutdown_locks_lock held): joining threads
        # there deadlocks (a test run hung so, 2026-12-25). Closed, it lets the items already
        # running finish on their own; otherwise (done, or an error) it waits for them.
        pool.shutdown(wait=not closed)


def in_background(fn: Callable[..., Out], *args) -> Future[Out]:
    """``fn(*args)`` on its own thread, started now; ``.result()`` waits (and re-raises)."""
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vcm-side")
    try:
        return pool.submit(fn, *args)
    finally:
        pool.shutdown(wait=False)  # the thread ends when fn returns


@contextmanager
def kernel_cores(threads: int | None) -> Iterator[None]:
    """While inside: with an explicit ``threads``, the compiled kernel's axis threads count on
    that many cores (``threads=1``: the calling thread does all the work, so ``--threads 1`` is
    one core in all: `vcm archive --threads 1` ran 2.9 s of CPU in 2.4 s of wall before). None
    leaves the kernel's default. Only speed depends on it, never bytes or frames."""
    from vcm.codec import kernels

    if threads is None:
        yield
        return
    before = kernels.set_axis_threads(threads)
    try:
        yield
    finally:
        kernels.set_axis_threads(before)
