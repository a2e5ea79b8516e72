"""PC2 point caches (Blender, 3ds Max): positions only, little-endian.

Layout: ``char[12] "POINTCACHE2\\0"``, ``int32 version`` (1), ``int32 numPoints``,
``float32 startFrame``, ``float32 sampleRate``, ``int32 numSamples``, then
``numSamples x numPoints x 3`` float32. The file holds no cells, so reading needs a topology
file (``--topology FILE``); writing puts one next to the cache (``<stem>.obj``, or
``<stem>.vtu`` for tetrahedra).

``startFrame`` and ``sampleRate`` are in *frames* (Blender writes ``sampleRate = 1``: one
sample per frame), not seconds, so a PC2 carries no frame rate: sequences read from PC2 have
``frame_rate = None``. The writer stores ``startFrame = 0``, ``sampleRate = 1``.

Frames are read through ``np.memmap``: a 10,000-frame, 50,000-vertex cache streams in
bounded memory.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from vcm.errors import InputError
from vcm.formats.atomic import atomic_write
from vcm.formats.registry import (
    CacheSource,
    SequenceFormat,
    by_name,
    check_file,
    register,
    write_positions,
)
from vcm.formats.sequence import MeshSequence
from vcm.formats.topology import CellKind, Topology

MAGIC = b"POINTCACHE2\0"
_HEADER = struct.Struct("<12siiffi")


def needs_topology(path: str | os.PathLike[str], fmt: str) -> InputError:
    """The error for a points-only cache read without a topology file."""
    return InputError(f"{fmt} stores positions only; pass --topology FILE (an OBJ/PLY/OFF/"
                      "VTU/MSH file with the mesh's cells)", path)


def check_topology(topology: Topology, n_points: int, path: str) -> None:
    if topology.n_vertices != n_points:
        raise InputError(f"has {n_points} points but the topology file has "
                         f"{topology.n_vertices} vertices", path)


def read(path: Path, topology: Topology | None = None) -> MeshSequence:
    """Read a PC2 cache (memory-mapped) with cells from ``topology``."""
    p = os.fspath(path)
    check_file(p)
    size = os.path.getsize(p)
    with open(p, "rb") as f:
        head = f.read(_HEADER.size)
    if len(head) < _HEADER.size or head[:12] != MAGIC:
        raise InputError("not a PC2 file (no POINTCACHE2 signature)", p)
    _, version, n_points, _start, _rate, n_samples = _HEADER.unpack(head)
    if n_points <= 0 or n_samples <= 0:
        raise InputError(f"header has {n_points} points and {n_samples} samples", p)
    expected = _HEADER.size + 12 * n_points * n_samples
    if size != expected:
        raise InputError(f"size {size} bytes does not match header (expected {expected}: "
                         f"{n_samples} samples of {n_points} points)", p)
    if topology is None:
        raise needs_topology(p, "PC2")
    check_topology(topology, n_points, p)
    pos = np.memmap(p, dtype="<f4", mode="r", offset=_HEADER.size,
                    shape=(n_samples, n_points, 3))
    return MeshSequence(topology, CacheSource(pos, p), frame_rate=None, name=p)


def sidecar_path(path: Path, topology: Topology) -> Path:
    """Where a points-only cache's topology file goes: ``<stem>.obj`` (``.vtu`` for tets)."""
    return path.with_suffix(".vtu" if topology.kind is CellKind.TETRA else ".obj")


def write_sidecar(seq: MeshSequence, path: Path) -> Path:
    """Write the topology file for a points-only cache, with frame 0's positions."""
    side = sidecar_path(path, seq.topology)
    fmt = by_name(side.suffix)
    attrs = {k: np.asarray(v[0]) for k, v in seq.attributes.items()}
    data = fmt.make_encoder(seq.topology)(seq.read(0, 1)[0], attrs)
    with atomic_write(side) as f:
        f.write(data)
    return side


def write(seq: MeshSequence, path: Path, progress: bool = False) -> list[Path]:
    """Write ``seq`` as PC2 plus its topology file (both atomic)."""
    path = Path(path)
    with atomic_write(path) as f:
        f.write(_HEADER.pack(MAGIC, 1, seq.n_vertices, 0.0, 1.0, seq.n_frames))
        write_positions(f, seq, "<f4", path.name, progress)
        # Inside the cache's atomic block: if the topology file fails, no cache appears.
        side = write_sidecar(seq, path)
    return [path, side]


FORMAT = SequenceFormat(
    name="pc2",
    extensions=(".pc2",),
    read=read,
    write=write,
    needs_topology=True,
    description="PC2 point cache (positions only; needs --topology FILE)",
)
register(FORMAT)
