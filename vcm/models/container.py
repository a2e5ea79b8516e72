"""The ``.vcmm`` container: named, checksummed sections behind one header (the layout every
model bundle kind shares; docs/format-bundle.md is the normative description).

Byte layout (all little-endian)::

    0   4  magic b"VCMM"
    4   2  u16 format version (FORMAT_VERSION)
    6   2  u16 flags (bit 0: decoder only, bit 1: float16 weights, bit 2: compact)
    8   4  u32 section count n
    12  4  u32 CRC32 of bytes 0..11 followed by the section table
    16  72*n section table: name (24 bytes ASCII, NUL padded), u64 offset, u64 length,
           32-byte SHA-256 of the section bytes
    ... section bytes, each starting on an 8-byte boundary
"""

from __future__ import annotations

import hashlib
import lzma
import os
import struct
import zlib
from collections.abc import Mapping, Sequence

import numpy as np

from vcm.errors import InputError, StreamError

MAGIC = b"VCMM"
#: The newest container version this reader knows. Version 2 (docs/format-bundle.md §4) has the
#: layout of version 1; it marks kinds a version-1 reader must refuse (piecewise-rigid models).
#: Writers of the older kinds still write 1, so their bytes and model hashes are unchanged.
FORMAT_VERSION = 2
FLAG_DECODER_ONLY = 1
FLAG_FLOAT16 = 2
#: Weights stored as 8- or 12-bit integers with per-tensor scales (``Cast`` + ``Mul`` in the
#: graph), and the ``encoder``/``decoder`` sections zlib-compressed (``ModelBundle.compact``).
FLAG_COMPACT = 4
#: Sections in the packed codings of docs/format-bundle.md §5 (raw LZMA2 instead of zlib;
#: cells, grid-rounded coordinates and basis integers transformed first). A reader without it
#: refuses the bundle (unknown flag), as it must.
FLAG_PACKED = 8
_HEAD = struct.Struct("<4sHHII")
_ENTRY = struct.Struct("<24sQQ32s")
_ALIGN = 8

#: Flag bits this reader knows; a bundle with any other bit set is refused.
KNOWN_FLAGS = FLAG_DECODER_ONLY | FLAG_FLOAT16 | FLAG_COMPACT | FLAG_PACKED
#: A compact bundle's compressed sections may inflate to at most this many times their size.
MAX_INFLATE_RATIO = 64
#: Sections a compact bundle stores zlib-compressed.
COMPRESSED_SECTIONS = ("encoder", "decoder", "template", "cells", "sizes", "latent_vertices")

#: Largest ``.vcmm`` file read (the whole file is read into memory).
MAX_BUNDLE_BYTES = 4 << 30
#: Largest ``meta`` JSON section (parsed JSON takes several times its text in memory).
MAX_META_BYTES = 16 << 20

#: Sections every autoencoder bundle has; the others are optional.
REQUIRED = ("meta", "decoder", "template", "cells")


def pack_sections(sections: Mapping[str, bytes], flags: int = 0, version: int = 1) -> bytes:
    """Serialise named sections into the container layout (order preserved), as container
    format ``version`` (1 unless the kind needs a newer reader)."""
    if not 1 <= version <= FORMAT_VERSION:
        raise ValueError(f"container version {version} is not one this writer knows")
    names = list(sections)
    table_end = _HEAD.size + _ENTRY.size * len(names)
    offset = -(-table_end // _ALIGN) * _ALIGN
    entries, chunks = [], []
    for name in names:
        raw = name.encode("ascii")
        if not raw or len(raw) > 24:
            raise ValueError(f"section name {name!r} must be 1..24 ASCII bytes")
        data = bytes(sections[name])
        entries.append(_ENTRY.pack(raw, offset, len(data), hashlib.sha256(data).digest()))
        pad = -len(data) % _ALIGN
        chunks.append(data + b"\0" * pad)
        offset += len(data) + pad
    table = b"".join(entries)
    head = struct.pack("<4sHHI", MAGIC, version, flags, len(names))
    crc = zlib.crc32(head + table)
    out = head + struct.pack("<I", crc) + table
    out += b"\0" * (-len(out) % _ALIGN)
    return out + b"".join(chunks)


def unpack_sections(data: bytes, path: str | os.PathLike[str] | None = None,
                    required: Sequence[str] = REQUIRED) -> tuple[int, int, dict[str, bytes]]:
    """Parse and verify a container: ``(version, flags, {name: bytes})``.

    Raises:
        StreamError: bad magic, a format version newer than this reader, a damaged header or
            section (checksum), a truncated file.
    """
    where = "<bytes>" if path is None else path
    if len(data) < _HEAD.size:
        raise StreamError("not a vcm model bundle (file too short)", where)
    magic, version, flags, n, crc = _HEAD.unpack_from(data, 0)
    if magic != MAGIC:
        raise StreamError(f"not a vcm model bundle (magic {magic!r}, expected {MAGIC!r})", where)
    if version > FORMAT_VERSION:
        raise StreamError(f"model bundle format version {version} is newer than this vcm "
                          f"supports ({FORMAT_VERSION}); upgrade vcm", where)
    if version < 1:
        raise StreamError(f"invalid model bundle format version {version}", where)
    table_end = _HEAD.size + _ENTRY.size * n
    if len(data) < table_end:
        raise StreamError("model bundle is truncated (section table)", where)
    if zlib.crc32(data[:12] + data[_HEAD.size:table_end]) != crc:
        raise StreamError("model bundle header is damaged (CRC mismatch)", where)
    if flags & ~KNOWN_FLAGS:
        raise StreamError(f"model bundle has unknown flags 0x{flags:04x}", where)
    sections: dict[str, bytes] = {}
    for i in range(n):
        raw, off, length, digest = _ENTRY.unpack_from(data, _HEAD.size + i * _ENTRY.size)
        name = raw.rstrip(b"\0").decode("ascii", "replace")
        if off + length > len(data):
            raise StreamError(f"model bundle is truncated (section {name!r})", where)
        body = data[off:off + length]
        if hashlib.sha256(body).digest() != digest:
            raise StreamError(f"model bundle section {name!r} is damaged (SHA-256 mismatch)",
                              where)
        if name in sections:
            raise StreamError(f"model bundle has a duplicate section {name!r}", where)
        sections[name] = body
    missing = [s for s in required if s not in sections]
    if missing:
        raise StreamError(f"model bundle lacks section(s) {', '.join(missing)}", where)
    return version, flags, sections


def inflate(blob: bytes, what: str, where: str) -> bytes:
    """A compact bundle's zlib section, inflated to at most ``MAX_INFLATE_RATIO`` times its size."""
    cap = min(MAX_BUNDLE_BYTES, MAX_INFLATE_RATIO * max(len(blob), 1))
    try:
        d = zlib.decompressobj()
        out = d.decompress(blob, cap)
    except zlib.error as e:
        raise StreamError(f"compact model bundle section {what!r} is corrupt ({e})", where) from None
    if d.unconsumed_tail or not d.eof:
        raise StreamError(f"compact model bundle section {what!r} inflates past the cap or is "
                          "truncated", where)
    return out


def read_bundle_file(path: str | os.PathLike[str]) -> bytes:
    """A ``.vcmm`` file's bytes, refusing files over :data:`MAX_BUNDLE_BYTES` (``InputError``)."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > MAX_BUNDLE_BYTES:
                raise InputError(f"model bundle of {size} bytes exceeds the "
                                 f"{MAX_BUNDLE_BYTES}-byte cap", path)
            # read(n) would reserve n bytes up front: read what the file holds.
            data = f.read()
            if len(data) > MAX_BUNDLE_BYTES:
                raise InputError("model bundle grew past the "
                                 f"{MAX_BUNDLE_BYTES}-byte cap while being read", path)
    except OSError as exc:
        raise InputError(f"cannot read model bundle ({exc.strerror})", path) from exc
    return data


# ---------------------------------------------------------------------------- packed sections
# docs/format-bundle.md §5. Every packed array is a raw LZMA2 stream (the filter chain below,
# no header: nothing in the file chooses the decoder's memory) of the byte planes of zigzag
# integers: plane 0 holds the low byte of every value, plane 1 the next, and so on. A reader
# knows the value count from sections it has already checked, so it inflates to exactly that
# many bytes and refuses anything else.

#: The LZMA2 dictionary of every packed stream (the decoder allocates about this much).
LZMA_DICT_BYTES = 1 << 23
_LZMA_FILTERS = [{"id": lzma.FILTER_LZMA2, "dict_size": LZMA_DICT_BYTES}]
_LZMA_WRITE = [{"id": lzma.FILTER_LZMA2, "preset": 9 | lzma.PRESET_EXTREME, "dict_size": LZMA_DICT_BYTES}]
#: LZMA2's largest inflation ratio is about 6,900:1 (long runs of one byte): a size beyond
#: this many times the stream's length (plus a little) cannot be genuine and is refused first.
MAX_LZMA_RATIO = 16384
#: Basis layouts of a packed basis (``pack_basis``): the values as they are, each row's
#: differences along the vertex order, axis by axis (modulo 2^16: exact for int16), or (since
#: 2026-12-25, session 10) each vertex predicted from its mesh neighbours one breadth-first
#: level nearer the roots (:class:`MeshOrder`; a reader before it refuses layout 2).
BASIS_PLAIN, BASIS_DELTA, BASIS_MESH = 0, 1, 2


def lzma_pack(data: bytes) -> bytes:
    """``data`` as a raw LZMA2 stream (the packed sections' coder)."""
    return lzma.compress(bytes(data), format=lzma.FORMAT_RAW, filters=_LZMA_WRITE)


def lzma_unpack(blob: bytes, size: int | None, what: str, where: str, cap: int | None = None) -> bytes:
    """A raw LZMA2 stream inflated to exactly ``size`` bytes, or (``size`` None) to at most
    ``cap`` bytes; a size the stream's length cannot reach is refused before inflating.

    Raises:
        StreamError: corrupt, truncated, or not of the size expected.
    """
    limit = MAX_LZMA_RATIO * len(blob) + 4096
    if size is not None and not 0 <= size <= limit:
        raise StreamError(f"packed model bundle section {what!r} is too short for {size} bytes", where)
    most = size if size is not None else min(limit, MAX_BUNDLE_BYTES if cap is None else cap)
    try:
        d = lzma.LZMADecompressor(format=lzma.FORMAT_RAW, filters=_LZMA_FILTERS)
        out = d.decompress(bytes(blob), most + 1)
    except lzma.LZMAError as e:
        raise StreamError(f"packed model bundle section {what!r} is corrupt ({e})", where) from None
    if not d.eof or len(out) > most or (size is not None and len(out) != size):
        raise StreamError(f"packed model bundle section {what!r} does not inflate to "
                          f"{'the size expected' if size is None else size} bytes", where)
    return out


def _zigzag(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, np.int64)
    return (v << 1) ^ (v >> 63)


def _unzigzag(u: np.ndarray) -> np.ndarray:
    u = np.asarray(u, np.int64)
    return (u >> 1) ^ -(u & 1)


def pack_ints(values: np.ndarray, width: int) -> bytes:
    """Integers (any shape, flattened in C order; zigzag fits ``width`` bytes) as byte planes,
    raw LZMA2."""
    u = _zigzag(np.asarray(values).reshape(-1)).astype(np.uint64)
    if u.size and int(u.max()) >> (8 * width):
        raise ValueError(f"a value does not fit {width} bytes after zigzag")
    planes = b"".join(((u >> np.uint64(8 * i)) & np.uint64(0xFF)).astype(np.uint8).tobytes()
                      for i in range(width))
    return lzma_pack(planes)


def unpack_ints(blob: bytes, count: int, width: int, what: str, where: str) -> np.ndarray:
    """``count`` int64 values that :func:`pack_ints` wrote with ``width`` bytes each."""
    raw = np.frombuffer(lzma_unpack(blob, count * width, what, where), np.uint8).reshape(width, count)
    u = np.zeros(count, np.int64)
    for i in range(width):
        u |= raw[i].astype(np.int64) << (8 * i)
    return _unzigzag(u)


def pack_cells(cells: np.ndarray, corners: int | None) -> bytes:
    """Cells as int32 (``corners`` per cell, None for a polygon mesh's flat list): the first
    corner against the previous cell's first corner, the others against their own cell's first
    corner (neighbouring cells share vertices); a flat list as differences along it."""
    c = np.asarray(cells, np.int64)
    if corners is None:
        return pack_ints(np.diff(c.reshape(-1), prepend=0), 5)
    c = c.reshape(-1, corners)
    first = c[:, :1]
    moved = np.concatenate([np.diff(first, axis=0, prepend=0), c[:, 1:] - first], 1)
    return pack_ints(moved.T, 5)  # column by column: each column's differences alike


def unpack_cells(blob: bytes, count: int, corners: int | None, what: str, where: str) -> np.ndarray:
    """The int32 cells (``count`` indices in all) :func:`pack_cells` wrote; a value outside
    int32 is refused (``Topology`` checks the vertex range)."""
    if corners is not None and count % corners:
        raise StreamError(f"packed {what} does not hold whole cells", where)
    d = unpack_ints(blob, count, 5, what, where)
    if corners is None:
        out = np.cumsum(d)
    else:
        moved = d.reshape(corners, -1).T
        first = np.cumsum(moved[:, :1], axis=0)
        out = np.concatenate([first, moved[:, 1:] + first], 1).reshape(-1)
    if out.size and (int(out.min()) < -2**31 or int(out.max()) >= 2**31):
        raise StreamError(f"packed {what} holds an index outside int32", where)
    return out.astype(np.int32)


def pack_grid(q: np.ndarray) -> bytes:
    """Grid integers ``[n, 3]`` (vertex coordinates on a grid, int32) as differences along
    the vertex order (real vertex orders are spatially coherent), axis by axis."""
    a = np.asarray(q, np.int64).reshape(-1, 3)
    return pack_ints(np.diff(a, axis=0, prepend=0).T, 5)


def unpack_grid(blob: bytes, n: int, what: str, where: str) -> np.ndarray:
    """The int64 ``[n, 3]`` grid integers :func:`pack_grid` wrote (each within int32)."""
    out = np.cumsum(unpack_ints(blob, 3 * n, 5, what, where).reshape(3, n), axis=1).T
    if out.size and (int(out.min()) < -2**31 or int(out.max()) >= 2**31):
        raise StreamError(f"packed {what} holds a value outside int32", where)
    return np.ascontiguousarray(out)


class MeshOrder:
    """The breadth-first levels of a mesh's vertex graph that the ``BASIS_MESH`` layout predicts
    along (docs/format-bundle.md §5): two vertices are neighbours where they share a cell (every
    pair of a cell's corners; consecutive corners, cyclically, of a polygon); level 0 holds the
    lowest-numbered vertex of each connected part, level ``l + 1`` every vertex not yet reached
    with a neighbour in level ``l`` (its *parents*). Vertices are taken level by level, in
    ascending number within a level. Everything here is integer and rebuilt by the decoder from
    the cells the bundle already holds.

    Raises:
        StreamError: a cell index outside ``0..n_vertices-1`` (``where`` names the file).
    """

    def __init__(self, cells: np.ndarray, corners: int | None, n_vertices: int,
                 sizes: np.ndarray | None = None, where: str = "<bytes>") -> None:
        import scipy.sparse as sp
        from scipy.sparse.csgraph import connected_components

        nv = int(n_vertices)
        c = np.asarray(cells, np.int64).reshape(-1)
        if c.size and (int(c.min()) < 0 or int(c.max()) >= nv):
            raise StreamError("model bundle cells index a vertex outside the mesh", where)
        if corners is not None:
            if c.size % corners:
                raise StreamError("model bundle cells are not whole cells", where)
            c = c.reshape(-1, corners)
            pairs = [(c[:, a], c[:, b]) for a in range(corners) for b in range(a + 1, corners)]
        else:
            sz = np.asarray(sizes, np.int64).reshape(-1) if sizes is not None else np.zeros(0, np.int64)
            if int(sz.sum()) != c.size or (sz.size and int(sz.min()) < 3):
                raise StreamError("model bundle polygon sizes do not match the cells", where)
            start = np.repeat(np.cumsum(sz) - sz, sz)
            nxt = np.arange(c.size) + 1
            nxt[np.cumsum(sz) - 1] = start[np.cumsum(sz) - 1]
            pairs = [(c, c[nxt])] if c.size else []
        i = np.concatenate([p[0] for p in pairs] + [p[1] for p in pairs]) if pairs else np.zeros(0, np.int64)
        j = np.concatenate([p[1] for p in pairs] + [p[0] for p in pairs]) if pairs else np.zeros(0, np.int64)
        keep = i != j
        adj = sp.csr_matrix((np.ones(int(keep.sum()), np.int8), (i[keep], j[keep])), shape=(nv, nv))
        adj.sum_duplicates()
        parts, label = connected_components(adj, directed=False)
        roots = np.full(parts, nv, np.int64)
        np.minimum.at(roots, label, np.arange(nv))
        level = np.full(nv, -1, np.int64)
        level[roots] = 0
        fronts = [np.sort(roots)]
        while True:
            nb = adj[fronts[-1]].indices
            nb = np.unique(nb[level[nb] < 0])
            if not nb.size:
                break
            level[nb] = len(fronts)
            fronts.append(nb)
        self.n_vertices = nv
        #: The vertices in coding order (level by level, ascending within a level).
        self.order = np.concatenate(fronts) if fronts else np.zeros(0, np.int64)
        #: ``order[bounds[l]:bounds[l + 1]]`` is level ``l``.
        self.bounds = np.concatenate([[0], np.cumsum([f.size for f in fronts])]).astype(np.int64)
        # Parent edges (child, parent) grouped by child in coding order: per level one slice.
        coo = adj.tocoo()
        child, parent = coo.row.astype(np.int64), coo.col.astype(np.int64)
        up = level[parent] == level[child] - 1
        child, parent = child[up], parent[up]
        rank = np.empty(nv, np.int64)
        rank[self.order] = np.arange(nv)
        by = np.lexsort((parent, rank[child]))
        self._child, self._parent = child[by], parent[by]
        #: First parent edge of each vertex in coding order (level-0 vertices have none).
        self._first = np.searchsorted(rank[self._child], np.arange(nv + 1))

    def _mean_of_parents(self, values: np.ndarray, lo: int, hi: int) -> np.ndarray:
        """``round(mean over parents)`` of each vertex ``order[lo:hi]`` (level >= 1), integer:
        ``floor((2 s + n) / (2 n))`` of the sum ``s`` of ``values[:, parent]`` over its ``n``
        parents; ``values`` int64 ``[R, V]``."""
        e0, e1 = self._first[lo], self._first[hi]
        starts = self._first[lo:hi] - e0
        sums = np.add.reduceat(values[:, self._parent[e0:e1]], starts, axis=1)
        n = np.diff(self._first[lo:hi + 1])
        return np.floor_divide(2 * sums + n, 2 * n)

    def predict_residuals(self, values: np.ndarray) -> np.ndarray:
        """int64 ``[R, V]`` values (each row one function on the vertices) -> their prediction
        residuals in coding order, ``[R, V]``: a level-0 vertex is predicted 0, a level-1 vertex
        by ``A`` (the rounded mean of its parents), a deeper vertex by ``A + floor((A - B + 1) /
        2)`` (``B`` the rounded mean of its parents' ``A``): a smooth function continues half its
        slope (measured against no slope and the whole slope: dance's basis 379.6 / 395.2 ->
        375.9 KB, samba's 543.0 / 534.7 -> 506.6 KB)."""
        v = np.asarray(values, np.int64)
        mean_parents = np.zeros_like(v)
        b = self.bounds
        for lv in range(1, b.size - 1):
            mean_parents[:, self.order[b[lv]:b[lv + 1]]] = self._mean_of_parents(v, b[lv], b[lv + 1])
        pred = mean_parents.copy()
        for lv in range(2, b.size - 1):
            idx = self.order[b[lv]:b[lv + 1]]
            a = mean_parents[:, idx]
            pred[:, idx] = a + np.floor_divide(a - self._mean_of_parents(mean_parents, b[lv], b[lv + 1]) + 1, 2)
        return (v - pred)[:, self.order]

    def reconstruct(self, residuals: np.ndarray, wrap_bits: int = 16) -> np.ndarray:
        """The inverse of :meth:`predict_residuals` with every value wrapped into signed
        ``wrap_bits`` integers (the writer's residuals are taken modulo ``2^wrap_bits``)."""
        r = np.asarray(residuals, np.int64)
        half, full = 1 << (wrap_bits - 1), 1 << wrap_bits
        out = np.zeros_like(r)
        mean_parents = np.zeros_like(r)
        b = self.bounds
        for lv in range(b.size - 1):
            lo, hi = b[lv], b[lv + 1]
            idx = self.order[lo:hi]
            if lv == 0:
                pred = 0
            else:
                mean_parents[:, idx] = self._mean_of_parents(out, lo, hi)
                pred = mean_parents[:, idx]
                if lv >= 2:
                    pred = pred + np.floor_divide(pred - self._mean_of_parents(mean_parents, lo, hi) + 1, 2)
            out[:, idx] = ((pred + r[:, lo:hi] + half) % full) - half
        return out


def pack_basis(q: np.ndarray, mesh: MeshOrder | None = None) -> bytes:
    """Basis integers int16 ``[K, 3V]``: a layout byte, then the layout that packs smallest:
    ``BASIS_PLAIN`` (the values row by row), ``BASIS_DELTA`` (per row and axis, the
    differences along the vertex order, modulo 2^16) or, given the ``mesh``, ``BASIS_MESH``
    (per row and axis, the residuals of :meth:`MeshOrder.predict_residuals` modulo 2^16)."""
    a = np.asarray(q, np.int64)
    k = a.shape[0]
    best = bytes([BASIS_PLAIN]) + pack_ints(a, 2)
    if not a.size or a.shape[1] % 3:
        return best
    per_axis = a.reshape(k, -1, 3).transpose(0, 2, 1)
    d = np.diff(per_axis, axis=2, prepend=0)
    delta = bytes([BASIS_DELTA]) + pack_ints(((d + 32768) % 65536) - 32768, 2)
    best = delta if len(delta) < len(best) else best
    if mesh is not None and mesh.n_vertices == a.shape[1] // 3:
        r = mesh.predict_residuals(per_axis.reshape(3 * k, -1))
        packed = bytes([BASIS_MESH]) + pack_ints(((r + 32768) % 65536) - 32768, 2)
        best = packed if len(packed) < len(best) else best
    return best


def unpack_basis(blob: bytes, k: int, d: int, what: str, where: str,
                 mesh: MeshOrder | None = None) -> np.ndarray:
    """The int16 ``[k, d]`` basis :func:`pack_basis` wrote (``d`` a multiple of 3 when the
    layout is ``BASIS_DELTA`` or ``BASIS_MESH``; the latter needs the bundle's ``mesh``)."""
    if not blob or blob[0] not in (BASIS_PLAIN, BASIS_DELTA, BASIS_MESH):
        raise StreamError(f"packed {what} has an unknown layout", where)
    if blob[0] != BASIS_PLAIN and d % 3:
        raise StreamError(f"packed {what}: a row of {d} values is not vertices", where)
    if blob[0] == BASIS_MESH and (mesh is None or 3 * mesh.n_vertices != d):
        raise StreamError(f"packed {what}: the mesh layout needs the bundle's mesh", where)
    vals = unpack_ints(blob[1:], k * d, 2, what, where)
    if blob[0] == BASIS_PLAIN:
        out = vals.reshape(k, d)
    elif blob[0] == BASIS_DELTA:
        out = np.cumsum(vals.reshape(k, 3, d // 3), axis=2).transpose(0, 2, 1).reshape(k, d)
        out = ((out + 32768) % 65536) - 32768
    else:
        out = mesh.reconstruct(vals.reshape(3 * k, d // 3)).reshape(k, 3, d // 3)
        out = out.transpose(0, 2, 1).reshape(k, d)
    if out.size and (int(out.min()) < -32768 or int(out.max()) > 32767):
        raise StreamError(f"packed {what} holds a value outside int16", where)
    return out.astype(np.int16)
