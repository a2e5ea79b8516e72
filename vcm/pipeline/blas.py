"""One BLAS thread while the codec runs: its chunks are already coded on every core.

numpy's OpenBLAS starts as many threads as cores for each product. Inside the codec every
product is small (a chunk of 4-64 frames against a PCA basis) and the chunk threads already
fill the cores, so each call's BLAS threads only wait on one another: at 1,216,158 vertices a
4-frame chunk's ``PCABundle.encode`` took 5.7-8.1 s of CPU with two BLAS threads on this 2-core
VM under load, 0.13-0.24 s with one (2026-12-25, docs/codec.md "A million-vertex,
thousand-frame cache"). One thread also makes the products' rounding the same at any
``--threads``.

The limit is process-wide (OpenBLAS has one thread count), so it is counted: the first caller
in sets it, the last one out restores what was there, and `vcm archive`'s concurrent
compressions never restore it under one another. threadpoolctl lets only one "controlling"
thread change OpenBLAS's pthreads pool and ignores the others; the first caller in and the last
one out may be different threads, so each change is made with that claim cleared before and
after it.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import threadpoolctl
from threadpoolctl import threadpool_limits

_lock = threading.Lock()
_depth = 0
_limiter: threadpool_limits | None = None


def _unclaimed(change) -> object:
    """``change()`` with threadpoolctl's claim on OpenBLAS cleared before and after it."""
    controller = getattr(threadpoolctl, "OpenBLASController", None)
    clear = getattr(controller, "clear_controlling_thread", None)
    if clear is not None:
        clear(force=True)
    try:
        return change()
    finally:
        if clear is not None:
            clear(force=True)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """While inside (in any thread): numpy's BLAS uses one thread; restored when the last
    caller leaves."""
    global _depth, _limiter
    with _lock:
        if _depth == 0:
            _limiter = _unclaimed(lambda: threadpool_limits(limits=1, user_api="blas"))
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _limiter is not None:
                _unclaimed(_limiter.restore_original_limits)
                _limiter = None
