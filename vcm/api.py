"""The Python API, as simple as DracoPy's: files with :func:`compress` / :func:`decompress`,
bytes with :func:`encode` / :func:`decode`.

>>> import vcm
>>> report = vcm.compress("seq/*.obj", "seq.vcm")                 # bounded at Draco-11's error
>>> positions, cells = vcm.decompress("seq.vcm")                   # [T, V, 3] float32, cells
>>> vcm.compress(positions, "again.vcm", cells=cells, max_error="0.01%")
>>> data = vcm.encode(positions, cells, max_error=0.001)           # bytes of a .vcm stream
>>> mesh = vcm.decode(data)                                        # Decoded(positions, cells, sizes)
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from vcm.errors import InputError
from vcm.formats import CellKind, MeshSequence, Topology, read_sequence
from vcm.pipeline import CompressReport


class Decoded(NamedTuple):
    """A decoded stream (:func:`decode`).

    Attributes:
        positions: ``[T, V, 3]`` float32.
        cells: ``[C, k]`` int32 (k = 2, 3, 4 corners), or for polygons the flat corner indices.
        sizes: corners per polygon (``[C]`` int32) for polygon meshes, else None.
    """

    positions: np.ndarray
    cells: np.ndarray
    sizes: np.ndarray | None


def _topology_from_cells(cells: np.ndarray | Sequence[Sequence[int]] | Topology, n_vertices: int) -> Topology:
    if isinstance(cells, Topology):
        return cells
    if isinstance(cells, np.ndarray) and cells.ndim == 2:
        kinds = {2: CellKind.EDGE, 3: CellKind.TRIANGLE, 4: CellKind.QUAD}
        if cells.shape[1] not in kinds:
            raise InputError(f"cells of {cells.shape[1]} corners: give a Topology for tetrahedra or polygons")
        return Topology(n_vertices, kinds[cells.shape[1]], cells)
    faces = [np.asarray(f, np.int32) for f in cells]
    if not faces:
        raise InputError("no cells given")
    return Topology(n_vertices, CellKind.POLYGON, np.concatenate(faces), np.array([len(f) for f in faces]))


def _sequence_of(positions: np.ndarray, cells: np.ndarray | Sequence[Sequence[int]] | Topology | None
                 ) -> MeshSequence:
    x = np.asarray(positions, np.float32)
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3 or x.shape[-1] != 3:
        raise InputError(f"positions must be [T, V, 3] (or [V, 3]), got shape {x.shape}")
    if cells is None:
        raise InputError("positions need their cells (cells=...)")
    return MeshSequence.from_arrays(x, _topology_from_cells(cells, x.shape[1]))


def _bound(max_error: float | str | None, lossless: bool) -> tuple[float | str | None, bool]:
    """``max_error=0`` is lossless, as ``lossless=True`` is."""
    if isinstance(max_error, (int, float)) and not isinstance(max_error, bool) and max_error == 0:
        return None, True
    return max_error, lossless


def compress(
    frames_or_paths: np.ndarray | str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    cells: np.ndarray | Topology | None = None,
    max_error: float | str | None = None,
    model: str | os.PathLike[str] | None = None,
    *,
    lossless: bool = False,
    threads: int | None = None,
    warp: bool = False,
) -> CompressReport:
    """Compress a registered sequence into a ``.vcm`` stream.

    Args:
        frames_or_paths: positions ``[T, V, 3]`` (then ``cells`` is needed), or what
            ``vcm compress`` takes: files, a folder, a glob, one cache file.
        out: the stream to write (atomically).
        cells: ``[C, 2|3|4]`` edges/triangles/quads, a list of polygons, or a
            :class:`~vcm.formats.Topology` (tetrahedra: ``Topology(V, "tetra", cells)``).
        max_error: per-coordinate bound, data units or ``"P%"`` of the bbox diagonal;
            default Draco's 11-bit quantisation error; 0: lossless.
        model: a ``.vcmm`` model bundle for this mesh (optional).
        lossless: every coordinate decodes bit for bit (float32), as ``max_error=0``.
        threads: coding threads (None: every usable core); the bytes do not depend on it.
        warp: also try warp chunks (stream version 7): 5-34 % smaller where motion is large
            at fine bounds, encoding up to 15x slower there.

    Returns:
        The :class:`~vcm.codec.CompressReport` (bytes, bits per vertex per frame, errors).
    """
    from vcm.pipeline import compress_sequence, resolve_model

    if isinstance(frames_or_paths, np.ndarray):
        seq = _sequence_of(frames_or_paths, cells)
    else:
        paths = [frames_or_paths] if isinstance(frames_or_paths, (str, os.PathLike)) else list(frames_or_paths)
        seq = read_sequence(paths, topology=cells if isinstance(cells, Topology) else None)
    bundle = resolve_model(model) if model else None
    max_error, lossless = _bound(max_error, lossless)
    return compress_sequence(seq, out, model=bundle, max_error=max_error, lossless=lossless,
                             threads=threads, warp=warp).report


def decompress(
    path: str | os.PathLike[str], frames: slice | tuple[int, int] | None = None,
    model: str | os.PathLike[str] | None = None, *, threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Decode a ``.vcm`` stream: ``(positions [n, V, 3] float32, cells)``.

    ``frames`` picks a range (``slice(10, 20)`` or ``(10, 20)``; only those chunks are read).
    ``cells`` is ``[C, k]`` int32, or the flat index array of polygons (their sizes: use
    :func:`decode`, whose result names them).
    """
    from vcm.pipeline import open_decoded

    seq = open_decoded(path, model, *_range(frames), threads=threads)
    return seq.positions, seq.topology.cells


def _range(frames: slice | tuple[int, int] | None) -> tuple[int, int | None]:
    if isinstance(frames, slice):
        if frames.step not in (None, 1):
            raise InputError(f"frames: a range with step 1, got step {frames.step}")
        return frames.start or 0, frames.stop
    if frames is not None:
        start, stop = frames
        return start, stop
    return 0, None


def encode(
    positions: np.ndarray,
    cells: np.ndarray | Sequence[Sequence[int]] | Topology,
    max_error: float | str | None = None,
    *,
    model: str | os.PathLike[str] | None = None,
    lossless: bool = False,
    threads: int | None = None,
) -> bytes:
    """Positions ``[T, V, 3]`` (or one frame ``[V, 3]``) and their cells as the bytes of a
    ``.vcm`` stream (what :func:`compress` writes to a file); arguments as there."""
    from vcm.pipeline import encode_sequence_bytes, resolve_model

    seq = _sequence_of(positions, cells)
    bundle = resolve_model(model) if model else None
    max_error, lossless = _bound(max_error, lossless)
    data, _ = encode_sequence_bytes(seq, model=bundle, max_error=max_error, lossless=lossless,
                                    threads=threads)
    return data


def decode(
    data: bytes, frames: slice | tuple[int, int] | None = None,
    model: str | os.PathLike[str] | None = None, *, threads: int | None = None,
) -> Decoded:
    """The bytes of a ``.vcm`` stream (from :func:`encode`, or a file's) decoded:
    ``Decoded(positions, cells, sizes)``; ``frames`` and ``model`` as in :func:`decompress`."""
    from vcm.pipeline import open_decoded

    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError(f"decode takes the bytes of a stream, got {type(data).__name__} "
                         "(for a file: vcm.decompress)")
    seq = open_decoded(bytes(data), model, *_range(frames), threads=threads)
    topo = seq.topology
    return Decoded(seq.positions, topo.cells, topo.sizes)
