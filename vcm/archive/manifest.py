"""The archive manifest (docs/format-archive.md) and the lock that gives one run the folder.

The manifest is the archive's only index: an entry exists only for a verified stream. It is
written by one process (the client of a distributed run, never a worker), atomically, and
always merged with what is on disk at that moment, so an entry written by anyone else is
never dropped.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from vcm.errors import InputError, VcmError
from vcm.formats import atomic_write

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "vcm-archive"
MANIFEST_VERSION = 2
#: Versions this reader understands (1: every entry has a model, no ``topologies``).
READABLE_VERSIONS = (1, 2)
#: ``kind`` of a row of ``topologies``: chosen by estimate or forced (none, pca, ae), or a
#: model given with ``-m`` / found in the archive (given).
TOPOLOGY_KINDS = ("none", "pca", "ae", "given")
#: The lock file a run holds (``flock``) while it works on an archive folder.
LOCK = ".lock"


@dataclass
class ArchiveEntry:
    """One archived cache (a row of the manifest's ``entries``)."""

    source: str
    signature: list[int]
    name: str
    stream: str
    model: str
    topology_hash: str
    frames: int
    vertices: int
    source_bytes: int
    stream_bytes: int
    bpvf: float
    max_error_bound: float
    max_error: float
    mean_error: float
    bbox_diagonal: float
    seconds: float
    verified: bool = True
    #: Seconds of the verifying decode (part of ``seconds``); absent in version 1.
    verify_seconds: float = 0.0


@dataclass
class FailedEntry:
    """A cache the last run that tried it could not archive (a row of ``failed``)."""

    source: str
    signature: list[int]
    reason: str


def source_signature(path: str) -> list[int]:
    """``[n_files, total_bytes, newest_mtime_ns]`` of a file or directory: what says
    "unchanged" on a rerun without reading the data again."""
    p = Path(path)
    files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
    stats = [f.stat() for f in files]
    newest = max((s.st_mtime_ns for s in stats), default=0)
    return [len(files), int(sum(s.st_size for s in stats)), int(newest)]


def _rows(data: dict[str, Any], key: str, cls: type) -> list[Any]:
    rows = data.get(key, [])
    if not isinstance(rows, list):
        raise TypeError(f"{key} must be a list")
    return [cls(**r) for r in rows]


def load_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The archive's manifest (an empty one when the directory has none), ``entries`` parsed
    into :class:`ArchiveEntry` and ``failed`` into :class:`FailedEntry`; anything else is an
    :class:`InputError` naming the file."""
    path = os.path.join(directory, MANIFEST)
    if not os.path.exists(path):
        return {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "models": {},
                "topologies": {}, "entries": [], "failed": []}
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read archive manifest ({exc})", path) from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise InputError("not a vcm archive manifest", path)
    if data.get("version") not in READABLE_VERSIONS:
        raise InputError(f"archive manifest version {data.get('version')} is not supported "
                         f"(this vcm reads versions {', '.join(map(str, READABLE_VERSIONS))})", path)
    try:
        for key in ("models", "topologies"):
            if not isinstance(data.get(key, {}), dict):
                raise TypeError(f"{key} must be an object")
            data.setdefault(key, {})
        for topo, row in data["topologies"].items():
            if not isinstance(row, dict) or row.get("kind") not in TOPOLOGY_KINDS:
                raise TypeError(f"topology {str(topo)[:16]} has no valid kind")
        data["entries"] = _rows(data, "entries", ArchiveEntry)
        data["failed"] = _rows(data, "failed", FailedEntry)
    except TypeError as exc:
        raise InputError(f"archive manifest is invalid ({exc})", path) from None
    return data


def save_manifest(directory: str, models: dict[str, str], entries: Iterable[ArchiveEntry],
                  failed: Iterable[FailedEntry],
                  topologies: dict[str, dict[str, Any]] | None = None) -> None:
    """Merge this run's ``models``, ``topologies`` (the model choice per topology),
    ``entries`` and ``failed`` rows into the manifest on disk
    (read again now) and write it atomically. A source archived now leaves ``failed``; a
    source that failed now keeps an older verified entry (its stream is still valid)."""
    current = load_manifest(directory)
    merged_models = {**current["models"], **models}
    merged = {e.source: e for e in current["entries"]}
    ours = {e.source: e for e in entries}
    merged.update(ours)
    bad = {f.source: f for f in current["failed"]}
    bad.update({f.source: f for f in failed})
    for src in ours:
        bad.pop(src, None)
    merged_topologies = {**current["topologies"], **(topologies or {})}
    data = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "models": merged_models,
            "topologies": dict(sorted(merged_topologies.items())),
            "entries": [asdict(e) for e in sorted(merged.values(), key=lambda e: e.name)],
            "failed": [asdict(f) for f in sorted(bad.values(), key=lambda f: f.source)]}
    with atomic_write(os.path.join(directory, MANIFEST), "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")


@contextlib.contextmanager
def archive_lock(directory: str, log: Callable[[str], None] = lambda msg: None,
                 wait: bool = True) -> Iterator[None]:
    """Hold ``directory/.lock`` (``fcntl.flock``, exclusive) for the duration of a run. Another
    run on the same folder waits for it (``wait``) or is refused with an :class:`VcmError`.
    The lock dies with its process (even ``kill -9``), so a crashed run never blocks the next.
    """
    path = os.path.join(directory, LOCK)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise InputError(f"cannot create the archive lock file: {err.strerror}", path) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another process"
            if not wait:
                raise VcmError(f"another vcm archive ({holder}) is writing to this archive; "
                               "try again when it has finished", directory) from None
            log(f"waiting for another vcm archive ({holder}) to finish with {directory}")
            t0 = time.monotonic()
            fcntl.flock(fd, fcntl.LOCK_EX)
            log(f"the other run finished after {time.monotonic() - t0:.0f} s; continuing")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the flock
