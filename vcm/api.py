"""The two-call Python API (as simple as DracoPy's): :func:`compress` and :func:`decompress`.

>>> import vcm
>>> report = vcm.compress("seq/*.obj", "seq.vcm")                 # bounded at Draco-11's error
>>> positions, cells = vcm.decompress("seq.vcm")                   # [T, V, 3] float32, cells
>>> vcm.compress(positions, "again.vcm", cells=cells, max_error="0.01%")
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from vcm.codec import CompressReport
from vcm.errors import InputError
from vcm.formats import CellKind, MeshSequence, Topology, read_sequence


def _topology_from_cells(cells: np.ndarray | Sequence[Sequence[int]], n_vertices: int) -> Topology:
    if isinstance(cells, Topology):
        return cells
    if isinstance(cells, np.ndarray) and cells.ndim == 2:
        kinds = {2: CellKind.EDGE, 3: CellKind.TRIANGLE, 4: CellKind.QUAD}
        if cells.shape[1] not in kinds:
            raise InputError(f"cells of {cells.shape[1]} corners: give a Topology for tetrahedra or polygons")
        return Topology(n_vertices, kinds[cells.shape[1]], cells)
    faces = [np.asarray(f, np.int32) for f in cells]
    return Topology(n_vertices, CellKind.POLYGON, np.concatenate(faces), np.array([len(f) for f in faces]))


def compress(
    frames_or_paths: np.ndarray | str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    cells: np.ndarray | Topology | None = None,
    max_error: float | str | None = None,
    model: str | os.PathLike[str] | None = None,
) -> CompressReport:
    """Compress a registered sequence into a ``.vcm`` stream.

    Args:
        frames_or_paths: positions ``[T, V, 3]`` (then ``cells`` is needed), or what
            ``vcm compress`` takes: files, a folder, a glob, one cache file.
        out: the stream to write (atomically).
        cells: ``[C, 2|3|4]`` edges/triangles/quads, a list of polygons, or a
            :class:`~vcm.formats.Topology` (tetrahedra: ``Topology(V, "tetra", cells)``).
        max_error: per-coordinate bound, data units or ``"P%"`` of the bbox diagonal;
            default Draco's 11-bit quantisation error.
        model: a ``.vcmm`` model bundle for this mesh (optional).

    Returns:
        The :class:`~vcm.codec.CompressReport` (bytes, bits per vertex per frame, errors).
    """
    from vcm.pipeline import compress_sequence, resolve_model

    if isinstance(frames_or_paths, np.ndarray):
        x = np.asarray(frames_or_paths, np.float32)
        if x.ndim == 2:
            x = x[None]
        if cells is None:
            raise InputError("positions need their cells (cells=...)")
        seq = MeshSequence.from_arrays(x, _topology_from_cells(cells, x.shape[1]))
    else:
        paths = [frames_or_paths] if isinstance(frames_or_paths, (str, os.PathLike)) else list(frames_or_paths)
        seq = read_sequence(paths, topology=cells if isinstance(cells, Topology) else None)
    bundle = resolve_model(model) if model else None
    return compress_sequence(seq, out, model=bundle, max_error=max_error).report


def decompress(
    path: str | os.PathLike[str], frames: slice | tuple[int, int] | None = None,
    model: str | os.PathLike[str] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Decode a ``.vcm`` stream: ``(positions [n, V, 3] float32, cells)``.

    ``frames`` picks a range (``slice(10, 20)`` or ``(10, 20)``; only those chunks are read).
    ``cells`` is ``[C, k]`` int32, or the flat index array of polygons (their sizes are in
    ``vcm.pipeline.open_decoded(path).topology.sizes``).
    """
    from vcm.pipeline import open_decoded

    start, stop = 0, None
    if isinstance(frames, slice):
        start, stop = frames.start or 0, frames.stop
    elif frames is not None:
        start, stop = frames
    seq = open_decoded(path, model, start, stop)
    return seq.positions, seq.topology.cells
