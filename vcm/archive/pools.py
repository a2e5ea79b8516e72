"""Where a batch's tasks run: in this process (the default, no Dask import), or on a
dask.distributed cluster (:mod:`vcm.archive.dask_pool`).

A pool takes ``submit(kind, tag, fn, *args)`` and hands results back from :meth:`results` as
``(tag, result dict)`` in the order they finish; tasks may be submitted while iterating.
``kind`` is ``"inspect"``, ``"choose"`` or ``"compress"``.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Iterator
from typing import Any, Protocol


class Pool(Protocol):
    def submit(self, kind: str, tag: Any, fn: Callable[..., dict], *args: Any) -> None: ...

    def results(self) -> Iterator[tuple[Any, dict]]: ...

    def close(self) -> None: ...


#: In-process order: finish the caches of a topology whose model is ready before training the
#: next one (an interrupted batch then keeps whole topologies).
_LOCAL_ORDER = {"inspect": 0, "compress": 1, "choose": 2}


class InProcessPool:
    """Runs each task when :meth:`results` asks for the next one; ``log`` goes to the tasks so
    that training progress shows as it happens."""

    def __init__(self, log: Callable[[str], None]) -> None:
        self.log = log
        self._queue: list[tuple[int, int, Any, Callable[..., dict], tuple]] = []
        self._count = itertools.count()

    def submit(self, kind: str, tag: Any, fn: Callable[..., dict], *args: Any) -> None:
        heapq.heappush(self._queue, (_LOCAL_ORDER[kind], next(self._count), tag, fn, args))

    def results(self) -> Iterator[tuple[Any, dict]]:
        while self._queue:
            _, _, tag, fn, args = heapq.heappop(self._queue)
            yield tag, fn(*args, log=self.log)

    def close(self) -> None:
        self._queue.clear()
