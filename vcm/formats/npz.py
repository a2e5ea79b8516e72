"""NumPy ``.npz``: a whole sequence in one file.

Keys written (and read):

==============  =========================================================================
``positions``   float32 ``[T, V, 3]``
``cells``       int32: ``[C, k]`` for fixed-size kinds, flat indices for ``polygon``
``cell_kind``   0-d str: ``triangle``, ``quad``, ``polygon``, ``tetra`` or ``edge``
``sizes``       int32 ``[C]`` corners per face (``polygon`` only)
``frame_rate``  0-d float64, frames per second (absent when unknown)
``attr_<name>`` per-vertex attribute ``[T, V, k]``, or ``[1, V, k]`` when constant over frames
==============  =========================================================================

Also read: ``positions`` with ``faces`` (``[F, 3]`` triangles or ``[F, 4]`` quads) or
``tets`` (``[C, 4]``), as in the Warp simulation caches; ``positions`` ``[V, 3]`` is one frame.

Members are stored uncompressed, so ``positions`` is memory-mapped straight out of the zip
(bounded memory for any length); a compressed member (``np.savez_compressed``) is loaded.
The writer streams ``positions`` chunk by chunk into the zip member.
"""

from __future__ import annotations

import os
import struct
import zipfile
from pathlib import Path

import numpy as np

from vcm.errors import InputError
from vcm.formats.atomic import atomic_write
from vcm.formats.registry import CacheSource, SequenceFormat, check_file, register
from vcm.formats.sequence import MeshSequence
from vcm.formats.topology import CellKind, Topology

_LOCAL_HEADER = struct.Struct("<4s5H3I2H")


def _memmap_member(path: str, zf: zipfile.ZipFile, member: str) -> np.ndarray | None:
    """A read-only memmap of an uncompressed ``.npy`` member, or ``None`` when it cannot be
    mapped (compressed, object dtype, Fortran order)."""
    info = zf.getinfo(member)
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        head = f.read(_LOCAL_HEADER.size)
        if len(head) < _LOCAL_HEADER.size or head[:4] != b"PK\x03\x04":
            return None
        name_len, extra_len = _LOCAL_HEADER.unpack(head)[-2:]
        f.seek(info.header_offset + _LOCAL_HEADER.size + name_len + extra_len)
        try:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        except ValueError:
            return None
        offset = f.tell()
    if fortran or dtype.hasobject or not shape or 0 in shape:
        return None
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape)


def _load(zf: zipfile.ZipFile, key: str) -> np.ndarray:
    with zf.open(key + ".npy") as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def _topology_from(zf: zipfile.ZipFile, keys: set[str], n: int, path: str) -> Topology | None:
    if "cells" in keys:
        kind = str(_load(zf, "cell_kind")) if "cell_kind" in keys else None
        if kind is None:
            raise InputError("has 'cells' but no 'cell_kind'", path)
        try:
            kind_e = CellKind(kind)
        except ValueError:
            raise InputError(f"unknown cell_kind {kind!r}", path) from None
        sizes = _load(zf, "sizes") if "sizes" in keys else None
        try:
            return Topology(n, kind_e, _load(zf, "cells"), sizes)
        except ValueError as err:
            raise InputError(str(err), path) from None
    if "tets" in keys:
        return Topology(n, CellKind.TETRA, _load(zf, "tets"))
    if "faces" in keys:
        faces = _load(zf, "faces")
        kind_f = {3: CellKind.TRIANGLE, 4: CellKind.QUAD}.get(faces.shape[-1] if faces.ndim == 2
                                                               else 0)
        if kind_f is None:
            raise InputError(f"'faces' must be [F, 3] or [F, 4], got {list(faces.shape)}", path)
        return Topology(n, kind_f, faces)
    return None


def read(path: Path, topology: Topology | None = None) -> MeshSequence:
    """Read an NPZ sequence (see the module docstring for the keys)."""
    p = os.fspath(path)
    check_file(p)
    if not zipfile.is_zipfile(p):
        raise InputError("not an NPZ file (not a zip archive)", p)
    try:
        with zipfile.ZipFile(p) as zf:
            keys = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
            if "positions" not in keys:
                raise InputError(f"no 'positions' array (keys: {', '.join(sorted(keys))})", p)
            pos = _memmap_member(p, zf, "positions.npy")
            if pos is None:
                pos = _load(zf, "positions")
            if pos.ndim == 2:
                pos = pos[None]
            if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] == 0:
                raise InputError(f"'positions' must be [T, V, 3], got {list(pos.shape)}", p)
            if pos.dtype.kind != "f":
                raise InputError(f"'positions' must be floating point, got {pos.dtype}", p)
            n_frames, n = int(pos.shape[0]), int(pos.shape[1])
            try:
                topo = _topology_from(zf, keys, n, p)
            except InputError as err:
                raise InputError(err.message, p) from None
            if topo is None:
                if topology is None:
                    raise InputError("no cells (keys cells/faces/tets); pass --topology FILE "
                                     "with the mesh's faces", p)
                topo = topology
            elif topology is not None and not topology.same_as(topo):
                raise InputError("its cells differ from the --topology file's", p)
            rate = None
            if "frame_rate" in keys:
                r = float(_load(zf, "frame_rate"))
                rate = r if np.isfinite(r) and r > 0 else None
            attrs: dict[str, np.ndarray] = {}
            for k in sorted(keys):
                if not k.startswith("attr_"):
                    continue
                a = _load(zf, k)
                if a.ndim == 2:
                    a = a[None]
                if a.ndim != 3 or a.shape[1] != n or a.shape[0] not in (1, n_frames):
                    raise InputError(f"'{k}' must be [T, V, k] or [1, V, k], got "
                                     f"{list(a.shape)}", p)
                # Constant attributes are stored once; broadcasting costs no memory.
                attrs[k[5:]] = np.broadcast_to(a, (n_frames,) + a.shape[1:])
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(f"cannot read NPZ: {why}", p) from None
    if topo.n_vertices != n:
        raise InputError(f"positions have {n} vertices but the topology has "
                         f"{topo.n_vertices}", p)
    return MeshSequence(topo, CacheSource(pos, p), frame_rate=rate, attributes=attrs, name=p)


def _write_array(zf: zipfile.ZipFile, key: str, arr: np.ndarray) -> None:
    with zf.open(key + ".npy", "w", force_zip64=True) as f:
        np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)


def write(seq: MeshSequence, path: Path, progress: bool = False) -> list[Path]:
    """Write ``seq`` as NPZ, streaming positions by chunks (atomic)."""
    from tqdm import tqdm

    path = Path(path)
    topo = seq.topology
    t, v = seq.n_frames, seq.n_vertices
    with atomic_write(path) as raw, zipfile.ZipFile(raw, "w", zipfile.ZIP_STORED,
                                                    allowZip64=True) as zf:
        with zf.open("positions.npy", "w", force_zip64=True) as f, \
                tqdm(total=t, unit="frame", desc=path.name, disable=not progress) as bar:
            np.lib.format.write_array_header_1_0(
                f, {"descr": "<f4", "fortran_order": False, "shape": (t, v, 3)})
            for _, block in seq.chunks():
                f.write(np.ascontiguousarray(block, "<f4").tobytes())
                bar.update(len(block))
        _write_array(zf, "cells", topo.cells.astype(np.int32))
        _write_array(zf, "cell_kind", np.array(topo.kind.value))
        if topo.sizes is not None:
            _write_array(zf, "sizes", topo.sizes.astype(np.int32))
        if seq.frame_rate is not None:
            _write_array(zf, "frame_rate", np.array(float(seq.frame_rate)))
        for name, a in seq.attributes.items():
            a = np.asarray(a)
            # A broadcast (stride-0) attribute is constant over frames: store one frame.
            if a.ndim == 3 and a.shape[0] > 1 and a.strides[0] == 0:
                a = a[:1]
            _write_array(zf, "attr_" + name, np.ascontiguousarray(a))
    return [path]


FORMAT = SequenceFormat(
    name="npz",
    extensions=(".npz",),
    read=read,
    write=write,
    description="NumPy archive: positions [T,V,3] + cells (also Warp caches: faces/tets)",
)
register(FORMAT)
