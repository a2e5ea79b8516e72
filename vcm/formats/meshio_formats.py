"""Gmsh ``.msh`` and VTK ``.vtu``/``.vtk`` meshes, through meshio.

Volume meshes are what these files are for, so tetrahedra win: all ``tetra`` blocks (in file
order) give TETRA cells, and any boundary triangles stored beside them are ignored. A file
without tetrahedra gives its triangles/quads (mixed: POLYGON), or else its lines (EDGE).
Points are kept in file order, including points no cell uses, and rounded to float32.
meshio only reads paths, so archive members go through a temporary file.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import warnings
from typing import Any

import numpy as np

from vcm.errors import InputError
from vcm.formats.registry import (
    Encoder,
    EncoderFactory,
    FrameFormat,
    MeshData,
    check_cells,
    register,
    with_path,
)
from vcm.formats.topology import CellKind, Topology

_MESHIO_FORMAT = {".msh": "gmsh", ".vtu": "vtu", ".vtk": "vtk"}


def _meshio() -> Any:
    import meshio  # imported on first use: it is slow to import and rarely needed

    return meshio


def _indices(cells: np.ndarray, n: int, name: str) -> np.ndarray:
    """A cell block as int64, checked before any integer cast (a value past int32 would be
    wrapped into range silently)."""
    if cells.size == 0:
        return cells.astype(np.int64)
    if cells.dtype.kind not in "iu":
        raise InputError(f"cell indices are {cells.dtype}, not integers", name)
    if int(cells.min()) < 0 or int(cells.max()) >= n:
        raise InputError(f"cell index out of range (vertices 0..{n - 1}, found "
                         f"{int(cells.min())}..{int(cells.max())})", name)
    return cells.astype(np.int64)


def _to_mesh_data(mesh, name: str) -> MeshData:
    pos = np.asarray(mesh.points, np.float64)
    if pos.ndim != 2 or pos.shape[0] == 0:
        raise InputError("no points", name)
    if pos.shape[1] == 2:  # planar meshes: z = 0
        pos = np.concatenate([pos, np.zeros((len(pos), 1))], axis=1)
    pos = pos[:, :3].astype(np.float32)
    n = pos.shape[0]
    blocks = [(c.type, _indices(np.asarray(c.data), n, name)) for c in mesh.cells]
    try:
        tets = [d for t, d in blocks if t == "tetra"]
        if tets:
            return MeshData(pos, Topology(n, CellKind.TETRA, np.concatenate(tets)))
        surf = [d for t, d in blocks if t in ("triangle", "quad") or t.startswith("polygon")]
        if surf:
            ks = {d.shape[1] for d in surf}
            if ks == {3}:
                return MeshData(pos, Topology(n, CellKind.TRIANGLE, np.concatenate(surf)))
            if ks == {4}:
                return MeshData(pos, Topology(n, CellKind.QUAD, np.concatenate(surf)))
            sizes = np.concatenate([np.full(len(d), d.shape[1], np.int32) for d in surf])
            flat = np.concatenate([d.reshape(-1) for d in surf])
            return MeshData(pos, Topology(n, CellKind.POLYGON, flat, sizes))
        lines = [d for t, d in blocks if t == "line"]
        if lines:
            return MeshData(pos, Topology(n, CellKind.EDGE, np.concatenate(lines)))
    except InputError as err:
        raise with_path(err, name) from None
    kinds = ", ".join(sorted({t for t, _ in blocks})) or "none"
    raise InputError(f"no tetra, triangle, quad or line cells (found: {kinds})", name)


def read_file(path: str) -> MeshData:
    """Read one Gmsh/VTK file from disk."""
    ext = os.path.splitext(path)[1].lower()
    if not os.path.isfile(path):
        raise InputError("no such file", path)
    if os.path.getsize(path) == 0:
        raise InputError("empty file", path)
    meshio = _meshio()
    said = io.StringIO()
    try:
        # meshio prints its reasons (stdout) and a rich-formatted error (stderr) before it
        # gives up: keep them off the terminal, the message below carries the reason.
        with warnings.catch_warnings(), contextlib.redirect_stdout(said), \
                contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")  # meshio warns about tags we do not use
            mesh = meshio.read(path, file_format=_MESHIO_FORMAT.get(ext))
        return _to_mesh_data(mesh, path)
    except InputError:
        raise
    # meshio raises many types (ReadError, ValueError, KeyError ...) and, for a file no
    # reader accepts, calls sys.exit(1): every one is this file's fault, not vcm's.
    # KeyboardInterrupt is not caught.
    except (SystemExit, Exception) as err:
        text = str(err).strip() if not isinstance(err, SystemExit) else ""
        text = text or said.getvalue().strip()
        msg = text.splitlines()[0].replace(path, "").strip(" :")[:200] if text else ""
        raise InputError(f"cannot read {ext[1:]} file: "
                         f"{msg or 'meshio found no valid ' + ext[1:] + ' data in it'}",
                         path) from None


def parse(data: bytes, name: str = "<mesh.msh>") -> MeshData:
    """Parse Gmsh/VTK bytes (``name``'s extension picks the format)."""
    ext = os.path.splitext(name.rstrip("]"))[1].lower()
    if not data.strip():
        raise InputError("empty file", name)
    with tempfile.TemporaryDirectory(prefix="vcm-") as tmp:
        path = os.path.join(tmp, "frame" + ext)
        with open(path, "wb") as f:
            f.write(data)
        try:
            return read_file(path)
        except InputError as err:
            raise InputError(err.message, name) from None


def parse_positions(data: bytes, name: str, first: MeshData, first_name: str) -> np.ndarray:
    """Positions of a later frame, its cells compared with ``first``'s."""
    frame = parse(data, name)
    check_cells(frame.topology, name, first, first_name)
    return frame.positions


def _cells_for_meshio(topology: Topology) -> list[tuple[str, np.ndarray]]:
    kind = topology.kind
    if kind is CellKind.POLYGON:
        # meshio blocks are fixed-size: one block per run of equal-size faces keeps face order.
        out: list[tuple[str, np.ndarray]] = []
        names = {3: "triangle", 4: "quad"}
        offs = np.concatenate([[0], np.cumsum(topology.sizes)])
        sizes = topology.sizes
        i = 0
        while i < len(sizes):
            j = i
            while j < len(sizes) and sizes[j] == sizes[i]:
                j += 1
            k = int(sizes[i])
            block = topology.cells[offs[i]:offs[j]].reshape(-1, k)
            out.append((names.get(k, "polygon"), block))
            i = j
        return out
    name = {CellKind.TRIANGLE: "triangle", CellKind.QUAD: "quad", CellKind.TETRA: "tetra",
            CellKind.EDGE: "line"}[kind]
    return [(name, topology.cells)]


def make_encoder_for(ext: str) -> EncoderFactory:
    """An encoder factory for ``ext`` (``.vtu``, ``.vtk`` or ``.msh``)."""
    file_format = {".msh": "gmsh", ".vtu": "vtu", ".vtk": "vtk"}[ext]

    def make_encoder(topology: Topology) -> Encoder:
        if ext == ".msh" and topology.kind is CellKind.POLYGON and (topology.sizes > 4).any():
            raise InputError("Gmsh cannot store n-gons with more than 4 corners")
        cells = _cells_for_meshio(topology)

        def encode(positions: np.ndarray,
                   attributes: dict[str, np.ndarray] | None = None) -> bytes:
            meshio = _meshio()
            point_data = {k: np.asarray(v) for k, v in (attributes or {}).items()
                          if np.shape(v)[:1] == (topology.n_vertices,) and ext != ".msh"}
            mesh = meshio.Mesh(np.asarray(positions, np.float32), cells, point_data=point_data)
            with tempfile.TemporaryDirectory(prefix="vcm-") as tmp:
                path = os.path.join(tmp, "frame" + ext)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    meshio.write(path, mesh, file_format=file_format)
                with open(path, "rb") as f:
                    return f.read()

        return encode

    return make_encoder


for _ext, _name, _desc in ((".msh", "msh", "Gmsh mesh (meshio)"),
                           (".vtu", "vtu", "VTK XML unstructured grid (meshio)"),
                           (".vtk", "vtk", "VTK legacy (meshio)")):
    register(FrameFormat(
        name=_name,
        extensions=(_ext,),
        parse=parse,
        parse_positions=parse_positions,
        make_encoder=make_encoder_for(_ext),
        read_file=read_file,
        description=_desc,
    ))
