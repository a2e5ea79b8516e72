"""Connectivity coding that keeps the cell order, corner rotation and vertex indices.

The cells are coded in file order. A cell that shares a *facet* (an edge of a triangle or
quad, a face of a tetrahedron) with an earlier cell names that cell by its distance back and
which facet maps onto which (one symbol), so its facet corners cost no more; every other
corner is coded in one of three modes, whichever the encoder finds cheaper: a *reference*
(the distance back, in corners, to the latest earlier corner with the same vertex), *next*
(a vertex not seen before, as a difference from the previous next-coded vertex + 1) or
*anchored* (a difference from an anchor corner the decoder already has: the first shared
corner of the cell, else the cell's first corner, else the previous cell's first corner).
Registered meshes list neighbouring cells together and number vertices coherently, so the
distances and differences are small; they are coded with static per-context histograms
(vcm.codec.entropy).

Decoding is vectorised: every corner is either a literal or "value of an earlier corner plus
an offset", and these chains are resolved by pointer jumping (each round halves every
chain), so numpy decodes millions of corners without a per-corner Python loop. Byte layout:
docs/format-topology.md.
"""

from __future__ import annotations

import itertools

import numpy as np

from vcm.codec.entropy import ByteReader, decode_ints, encode_ints
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology

#: Facets (corner tuples) per fixed-size kind; kinds without facets code every corner alone.
FACETS: dict[CellKind, tuple[tuple[int, ...], ...]] = {
    CellKind.TRIANGLE: ((0, 1), (1, 2), (2, 0)),
    CellKind.QUAD: ((0, 1), (1, 2), (2, 3), (3, 0)),
    CellKind.TETRA: ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)),
}
#: Corner modes of an uncovered corner.
MODE_REFERENCE, MODE_NEXT, MODE_ANCHORED = 0, 1, 2
#: Values below this are their own symbol; larger ones are a bit-length class plus raw bits.
_EXACT = 16
#: Symbols of the bucketed unsigned coding (values up to 2**32 - 1).
_N_BUCKET_SYMBOLS = _EXACT + 2 * (32 - 5) + 2
#: Most pointer-jumping rounds: chains are shorter than 2**27 corners (docs/security.md caps).
_MAX_ROUNDS = 40


# ----------------------------------------------------------------- bucketed integers
def _bucket(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(symbol, low bits, bit count)`` of non-negative ints below 2**32."""
    x = x.astype(np.int64)
    big = x >= _EXACT
    b = np.frexp(x.astype(np.float64))[1].astype(np.int64)  # bit length, exact below 2**53
    nbits = np.where(big, b - 2, 0)
    top = np.where(big, (x >> np.maximum(b - 2, 0)) & 1, 0)
    sym = np.where(big, _EXACT + 2 * (b - 5) + top, x)
    low = np.where(big, x & ((np.int64(1) << nbits) - 1), 0)
    return sym, low, nbits


def _unbucket(sym: np.ndarray, low: np.ndarray) -> np.ndarray:
    big = sym >= _EXACT
    b = np.maximum((sym - _EXACT) // 2 + 5, 2)
    top = (sym - _EXACT) % 2
    val = (np.int64(1) << (b - 1)) | (top << (b - 2)) | low
    return np.where(big, val, sym)


def _bucket_bits(sym: np.ndarray) -> np.ndarray:
    return np.where(sym >= _EXACT, (sym - _EXACT) // 2 + 3, 0)


def _pack_bits(values: np.ndarray, nbits: np.ndarray) -> bytes:
    """Concatenate each value's ``nbits`` low bits, least significant first, into bytes."""
    total = int(nbits.sum())
    bits = np.zeros(total, np.uint8)
    start = np.cumsum(nbits) - nbits
    for k in range(int(nbits.max(initial=0))):
        m = nbits > k
        bits[start[m] + k] = (values[m] >> k) & 1
    return np.packbits(bits, bitorder="little").tobytes()


def _unpack_bits(data: memoryview, nbits: np.ndarray, what: str) -> np.ndarray:
    total = int(nbits.sum())
    if len(data) != (total + 7) // 8:
        raise StreamError(f"{what}: raw bits have the wrong length (corrupt)")
    bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")
    if bits[total:].any():
        raise StreamError(f"{what}: raw bits have nonzero padding (corrupt)")
    out = np.zeros(nbits.size, np.int64)
    start = np.cumsum(nbits) - nbits
    for k in range(int(nbits.max(initial=0))):
        m = nbits > k
        out[m] |= bits[start[m] + k].astype(np.int64) << k
    return out


def _zigzag(x: np.ndarray) -> np.ndarray:
    return np.where(x >= 0, 2 * x, -2 * x - 1)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    return np.where(z % 2 == 0, z // 2, -(z + 1) // 2)


# ----------------------------------------------------------------- layout helpers
def _layout(kind: CellKind, n_cells: int, sizes: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(start of each cell, corner position j of each corner)``."""
    if sizes is None:
        k = kind.corners
        return np.arange(n_cells, dtype=np.int64) * k, np.tile(np.arange(k, dtype=np.int64), n_cells)
    sizes = sizes.astype(np.int64)
    start = np.cumsum(sizes) - sizes
    return start, np.arange(int(sizes.sum()), dtype=np.int64) - np.repeat(start, sizes)


def _perms(m: int) -> np.ndarray:
    return np.array(list(itertools.permutations(range(m))), np.int64)


def _corner_ctx(attached_cell: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Context of an uncovered corner: 0 in a cell with a shared facet, else 1 + min(j, 2)."""
    return np.where(attached_cell, 0, 1 + np.minimum(j, 2))


# ----------------------------------------------------------------- encoder
def _facet_matches(cells: np.ndarray, facets: tuple[tuple[int, ...], ...]):
    """For every cell: distance back to the latest earlier cell sharing one of its facets (0 if
    none), which facet of it (``fc``), which facet of the earlier cell (``fp``)."""
    n, nf = cells.shape[0], len(facets)
    tup = np.sort(np.stack([cells[:, list(f)] for f in facets], 1), axis=2).reshape(n * nf, -1)
    cell = np.repeat(np.arange(n, dtype=np.int64), nf)
    loc = np.tile(np.arange(nf, dtype=np.int64), n)
    order = np.lexsort((loc, cell) + tuple(tup[:, c] for c in reversed(range(tup.shape[1]))))
    ts = tup[order]
    same = np.zeros(order.size, bool)
    same[1:] = np.all(ts[1:] == ts[:-1], axis=1)
    prev_cell = np.full(n * nf, -1, np.int64)
    prev_loc = np.zeros(n * nf, np.int64)
    hit = np.flatnonzero(same)
    prev_cell[order[hit]] = cell[order[hit - 1]]
    prev_loc[order[hit]] = loc[order[hit - 1]]
    usable = (prev_cell >= 0) & (prev_cell < cell)
    dist = np.where(usable, cell - prev_cell, np.iinfo(np.int64).max).reshape(n, nf)
    fc = np.argmin(dist, axis=1)
    rows = np.arange(n)
    d = dist[rows, fc]
    attached = d != np.iinfo(np.int64).max
    fp = prev_loc.reshape(n, nf)[rows, fc]
    return np.where(attached, d, 0), fc, fp


def _anchors(attached: np.ndarray, first_shared: np.ndarray, start: np.ndarray, cell_of: np.ndarray,
             j: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Anchor position of each corner in ``pos`` (-1: none, the anchor value is 0)."""
    c = cell_of[pos]
    prev_first = np.where(c > 0, start[np.maximum(c - 1, 0)], -1)
    own = np.where(j[pos] > 0, start[c], prev_first)
    return np.where(attached[c], first_shared[c], own)


def _cost(x: np.ndarray) -> np.ndarray:
    """Rough bits of a bucketed value (to choose between corner modes)."""
    return np.log2(x.astype(np.float64) + 1.0)


def _encode_body(topology: Topology) -> bytes:
    kind = topology.kind
    flat = topology.cells.reshape(-1).astype(np.int64)
    n_cells, n = topology.n_cells, flat.size
    start, j = _layout(kind, n_cells, topology.sizes)
    sizes = np.diff(np.append(start, n))
    cell_of = np.repeat(np.arange(n_cells, dtype=np.int64), sizes)
    facets = FACETS.get(kind)
    parts: list[bytes] = []
    raw_vals: list[np.ndarray] = []
    raw_bits: list[np.ndarray] = []
    covered = np.zeros(n, bool)
    attached = np.zeros(n_cells, bool)
    first_shared = np.zeros(n_cells, np.int64)  # position of each attached cell's first shared corner
    if facets is not None:
        k, m = kind.corners, len(facets[0])
        cells = flat.reshape(n_cells, k)
        d, fc, fp = _facet_matches(cells, facets)
        attached = d > 0
        sym, low, nb = _bucket(d)
        parts.append(encode_ints(sym))
        raw_vals.append(low), raw_bits.append(nb)
        fac = np.asarray(facets, np.int64)
        perms = _perms(m)
        ia = np.flatnonzero(attached)
        cur = cells[ia[:, None], fac[fc[ia]]]  # [A, m]
        prev = cells[(ia - d[ia])[:, None], fac[fp[ia]]]  # [A, m]
        # permutation p with cur[:, q] == prev[:, p[q]] (the first that fits, for repeated vertices)
        fits = np.all(cur[:, None, :] == prev[:, perms], axis=2)  # [A, m!]
        pi = np.argmax(fits, axis=1)
        fsym = (fc[ia] * len(facets) + fp[ia]) * len(perms) + pi
        parts.append(encode_ints(fsym, (d[ia] != 1).astype(np.int64), 2))
        covered[(start[ia][:, None] + fac[fc[ia]]).reshape(-1)] = True
        first_shared[ia] = start[ia] + fac[fc[ia], 0]
    # latest earlier occurrence of every corner's vertex
    order = np.lexsort((np.arange(n), flat))
    fs = flat[order]
    dup = np.zeros(n, bool)
    dup[1:] = fs[1:] == fs[:-1]
    prev_pos = np.full(n, -1, np.int64)
    prev_pos[order[dup]] = order[np.flatnonzero(dup) - 1]
    unc = np.flatnonzero(~covered)
    val = flat[unc]
    anchor = _anchors(attached, first_shared, start, cell_of, j, unc)
    anchored_z = _zigzag(val - np.where(anchor >= 0, flat[np.maximum(anchor, 0)], 0))
    seen = prev_pos[unc] >= 0
    ref_dist = unc - prev_pos[unc] - 1
    # first guess of the next-mode differences: every unseen vertex in next mode
    unseen_val = val[~seen]
    guess = np.zeros(unc.size, np.int64)
    guess[~seen] = _zigzag(unseen_val - np.r_[0, unseen_val[:-1] + 1])
    mode = np.where(
        seen,
        np.where(_cost(ref_dist) <= _cost(anchored_z), MODE_REFERENCE, MODE_ANCHORED),
        np.where(_cost(guess) <= _cost(anchored_z), MODE_NEXT, MODE_ANCHORED),
    )
    ctx = _corner_ctx(attached[cell_of[unc]], j[unc])
    parts.append(encode_ints(mode, ctx, 4))
    is_ref, is_next, is_anc = mode == MODE_REFERENCE, mode == MODE_NEXT, mode == MODE_ANCHORED
    next_val = val[is_next]
    next_z = _zigzag(next_val - np.r_[0, next_val[:-1] + 1])
    for x, c, n_ctx in (
        (ref_dist[is_ref], ctx[is_ref], 4),
        (next_z, attached[cell_of[unc[is_next]]].astype(np.int64), 2),
        (anchored_z[is_anc], ctx[is_anc], 4),
    ):
        sym, low, nb = _bucket(x)
        parts.append(encode_ints(sym, c, n_ctx))
        raw_vals.append(low), raw_bits.append(nb)
    bits = _pack_bits(np.concatenate(raw_vals), np.concatenate(raw_bits))
    parts.append(len(bits).to_bytes(4, "little") + bits)
    return b"".join(parts)


def encode_connectivity(topology: Topology) -> bytes:
    """The reference-coded cells of ``topology``.

    The caller writes the kind, counts and polygon sizes; this is the body after them.
    """
    return _encode_body(topology)


# ----------------------------------------------------------------- decoder
def _decode_bucketed(r: ByteReader, n: int, ctx: np.ndarray | None, n_ctx: int, what: str) -> np.ndarray:
    sym = decode_ints(r, n, ctx, n_ctx)
    if sym.size and (sym.min() < 0 or sym.max() >= _N_BUCKET_SYMBOLS):
        raise StreamError(f"{what}: connectivity symbol out of range (corrupt)")
    return sym


def _resolve(ref: np.ndarray, off: np.ndarray, what: str) -> np.ndarray:
    """Values of ``value[p] = value[ref[p]] + off[p]`` (roots: ``ref[p] == p``, value ``off[p]``)."""
    n = ref.size
    val = off.copy()
    done = ref == np.arange(n)
    todo = np.flatnonzero(~done)
    for _ in range(_MAX_ROUNDS):
        if todo.size == 0:
            return val
        q = ref[todo]
        ready = done[q]
        fin = todo[ready]
        val[fin] = off[fin] + val[q[ready]]
        done[fin] = True
        rest, qr = todo[~ready], q[~ready]
        # jump: p now points where its target pointed, carrying the target's offset
        off[rest] += off[qr]
        ref[rest] = ref[qr]
        todo = rest
    raise StreamError(f"{what}: connectivity references do not resolve (corrupt)")


def decode_connectivity(
    r: ByteReader, kind: CellKind, n_cells: int, n: int, sizes: np.ndarray | None, what: str
) -> np.ndarray:
    """The flat int64 corner array of a reference-coded body (counts already validated)."""
    start, j = _layout(kind, n_cells, sizes)
    cell_sizes = np.diff(np.append(start, n))
    cell_of = np.repeat(np.arange(n_cells, dtype=np.int64), cell_sizes)
    facets = FACETS.get(kind)
    ref = np.arange(n, dtype=np.int64)
    off = np.zeros(n, np.int64)
    covered = np.zeros(n, bool)
    attached = np.zeros(n_cells, bool)
    first_shared = np.zeros(n_cells, np.int64)
    bucket_syms: list[np.ndarray] = []
    if facets is not None:
        m = len(facets[0])
        dsym = _decode_bucketed(r, n_cells, None, 1, what)
        bucket_syms.append(dsym)
        attached = dsym > 0  # bucket symbol 0 is exactly distance 0 (no shared facet)
        ia = np.flatnonzero(attached)
        fac = np.asarray(facets, np.int64)
        perms = _perms(m)
        n_sym = len(facets) ** 2 * len(perms)
        # the distance is needed only as "1 or more" for the facet contexts: symbol 1 is exactly 1
        fsym = decode_ints(r, ia.size, (dsym[ia] != 1).astype(np.int64), 2)
        if fsym.size and (fsym.min() < 0 or fsym.max() >= n_sym):
            raise StreamError(f"{what}: connectivity facet symbol out of range (corrupt)")
        pi, fcfp = fsym % len(perms), fsym // len(perms)
        fc, fp = fcfp // len(facets), fcfp % len(facets)
        dst = (start[ia][:, None] + fac[fc]).reshape(-1)
        covered[dst] = True
        first_shared[ia] = start[ia] + fac[fc, 0]
        # the sources need the distances, known once the raw bits are read (below)
        pending = (ia, fp, pi, dst)
    unc = np.flatnonzero(~covered)
    ctx = _corner_ctx(attached[cell_of[unc]], j[unc])
    mode = decode_ints(r, unc.size, ctx, 4)
    if mode.size and (mode.min() < 0 or mode.max() > MODE_ANCHORED):
        raise StreamError(f"{what}: connectivity corner mode out of range (corrupt)")
    is_ref, is_next, is_anc = mode == MODE_REFERENCE, mode == MODE_NEXT, mode == MODE_ANCHORED
    next_pos = unc[is_next]
    for sel, c, n_ctx in (
        (is_ref, ctx[is_ref], 4),
        (is_next, attached[cell_of[next_pos]].astype(np.int64), 2),
        (is_anc, ctx[is_anc], 4),
    ):
        bucket_syms.append(_decode_bucketed(r, int(sel.sum()), c, n_ctx, what))
    allsym = np.concatenate(bucket_syms)
    nbits = _bucket_bits(allsym)
    (nbytes,) = r.unpack("I")
    low = _unpack_bits(r.take(nbytes), nbits, what)
    values = _unbucket(allsym, low)
    pos = 0
    if facets is not None:
        d = values[:n_cells]
        pos = n_cells
        ia, fp, pi, dst = pending
        if np.any(d > np.arange(n_cells)):
            raise StreamError(f"{what}: connectivity refers before the first cell (corrupt)")
        src_cell = ia - d[ia]
        src = (start[src_cell][:, None] + fac[fp][np.arange(ia.size)[:, None], perms[pi]]).reshape(-1)
        ref[dst] = src
    ref_pos = unc[is_ref]
    dist = values[pos : pos + ref_pos.size] + 1
    pos += ref_pos.size
    if np.any(dist > ref_pos):
        raise StreamError(f"{what}: connectivity refers before the first corner (corrupt)")
    ref[ref_pos] = ref_pos - dist
    # next: the previous next-coded vertex + 1 + delta (the first: delta)
    delta = _unzigzag(values[pos : pos + next_pos.size])
    pos += next_pos.size
    off[next_pos] = delta + 1
    ref[next_pos] = np.r_[-1, next_pos[:-1]]
    if next_pos.size:
        off[next_pos[0]] = delta[0]
        ref[next_pos[0]] = next_pos[0]
    # anchored: the anchor's vertex + delta (no anchor: delta)
    anc_pos = unc[is_anc]
    anchor = _anchors(attached, first_shared, start, cell_of, j, anc_pos)
    off[anc_pos] = _unzigzag(values[pos:])
    ref[anc_pos] = np.where(anchor >= 0, anchor, anc_pos)
    return _resolve(ref, off, what)
