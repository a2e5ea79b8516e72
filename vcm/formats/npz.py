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
(bounded memory for any length) after one chunked pass that verifies its CRC-32; a
compressed member (``np.savez_compressed``) is loaded, up to :data:`MAX_INFLATED_BYTES`.
Each member's ``.npy`` header must declare exactly the member's size, and object arrays
(pickles) are refused.
The writer streams ``positions`` chunk by chunk into the zip member.
"""

from __future__ import annotations

import lzma
import os
import struct
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from vcm.errors import InputError
from vcm.formats.atomic import atomic_write
from vcm.formats.progress import bar as progress_bar
from vcm.formats.registry import CacheSource, SequenceFormat, check_file, register
from vcm.formats.safe_npy import NpyError, read_npy_header
from vcm.formats.sequence import MeshSequence
from vcm.formats.topology import CellKind, Topology

_LOCAL_HEADER = struct.Struct("<4s5H3I2H")


#: Most bytes a compressed member may inflate to: it is decompressed into memory, and a
#: deflated ``.npy`` of zeros shrinks a thousandfold, so a small file could otherwise ask
#: for any amount of memory. Stored (uncompressed) members are bounded by the file's size.
MAX_INFLATED_BYTES = 4 * 2**30

#: Bytes per read of the CRC pass over a memory-mapped member.
_CRC_CHUNK = 16 * 2**20


# What zipfile, zlib, lzma, bz2 and numpy's .npy header parser raise on a corrupt archive
# (an unknown compression method is NotImplementedError, an encryption flag RuntimeError).
_ERRORS = (zipfile.BadZipFile, OSError, ValueError, EOFError, zlib.error, lzma.LZMAError,
           NotImplementedError, RuntimeError, struct.error, OverflowError)


@dataclass(frozen=True)
class _Member:
    """One ``.npy`` member, its header checked against its size in the zip."""

    info: zipfile.ZipInfo
    shape: tuple[int, ...]
    dtype: np.dtype
    fortran: bool
    data_offset: int  # of the array data in the zip file (uncompressed members only)


def _data_start(raw: BinaryIO, info: zipfile.ZipInfo) -> int:
    """Offset of a member's (possibly compressed) bytes in the zip file."""
    raw.seek(info.header_offset)
    head = raw.read(_LOCAL_HEADER.size)
    if len(head) < _LOCAL_HEADER.size or head[:4] != b"PK\x03\x04":
        raise zipfile.BadZipFile(f"bad local header for {info.filename}")
    name_len, extra_len = _LOCAL_HEADER.unpack(head)[-2:]
    return info.header_offset + _LOCAL_HEADER.size + name_len + extra_len


def _member(zf: zipfile.ZipFile, raw: BinaryIO, key: str, path: str) -> _Member:
    """The header of member ``key + ".npy"``, refused (InputError naming the file and the
    member) unless it is a plain array whose declared size is exactly the member's size."""
    name = key + ".npy"
    info = zf.getinfo(name)

    def bad(why: str) -> InputError:
        return InputError(f"member {name}: {why}", path)

    with zf.open(info) as f:
        try:
            head = read_npy_header(f)  # the one checked .npy header reader (no pickles)
        except NpyError as err:
            raise bad(str(err)) from None
    shape, fortran, dtype, header_len = head.shape, head.fortran, head.dtype, head.header_bytes
    declared = header_len + head.data_bytes
    if declared != info.file_size:
        raise bad(f"header declares {list(shape)} {dtype} ({declared} bytes) but the member "
                  f"holds {info.file_size} bytes")
    offset = 0
    if info.compress_type == zipfile.ZIP_STORED:
        start = _data_start(raw, info)
        if info.compress_size != info.file_size or \
                start + info.compress_size > os.fstat(raw.fileno()).st_size:
            raise bad("extends past the end of the file (truncated?)")
        offset = start + header_len
    elif info.file_size > MAX_INFLATED_BYTES:
        raise bad(f"compressed member inflates to {info.file_size} bytes, more than the "
                  f"{MAX_INFLATED_BYTES} vcm decompresses into memory; store it uncompressed "
                  "(np.savez, not np.savez_compressed)")
    return _Member(info, tuple(shape), dtype, bool(fortran), offset)


def _verify(zf: zipfile.ZipFile, m: _Member) -> None:
    """Read the member through once in chunks, so zipfile checks its CRC-32 (a memory map
    of the bytes would bypass it); memory stays bounded by one chunk."""
    with zf.open(m.info) as f:
        while f.read(_CRC_CHUNK):
            pass


def _load_member(zf: zipfile.ZipFile, m: _Member) -> np.ndarray:
    with zf.open(m.info) as f:
        arr = np.lib.format.read_array(f, allow_pickle=False)
        f.read(1)  # at the end: zipfile checks the CRC-32 here if read_array stopped short
    return arr


def _positions(zf: zipfile.ZipFile, path: str, m: _Member) -> np.ndarray:
    """A read-only memmap of an uncompressed, C-ordered ``positions`` (after a CRC pass);
    otherwise the array loaded into memory."""
    if m.info.compress_type == zipfile.ZIP_STORED and not m.fortran and m.shape \
            and 0 not in m.shape:
        _verify(zf, m)
        return np.memmap(path, dtype=m.dtype, mode="r", offset=m.data_offset, shape=m.shape)
    return _load_member(zf, m)


Loader = Callable[[str], np.ndarray]


def _indices(cells: np.ndarray, key: str, path: str) -> np.ndarray:
    """``cells`` as int64, refused unless of an integer type: a float or a value past int32
    would otherwise be truncated or wrapped into range silently."""
    if cells.dtype.kind not in "iu":
        raise InputError(f"'{key}' must hold integers, got {cells.dtype}", path)
    cells = cells.astype(np.int64)
    if cells.size and (cells.min() < 0 or cells.max() > np.iinfo(np.int32).max):
        raise InputError(f"'{key}' has an index out of range ({int(cells.min())}.."
                         f"{int(cells.max())})", path)
    return cells


def _topology_from(load: Loader, keys: set[str], n: int, path: str) -> Topology | None:
    if "cells" in keys:
        kind = str(load("cell_kind")) if "cell_kind" in keys else None
        if kind is None:
            raise InputError("has 'cells' but no 'cell_kind'", path)
        try:
            kind_e = CellKind(kind)
        except ValueError:
            raise InputError(f"unknown cell_kind {kind[:40]!r}", path) from None
        sizes = _indices(load("sizes"), "sizes", path) if "sizes" in keys else None
        try:
            return Topology(n, kind_e, _indices(load("cells"), "cells", path), sizes)
        except ValueError as err:
            raise InputError(str(err), path) from None
    if "tets" in keys:
        return Topology(n, CellKind.TETRA, _indices(load("tets"), "tets", path))
    if "faces" in keys:
        faces = load("faces")
        kind_f = {3: CellKind.TRIANGLE, 4: CellKind.QUAD}.get(faces.shape[-1] if faces.ndim == 2
                                                               else 0)
        if kind_f is None:
            raise InputError(f"'faces' must be [F, 3] or [F, 4], got {list(faces.shape)}", path)
        return Topology(n, kind_f, _indices(faces, "faces", path))
    return None


def read(path: Path, topology: Topology | None = None) -> MeshSequence:
    """Read an NPZ sequence (see the module docstring for the keys).

    Every member's ``.npy`` header is checked against the member's size in the zip, and its
    CRC-32 is verified (for ``positions`` by one chunked pass before it is memory-mapped);
    object arrays (pickles) are refused. See docs/security.md.
    """
    p = os.fspath(path)
    check_file(p)
    if not zipfile.is_zipfile(p):
        raise InputError("not an NPZ file (not a zip archive)", p)
    try:
        with open(p, "rb") as raw, zipfile.ZipFile(raw) as zf:
            names = zf.namelist()
            if len(set(names)) != len(names):
                dup = next(n for n in names if names.count(n) > 1)
                raise InputError(f"member {dup} appears twice", p)
            keys = {n[:-4] for n in names if n.endswith(".npy")}
            if "positions" not in keys:
                raise InputError(f"no 'positions' array (keys: {', '.join(sorted(keys))})", p)

            def load(key: str) -> np.ndarray:
                return _load_member(zf, _member(zf, raw, key, p))

            pos = _positions(zf, p, _member(zf, raw, "positions", p))
            if pos.ndim == 2:
                pos = pos[None]
            if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] == 0:
                raise InputError(f"'positions' must be [T, V, 3], got {list(pos.shape)}", p)
            if pos.dtype.kind != "f":
                raise InputError(f"'positions' must be floating point, got {pos.dtype}", p)
            n_frames, n = int(pos.shape[0]), int(pos.shape[1])
            try:
                topo = _topology_from(load, keys, n, p)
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
                r = load("frame_rate")
                if r.shape != () or r.dtype.kind not in "iuf":
                    raise InputError(f"'frame_rate' must be one number, got {r.dtype} "
                                     f"{list(r.shape)}", p)
                rate = float(r) if np.isfinite(r) and r > 0 else None
            attrs: dict[str, np.ndarray] = {}
            for k in sorted(keys):
                if not k.startswith("attr_"):
                    continue
                a = load(k)
                if a.ndim == 2:
                    a = a[None]
                if a.ndim != 3 or a.shape[1] != n or a.shape[0] not in (1, n_frames):
                    raise InputError(f"'{k}' must be [T, V, k] or [1, V, k], got "
                                     f"{list(a.shape)}", p)
                # Constant attributes are stored once; broadcasting costs no memory.
                attrs[k[5:]] = np.broadcast_to(a, (n_frames,) + a.shape[1:])
    except _ERRORS as err:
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
    path = Path(path)
    topo = seq.topology
    t, v = seq.n_frames, seq.n_vertices
    with atomic_write(path) as raw, zipfile.ZipFile(raw, "w", zipfile.ZIP_STORED,
                                                    allowZip64=True) as zf:
        with zf.open("positions.npy", "w", force_zip64=True) as f, \
                progress_bar(t, "frame", path.name, progress) as bar:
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
