"""The topology section of a ``.vcm`` stream: the mesh's cells, so a stream decodes alone.

Four codings, the writer keeps the smallest of those it tries:

* **adaptive coding** (vcm.codec.connectivity_adaptive, compiled in vcm.codec.kernels._cconnect):
  cells in file order, each corner one of a few candidates the mesh coded so far suggests (an
  open edge to close, a vertex of the previous cells) or an escape, through an adaptive binary
  range coder; the default, and the only one tried at size unless it does badly. Method 5 (what
  vcm writes) is method 4 with each candidate bit also in the context of the candidate's
  liveness and age (cells since its latest corner); method 4 (vcm 0.5.0) codes an escape as a
  step through the unseen or the live vertices, method 3 (vcm 0.4.0) as an index difference;
  all three decode;
* **reference coding** (vcm.codec.connectivity): cells in file order, each corner a shared
  facet of an earlier cell, a back reference or a new vertex; keeps cell order, corner
  rotation and vertex indices exactly;
* **xz** of the raw int32 cells, the fallback that keeps the section at most about what a
  general-purpose compressor makes of the cells (meshes whose cells are in random order);
* the **version-2 corner-delta coding** (first corner as the difference from the previous
  cell's first corner, the others relative to it), which version-2 readers also decode.

The first payload byte tells them apart: a cell kind code (1-5) starts the version-2 layout,
``0x80 | kind code`` the newer ones, whose next byte names the method. The reader validates
every count before allocating, rebuilds the :class:`~vcm.formats.Topology` and checks its
hash against the stream header's, so a damaged section can never yield a wrong mesh. Byte
layout: docs/format.md, "Topology section", and docs/format-topology.md.
"""

from __future__ import annotations

import lzma
import os
import struct

import numpy as np

from vcm.codec import connectivity_adaptive
from vcm.codec.connectivity import decode_connectivity, encode_connectivity
from vcm.codec.entropy import ByteReader, decode_ints, encode_ints
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology

try:
    from vcm.codec.kernels import _cconnect
except ImportError:  # no compiler when vcm was installed: the pure-Python reference codes it
    _cconnect = None

#: Most cell corners a section may declare (checked before decoding; docs/security.md).
MAX_INDICES = 1 << 27
#: Most corners of a reference-coded section: its decoder holds about 110 bytes per corner
#: (1.8 GB at this cap); larger meshes are written with xz or the version-2 coding.
MAX_REFERENCE_INDICES = 1 << 24
#: Corner contexts of the version-2 coding: positions 0..6, then one for the rest (polygons).
_N_CTX = 8
#: High bit of the first payload byte: a coding newer than version 2's; a method byte follows.
NEW_LAYOUT = 0x80
METHOD_REFERENCE, METHOD_XZ, METHOD_ADAPTIVE, METHOD_ADAPTIVE_RANK, METHOD_ADAPTIVE_AGE = 1, 2, 3, 4, 5
_ADAPTIVE_METHODS = (METHOD_ADAPTIVE, METHOD_ADAPTIVE_RANK, METHOD_ADAPTIVE_AGE)
#: The adaptive method the writer uses (methods 3 and 4 are read, and written on request).
_ADAPTIVE_WRITTEN = METHOD_ADAPTIVE_AGE
#: Most corners of an adaptive-coded section; its V may exceed N by at most
#: MAX_ADAPTIVE_SPARE_VERTICES (its decoder holds 4 bytes per corner and 48 per vertex, so its
#: memory is O(N): under 1 GB at the cap).
MAX_ADAPTIVE_INDICES = 1 << 24
MAX_ADAPTIVE_SPARE_VERTICES = 1 << 16
#: The other codings are tried where they can win: version 2 and xz on small meshes
#: (at most _SMALL corners) and xz where the adaptive coding takes over _XZ_BITS bits per corner;
#: the reference coding (numpy, 5-10x slower) where the adaptive one takes under
#: _REFERENCE_BITS[kind] bits per corner (cells listed as a clean traversal: its copy symbols
#: code a repeating pattern in almost nothing) and the mesh has at most _REFERENCE_LIMIT corners.
_SMALL = 1 << 12
#: Meshes of at most this many corners are not adaptive-coded: the section is a few hundred
#: bytes whatever the coding, and these small streams stay byte-identical to vcm 0.3.0's.
_ADAPTIVE_MIN = 256
_XZ_BITS = 16.0
#: Method 5's extra candidate contexts (10x method 4's) take a few thousand corners to learn:
#: up to this many corners the writer also tries method 4 and keeps the smaller.
_BOTH_ADAPTIVE = 1 << 15
_REFERENCE_BITS = {CellKind.TETRA: 4.0}
_REFERENCE_BITS_DEFAULT = 1.0
_REFERENCE_LIMIT = 1 << 22
#: The xz fallback is tried in full up to this many corners; above it, on a prefix of
#: _XZ_SAMPLE corners first (xz runs at a few MB/s).
_XZ_FULL_LIMIT = 3 << 20
_XZ_SAMPLE = 1 << 18
#: Most memory the xz decoder may use (the writer's preset 6 needs about 9 MiB).
_XZ_MEMLIMIT = 1 << 26


def _corner_positions(topology: Topology) -> np.ndarray:
    if topology.sizes is None:
        k = topology.cells.shape[1]
        return np.tile(np.arange(k), topology.n_cells)
    starts = np.repeat(np.cumsum(topology.sizes) - topology.sizes, topology.sizes)
    return np.arange(topology.cells.size) - starts


def _symbols(flat: np.ndarray, pos: np.ndarray) -> np.ndarray:
    flat = flat.astype(np.int64)
    first_idx = np.flatnonzero(pos == 0)
    first = flat[first_idx]
    owner = np.cumsum(pos == 0) - 1
    s = flat - first[owner]
    s[first_idx] = np.diff(first, prepend=0)
    return s


def _counts(topology: Topology) -> bytes:
    return struct.pack("<III", topology.n_vertices, topology.n_cells, topology.cells.size)


def _sizes_block(topology: Topology) -> bytes:
    return b"" if topology.sizes is None else encode_ints(topology.sizes.astype(np.int64))


def encode_topology_v2(topology: Topology) -> bytes:
    """The version-2 corner-delta payload (what vcm 0.2 writes and reads)."""
    flat = topology.cells.reshape(-1)
    parts = [bytes([topology.kind.code]), _counts(topology), _sizes_block(topology)]
    if flat.size:
        pos = _corner_positions(topology)
        parts.append(encode_ints(_symbols(flat, pos), np.minimum(pos, _N_CTX - 1), _N_CTX))
    return b"".join(parts)


def _xz(raw: bytes) -> bytes:
    return lzma.compress(raw, format=lzma.FORMAT_XZ, check=lzma.CHECK_NONE, preset=6)


def compiled() -> bool:
    """Whether the adaptive coding runs compiled (``_cconnect`` built, ``VCM_KERNELS`` not
    ``python``); both paths give the same bytes."""
    return _cconnect is not None and os.environ.get("VCM_KERNELS", "").lower() != "python"


def _starts(topology: Topology) -> np.ndarray | None:
    if topology.sizes is None:
        return None
    return np.concatenate([[0], np.cumsum(topology.sizes, dtype=np.int64)])


def encode_adaptive(topology: Topology, method: int | None = None) -> bytes:
    """The adaptive coding's range-coded body, ``method`` 3, 4 or 5 (default: what the writer
    uses; compiled or the reference: same bytes)."""
    method = _ADAPTIVE_WRITTEN if method is None else method
    flat = np.ascontiguousarray(topology.cells.reshape(-1), np.int32)
    tetra = topology.kind is CellKind.TETRA
    starts = _starts(topology)
    if compiled():
        k = topology.cells.shape[1] if starts is None else 0
        return _cconnect.encode(flat, topology.n_vertices, k, starts, tetra, method)
    if starts is None:
        starts = np.arange(topology.n_cells + 1, dtype=np.int64) * topology.cells.shape[1]
    return connectivity_adaptive.encode(flat, starts, topology.n_vertices, tetra, method)


def _adaptive_fits(topology: Topology, every: bool) -> bool:
    n = topology.cells.size
    small = n <= _ADAPTIVE_MIN and not every
    spare = topology.n_vertices - n
    return not small and 0 < n <= MAX_ADAPTIVE_INDICES and spare <= MAX_ADAPTIVE_SPARE_VERTICES


def encode_topology_methods(topology: Topology, every: bool = False) -> dict[str, bytes]:
    """Candidate payloads by name (``adaptive``, ``reference``, ``xz``, ``v2``): those that can
    win (module constants above), or with ``every`` all that apply, then also ``adaptive3`` and
    ``adaptive4`` (methods 3 and 4, which vcm 0.4.0 and 0.5.0 wrote) beside ``adaptive`` (what
    the writer uses, method 5)."""
    head = bytes([NEW_LAYOUT | topology.kind.code])
    counts = _counts(topology) + _sizes_block(topology)
    n = topology.cells.size
    if n == 0:
        return {"v2": encode_topology_v2(topology)}
    out = {}
    bits = 32.0  # per corner, of the adaptive coding
    if _adaptive_fits(topology, every):
        method = _ADAPTIVE_WRITTEN
        out["adaptive"] = head + bytes([method]) + counts + encode_adaptive(topology, method)
        bits = 8 * len(out["adaptive"]) / n
        small = method == METHOD_ADAPTIVE_AGE and n <= _BOTH_ADAPTIVE
        for older in (METHOD_ADAPTIVE, METHOD_ADAPTIVE_RANK):
            if older != method and (every or (small and older == METHOD_ADAPTIVE_RANK)):
                out[f"adaptive{older}"] = head + bytes([older]) + counts + encode_adaptive(topology, older)
    limit = _REFERENCE_BITS.get(topology.kind, _REFERENCE_BITS_DEFAULT)
    if n <= MAX_REFERENCE_INDICES and (every or (bits < limit and n <= _REFERENCE_LIMIT) or not out):
        out["reference"] = head + bytes([METHOD_REFERENCE]) + counts + encode_connectivity(topology)
    if every or n <= _SMALL:
        out["v2"] = encode_topology_v2(topology)
    if every or n <= _SMALL or bits > _XZ_BITS:
        raw = topology.cells.astype("<i4").tobytes()
        best = min(len(v) for v in out.values()) if out else len(raw)
        if not every and len(raw) > 4 * _XZ_FULL_LIMIT:
            sample = len(_xz(raw[: 4 * _XZ_SAMPLE])) * (len(raw) / (4 * _XZ_SAMPLE))
            if sample > 1.1 * best:
                return out
        out["xz"] = head + bytes([METHOD_XZ]) + counts + _xz(raw)
    if not out:
        out["v2"] = encode_topology_v2(topology)
    return out


def encode_topology(topology: Topology) -> bytes:
    """The section payload for ``topology``: the smallest of the codings."""
    return min(encode_topology_methods(topology).values(), key=len)


def _check_counts(r: ByteReader, kind: CellKind, n_vertices: int, what: str):
    nv, n_cells, n_idx = r.unpack("III")
    if nv != n_vertices or n_idx > MAX_INDICES or n_cells > n_idx:
        raise StreamError(f"{what}: topology section disagrees with the header (corrupt)")
    sizes = None
    if kind is CellKind.POLYGON:
        sizes = decode_ints(r, n_cells)
        if sizes.size and (sizes.min() < 3 or int(sizes.sum()) != n_idx):
            raise StreamError(f"{what}: topology section has invalid polygon sizes (corrupt)")
    elif n_cells * kind.corners != n_idx:
        raise StreamError(f"{what}: topology section cell count does not match (corrupt)")
    return nv, n_cells, n_idx, sizes


def _kind(code: int, what: str) -> CellKind:
    try:
        return CellKind.from_code(code)
    except ValueError:
        raise StreamError(f"{what}: topology section has an unknown cell kind {code}") from None


def _decode_v2(r: ByteReader, kind: CellKind, n_cells: int, n_idx: int, sizes) -> np.ndarray:
    if not n_idx:
        return np.zeros(0, np.int64)
    if sizes is None:
        pos = np.tile(np.arange(kind.corners), n_cells)
    else:
        pos = np.arange(n_idx) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    s = decode_ints(r, n_idx, np.minimum(pos, _N_CTX - 1), _N_CTX)
    first_idx = np.flatnonzero(pos == 0)
    first = np.cumsum(s[first_idx])
    owner = np.cumsum(pos == 0) - 1
    flat = s + first[owner]
    flat[first_idx] = first
    return flat


def _decode_xz(r: ByteReader, n_idx: int, what: str) -> np.ndarray:
    data = bytes(r.take(r.remaining()))
    d = lzma.LZMADecompressor(format=lzma.FORMAT_XZ, memlimit=_XZ_MEMLIMIT)
    try:
        raw = d.decompress(data, max_length=4 * n_idx)  # corrupt data cannot expand past n_idx
    except lzma.LZMAError as e:
        raise StreamError(f"{what}: topology section has corrupt xz data ({e})") from None
    if len(raw) != 4 * n_idx or not d.eof or d.unused_data:
        raise StreamError(f"{what}: topology section's xz data has the wrong length (corrupt)")
    return np.frombuffer(raw, "<i4").astype(np.int64)


def _decode_adaptive(r: ByteReader, kind: CellKind, nv: int, n_idx: int, sizes, what: str,
                     method: int) -> np.ndarray:
    if n_idx > MAX_ADAPTIVE_INDICES or nv > n_idx + MAX_ADAPTIVE_SPARE_VERTICES:
        raise StreamError(f"{what}: topology section has too many corners for its coding (corrupt)")
    data = bytes(r.take(r.remaining()))
    tetra = kind is CellKind.TETRA
    starts = None if sizes is None else np.concatenate([[0], np.cumsum(sizes.astype(np.int64))])
    try:
        if compiled():
            flat = np.empty(n_idx, np.int32)
            _cconnect.decode(data, flat, nv, 0 if starts is not None else kind.corners, starts, tetra, method)
            return flat
        if starts is None:
            starts = np.arange(n_idx // kind.corners + 1, dtype=np.int64) * kind.corners
        return connectivity_adaptive.decode(data, starts, nv, tetra, method)
    except ValueError as e:
        raise StreamError(f"{what}: topology section is corrupt ({e})") from None


def decode_topology(payload: bytes, n_vertices: int, expected_hash: bytes, what: str) -> Topology:
    """Rebuild the topology from a section payload; raises :class:`StreamError` if damaged."""
    r = ByteReader(payload, what=f"{what}: topology section")
    tag = r.u8()
    method = 0
    if tag & NEW_LAYOUT:
        kind = _kind(tag & ~NEW_LAYOUT, what)
        method = r.u8()
        if method not in (METHOD_REFERENCE, METHOD_XZ, *_ADAPTIVE_METHODS):
            raise StreamError(f"{what}: topology section has an unknown coding method {method}")
    else:
        kind = _kind(tag, what)
    nv, n_cells, n_idx, sizes = _check_counts(r, kind, n_vertices, what)
    if method == 0:
        flat = _decode_v2(r, kind, n_cells, n_idx, sizes)
    elif not n_idx:
        raise StreamError(f"{what}: topology section codes no cells with a method (corrupt)")
    elif method == METHOD_REFERENCE:
        if n_idx > MAX_REFERENCE_INDICES:
            raise StreamError(f"{what}: topology section has too many corners for its coding (corrupt)")
        flat = decode_connectivity(r, kind, n_cells, n_idx, sizes, f"{what}: topology section")
    elif method in _ADAPTIVE_METHODS:
        flat = _decode_adaptive(r, kind, nv, n_idx, sizes, what, method)
    else:
        flat = _decode_xz(r, n_idx, what)
    if r.remaining():
        raise StreamError(f"{what}: topology section has trailing bytes (corrupt)")
    if flat.size and (flat.min() < 0 or flat.max() >= nv):
        raise StreamError(f"{what}: topology section has out-of-range vertex indices (corrupt)")
    topo = Topology(nv, kind, flat.astype(np.int32), None if sizes is None else sizes.astype(np.int32))
    if topo.hash_bytes() != expected_hash:
        raise StreamError(f"{what}: topology section does not match the stream's topology hash")
    return topo
