"""MDD point caches (LightWave, Blender): positions only, big-endian.

Layout: ``int32 numFrames``, ``int32 numPoints``, ``float32 times[numFrames]`` (seconds),
then ``numFrames x numPoints x 3`` float32. Some writers (Blender's exporter) put one extra
rest-pose block right after the times; a file of exactly that size is accepted and the rest
block skipped. The frame rate is ``1 / (times[1] - times[0])`` when the times are evenly
spaced, else ``None``. The writer stores times ``i / frame_rate`` (30 fps when the sequence
has no frame rate, since MDD cannot say "unknown") and no rest block.

Cells come from a topology file (``--topology FILE``); the writer puts one next to the cache
(see :mod:`vcm.formats.pc2`). Frames are read through ``np.memmap``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vcm.errors import InputError
from vcm.formats.atomic import atomic_write
from vcm.formats.pc2 import check_topology, needs_topology, write_sidecar
from vcm.formats.registry import CacheSource, SequenceFormat, check_file, register, write_positions
from vcm.formats.sequence import MeshSequence
from vcm.formats.topology import Topology

#: Frame rate written when a sequence has none.
DEFAULT_FRAME_RATE = 30.0


def _frame_rate(times: np.ndarray) -> float | None:
    if len(times) < 2:
        return None
    # The times are whatever the file holds (NaN, signalling NaN, subnormal steps): no
    # warnings, and anything but a finite positive rate is "unknown".
    with np.errstate(all="ignore"):
        t = times.astype(np.float64)
        if not np.isfinite(t).all():
            return None
        # The mean step over the whole range is more precise than any one float32 difference.
        step = (t[-1] - t[0]) / (len(t) - 1)
        if step <= 0 or not np.allclose(np.diff(t), step, rtol=1e-3, atol=0):
            return None
        rate = 1.0 / step
    return float(round(rate, 6)) if np.isfinite(rate) else None


def read(path: Path, topology: Topology | None = None) -> MeshSequence:
    """Read an MDD cache (memory-mapped) with cells from ``topology``."""
    p = os.fspath(path)
    check_file(p)
    size = os.path.getsize(p)
    with open(p, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise InputError(f"size {size} bytes is too small for an MDD header", p)
        n_frames, n_points = (int(x) for x in np.frombuffer(head, ">i4"))
        if n_frames <= 0 or n_points <= 0:
            raise InputError(f"header has {n_frames} frames and {n_points} points "
                             "(not an MDD file?)", p)
        times_end = 8 + 4 * n_frames
        plain = times_end + 12 * n_points * n_frames
        rest = plain + 12 * n_points
        if size not in (plain, rest):
            raise InputError(f"size {size} bytes does not match header (expected {plain}, or "
                             f"{rest} with a rest pose: {n_frames} frames of {n_points} "
                             "points)", p)
        times = np.frombuffer(f.read(4 * n_frames), ">f4")
    if topology is None:
        raise needs_topology(p, "MDD")
    check_topology(topology, n_points, p)
    offset = times_end + (12 * n_points if size == rest else 0)
    pos = np.memmap(p, dtype=">f4", mode="r", offset=offset, shape=(n_frames, n_points, 3))
    return MeshSequence(topology, CacheSource(pos, p), frame_rate=_frame_rate(times), name=p)


def write(seq: MeshSequence, path: Path, progress: bool = False) -> list[Path]:
    """Write ``seq`` as MDD plus its topology file (both atomic)."""
    path = Path(path)
    rate = seq.frame_rate or DEFAULT_FRAME_RATE
    with atomic_write(path) as f:
        f.write(np.array([seq.n_frames, seq.n_vertices], ">i4").tobytes())
        f.write((np.arange(seq.n_frames, dtype=np.float64) / rate).astype(">f4").tobytes())
        write_positions(f, seq, ">f4", path.name, progress)
        side = write_sidecar(seq, path)
    return [path, side]


FORMAT = SequenceFormat(
    name="mdd",
    extensions=(".mdd",),
    read=read,
    write=write,
    needs_topology=True,
    description="MDD point cache (positions only; needs --topology FILE)",
)
register(FORMAT)
