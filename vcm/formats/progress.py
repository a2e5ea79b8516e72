"""Progress bars that cost nothing when nobody sees them.

Importing tqdm (which pulls in ``importlib.metadata``, ``email`` and ``multiprocessing``)
takes about 30 ms, a tenth of a ``vcm decompress`` of a small stream; a disabled bar has no
reason to pay it, so :func:`bar` imports tqdm only for a bar that is shown.
"""

from __future__ import annotations

from typing import Any


class _NoBar:
    """What :func:`bar` gives when the bar is off: ``update`` and the context protocol only."""

    def update(self, n: int = 1) -> None:
        """Count nothing."""

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def bar(total: int, unit: str, desc: str, enabled: bool) -> Any:
    """A tqdm bar over ``total`` items when ``enabled``, else an object whose ``update``
    does nothing; both are context managers."""
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc)
