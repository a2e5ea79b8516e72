"""A small bounded memo shared by the threads of one process.

The encoder keeps the topology sections it wrote and the reader the meshes it decoded, by key,
so that a second stream of the same mesh skips serial work (docs/codec.md). Both run inside
worker threads (``in_background``, the archive's pool), so the memo takes a lock around every
lookup and insertion, and it bounds what it holds by entries and by bytes: a process that reads
many large meshes keeps only the last few.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class BoundedMemo(Generic[V]):
    """At most ``max_entries`` values and ``max_bytes`` of them (as ``size_of`` counts), the
    oldest inserted dropped first; a value larger than ``max_item_bytes`` is never kept."""

    def __init__(self, max_entries: int, max_bytes: int, max_item_bytes: int,
                 size_of: Callable[[V], int]) -> None:
        self._items: OrderedDict[Hashable, tuple[V, int]] = OrderedDict()
        self._lock = threading.Lock()
        self._bytes = 0
        self.max_entries, self.max_bytes, self.max_item_bytes = max_entries, max_bytes, max_item_bytes
        self._size_of = size_of

    def get(self, key: Hashable) -> V | None:
        """The value kept for ``key``, or None."""
        with self._lock:
            item = self._items.get(key)
        return None if item is None else item[0]

    def put(self, key: Hashable, value: V) -> None:
        """Keep ``value`` for ``key`` when it is small enough, dropping the oldest as needed."""
        size = int(self._size_of(value))
        if size > self.max_item_bytes:
            return
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old[1]
            while self._items and (len(self._items) >= self.max_entries
                                   or self._bytes + size > self.max_bytes):
                _, (_, dropped) = self._items.popitem(last=False)
                self._bytes -= dropped
            self._items[key] = (value, size)
            self._bytes += size

    def clear(self) -> None:
        """Drop everything."""
        with self._lock:
            self._items.clear()
            self._bytes = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
