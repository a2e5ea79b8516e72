"""Error types shared by every subpackage.

A :class:`VcmError` is a *user* error: bad input, a corrupt stream, a model for another mesh.
The CLI prints its message as one line and exits with status 2; anything else is a bug and
keeps its traceback.
"""

from __future__ import annotations

import os


class VcmError(Exception):
    """A user-facing error; ``str(err)`` is the one line the CLI prints."""

    def __init__(self, message: str, path: str | os.PathLike[str] | None = None) -> None:
        self.path = None if path is None else os.fspath(path)
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class InputError(VcmError):
    """An input file is missing, unreadable, malformed or inconsistent."""


class TopologyMismatchError(VcmError):
    """Frames, a model or a stream disagree about the mesh connectivity."""


class StreamError(VcmError):
    """A ``.vcm`` stream or ``.vcmm`` bundle is corrupt, truncated or of an unknown version."""
