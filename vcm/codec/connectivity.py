"""Connectivity coding that keeps the cell order, corner rotation and vertex indices.

The cells are coded in file order. A cell that shares a *facet* (an edge of a triangle or
quad, a face of a tetrahedron) with an earlier cell names that cell by its distance back and
which facet maps onto which (one symbol), so its facet corners cost no more; the target is
named explicitly or as a difference from a recent cell's target. Every other corner is coded
in one of four modes, whichever the encoder finds cheaper: a *reference* (the distance back,
in corners, to the latest earlier corner with the same vertex), *next* (a vertex not seen
before, as a difference from the previous next-coded vertex + 1), *anchored* (a difference
from an anchor corner the decoder already has) or *near* (a difference from the vertex of one
of the previous corners). Registered meshes list neighbouring cells together and number
vertices coherently, so the distances and differences are small; they are coded with static
per-context histograms (vcm.codec.entropy), the per-cell symbols either as separate blocks or
as one joint symbol per cell, with copy symbols for repeats (vcm.codec.connectivity_blocks).

Decoding is vectorised: every corner is either a literal or "value of an earlier corner plus
an offset", and these chains are resolved by pointer jumping (each round halves every
chain), so numpy decodes millions of corners without a per-corner Python loop. Byte layout:
docs/format-topology.md.
"""

from __future__ import annotations

import itertools
import struct

import numpy as np

from vcm.codec.connectivity_blocks import (
    COPY_WINDOW,
    N_BUCKET_SYMBOLS,
    Body,
    BodyReader,
    argmin_rows,
    bucket_symbols,
    copy_code,
    copy_decode,
    resolve,
    unzigzag,
    zigzag,
)
from vcm.codec.entropy import ByteReader
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology

#: Facets (corner tuples) per fixed-size kind; kinds without facets code every corner alone.
FACETS: dict[CellKind, tuple[tuple[int, ...], ...]] = {
    CellKind.TRIANGLE: ((0, 1), (1, 2), (2, 0)),
    CellKind.QUAD: ((0, 1), (1, 2), (2, 3), (3, 0)),
    CellKind.TETRA: ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)),
}
#: How far back (in cells for targets, in corners for near vertices) predictions may look.
WINDOW = 6
#: Attach choices: no shared facet, an explicit distance, or ATTACH_EXPLICIT + k: the target
#: cell is cell (i - k)'s target plus a difference.
ATTACH_NONE, ATTACH_EXPLICIT = 0, 1
#: Corner modes of an uncovered corner: the latest earlier occurrence, the previous next-coded
#: vertex + 1 + a difference, the anchor's vertex + a difference, and MODE_NEAR + k - 1: the
#: vertex of the corner k back + a difference (k = 1..WINDOW).
MODE_REFERENCE, MODE_NEXT, MODE_ANCHORED, MODE_NEAR = 0, 1, 2, 3
#: Corner-mode symbols (the modes above, the near ones for k = 1..WINDOW).
_N_MODES = MODE_NEAR + WINDOW
#: Body layouts: the cell symbols as separate blocks, or as one joint symbol per cell (its
#: attach choice, facet symbol and corner modes) over a table of the combinations used.
LAYOUT_SEPARATE, LAYOUT_JOINT = 0, 1
#: Most combinations a joint table may list (with the copy symbols, a categorical histogram's
#: alphabet).
MAX_COMBOS = 4096 - 8
#: Refinements of the per-item coding choice (each re-estimates the symbol frequencies).
ROUNDS = 2
#: Above this many uncovered corners the encoder weighs only the best near candidate of each.
FAST_CHOICE_ITEMS = 1 << 20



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
    # int32 throughout (vertex indices < 2**24, corners < 2**27): this runs over every facet
    tup = np.sort(np.stack([cells[:, list(f)].astype(np.int32) for f in facets], 1), axis=2).reshape(n * nf, -1)
    cell = np.repeat(np.arange(n, dtype=np.int32), nf)
    loc = np.tile(np.arange(nf, dtype=np.int8), n)
    order = np.lexsort((loc, cell) + tuple(tup[:, c] for c in reversed(range(tup.shape[1]))))
    same = np.zeros(order.size, bool)
    ts = tup[order]
    del tup
    same[1:] = np.all(ts[1:] == ts[:-1], axis=1)
    del ts
    prev_cell = np.full(n * nf, -1, np.int32)
    prev_loc = np.zeros(n * nf, np.int8)
    hit = np.flatnonzero(same)
    del same
    prev_cell[order[hit]] = cell[order[hit - 1]]
    prev_loc[order[hit]] = loc[order[hit - 1]]
    del order, hit
    big = np.iinfo(np.int32).max
    dist = np.where((prev_cell >= 0) & (prev_cell < cell), cell - prev_cell, big).reshape(n, nf)
    del prev_cell, cell
    fc = argmin_rows(dist.T)
    rows = np.arange(n)
    d = dist[rows, fc].astype(np.int64)
    attached = d != big
    fp = prev_loc.reshape(n, nf)[rows, fc].astype(np.int64)
    return np.where(attached, d, 0), fc, fp



def _previous_occurrence(flat: np.ndarray) -> np.ndarray:
    """Position of the latest earlier corner with the same vertex (-1: none)."""
    n = flat.size
    order = np.lexsort((np.arange(n), flat))
    fs = flat[order]
    dup = np.zeros(n, bool)
    dup[1:] = fs[1:] == fs[:-1]
    prev_pos = np.full(n, -1, np.int64)
    prev_pos[order[dup]] = order[np.flatnonzero(dup) - 1]
    return prev_pos




def _choose(options: list[tuple[np.ndarray, np.ndarray, int]], ctx: np.ndarray, n_ctx: int) -> np.ndarray:
    """Per item, the option (index into ``options``) that codes it in the fewest bits.

    Each option is ``(usable, value, stream)``: a mask, the bucketed value it would code and
    the value stream it goes to. Costs start as the values' bit lengths and are then refined
    twice with the symbol frequencies the previous choice gives (what the static
    histograms will charge), so the choice follows the mesh rather than fixed weights.
    """
    n_opt, n = len(options), ctx.size
    # compact per-option tables (bucket symbols < 72 and bit counts < 31 fit in a byte): the
    # choice for a few million corners must not cost gigabytes
    sym = np.empty((n_opt, n), np.uint8)
    nbits = np.empty((n_opt, n), np.uint8)
    unusable = np.empty((n_opt, n), bool)
    for o, (usable, value, _) in enumerate(options):
        sym[o], nbits[o] = bucket_symbols(value)
        np.logical_not(usable, out=unusable[o])
    stream_of = np.array([o[2] for o in options])
    cost = np.log2(nbits + np.float32(1.0)) + sym * np.float32(0.25) + (np.arange(n_opt) > 0)[:, None]
    cost = cost.astype(np.float32, copy=False)
    cost[unusable] = np.inf
    for _ in range(ROUNDS):
        choice = argmin_rows(cost)
        mode_counts = np.bincount(ctx * n_opt + choice, minlength=n_ctx * n_opt).reshape(n_ctx, n_opt) + 0.5
        mode_bits = (-np.log2(mode_counts / mode_counts.sum(1, keepdims=True))).astype(np.float32)
        chosen_sym = sym[choice, np.arange(n)]
        chosen_stream = stream_of[choice]
        del cost
        cost = mode_bits.T[:, ctx]
        cost += nbits
        for s in np.unique(stream_of):
            hist = np.bincount(chosen_sym[chosen_stream == s], minlength=N_BUCKET_SYMBOLS) + 0.5
            sym_bits = (-np.log2(hist / hist.sum())).astype(np.float32)
            for o in np.flatnonzero(stream_of == s):
                cost[o] += sym_bits[sym[o]]
        cost[unusable] = np.inf
    return argmin_rows(cost)


def _attach_choice(d: np.ndarray) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray, int]]]:
    """How each attach distance ``d`` (0: no shared facet) is coded: explicitly, or the target
    cell ``i - d[i]`` as a difference from the target of one of the previous WINDOW cells.

    Returns the choices and their two value streams (explicit distances - 1, differences).
    """
    n = d.size
    attached = d > 0
    target = np.arange(n, dtype=np.int64) - d
    options = [(~attached, np.zeros(n, np.int64), 0), (attached, np.maximum(d - 1, 0), 1)]
    z = np.zeros((WINDOW, n), np.int64)
    usable = np.zeros((WINDOW, n), bool)
    for k in range(1, WINDOW + 1):
        usable[k - 1, k:] = attached[k:] & attached[:-k]
        z[k - 1, k:] = zigzag(target[k:] - target[:-k])
    options += [(usable[k], z[k], 2) for k in range(WINDOW)]
    choice = _choose(options, np.zeros(n, np.int64), 1)
    explicit, chained = choice == ATTACH_EXPLICIT, choice > ATTACH_EXPLICIT
    return choice, [
        (d[explicit] - 1, None, 1),
        (z[choice[chained] - ATTACH_EXPLICIT - 1, np.flatnonzero(chained)], None, 1),
    ]


def _anchors(attached: np.ndarray, first_shared: np.ndarray, start: np.ndarray, cell_of: np.ndarray,
             j: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Anchor position of each corner in ``pos`` (-1: none, the anchor value is 0): the cell's
    first shared corner, else its first corner, else the previous cell's first corner."""
    c = cell_of[pos]
    prev_first = np.where(c > 0, start[np.maximum(c - 1, 0)], -1)
    own = np.where(j[pos] > 0, start[c], prev_first)
    return np.where(attached[c], first_shared[c], own)


def _encode_body(topology: Topology) -> bytes:
    kind = topology.kind
    flat = topology.cells.reshape(-1).astype(np.int64)
    n_cells, n = topology.n_cells, flat.size
    start, j = _layout(kind, n_cells, topology.sizes)
    sizes = np.diff(np.append(start, n))
    cell_of = np.repeat(np.arange(n_cells, dtype=np.int64), sizes)
    facets = FACETS.get(kind)
    streams: list[tuple[np.ndarray, np.ndarray | None, int]] = []
    covered = np.zeros(n, bool)
    attached = np.zeros(n_cells, bool)
    first_shared = np.zeros(n_cells, np.int64)  # position of each attached cell's first shared corner
    if facets is not None:
        k, m = kind.corners, len(facets[0])
        cells = flat.reshape(n_cells, k)
        d, fc, fp = _facet_matches(cells, facets)
        attached = d > 0
        choice, target_streams = _attach_choice(d)
        streams += target_streams
        fac = np.asarray(facets, np.int64)
        perms = _perms(m)
        ia = np.flatnonzero(attached)
        cur = cells[ia[:, None], fac[fc[ia]]]  # [A, m]
        prev = cells[(ia - d[ia])[:, None], fac[fp[ia]]]  # [A, m]
        # permutation p with cur[:, q] == prev[:, p[q]] (the first that fits, for repeated vertices)
        fits = np.all(cur[:, None, :] == prev[:, perms], axis=2)  # [A, m!]
        pi = np.argmax(fits, axis=1)
        fsym = (fc[ia] * len(facets) + fp[ia]) * len(perms) + pi
        del cur, prev, fits, pi
        covered[(start[ia][:, None] + fac[fc[ia]]).reshape(-1)] = True
        first_shared[ia] = start[ia] + fac[fc[ia], 0]
    prev_pos = _previous_occurrence(flat)
    unc = np.flatnonzero(~covered)
    val = flat[unc]
    seen = prev_pos[unc] >= 0
    ref_dist = np.where(seen, unc - prev_pos[unc] - 1, 0)
    del prev_pos
    # first guess of the next-mode differences: every unseen vertex in next mode
    unseen_val = val[~seen]
    guess = np.zeros(unc.size, np.int64)
    guess[~seen] = zigzag(unseen_val - np.r_[0, unseen_val[:-1] + 1])
    anchor = _anchors(attached, first_shared, start, cell_of, j, unc)
    anchored_z = zigzag(val - np.where(anchor >= 0, flat[np.maximum(anchor, 0)], 0))
    del anchor
    options = [(seen, ref_dist, 0), (~seen, guess, 1), (np.ones(unc.size, bool), anchored_z, 2)]
    near_z = np.empty((WINDOW, unc.size), np.int32)  # zigzagged vertex differences < 2**25
    for k in range(1, WINDOW + 1):
        near_z[k - 1] = zigzag(val - flat[np.maximum(unc - k, 0)])
    usable = unc[None, :] >= np.arange(1, WINDOW + 1)[:, None]
    ctx = _corner_ctx(attached[cell_of[unc]], j[unc])
    if unc.size <= FAST_CHOICE_ITEMS:
        options += [(usable[k], near_z[k], 3) for k in range(WINDOW)]
        mode = _choose(options, ctx, 4)
    else:
        # large meshes: only each corner's smallest near difference enters the choice (about
        # twice as fast, a few per cent larger)
        best_k = argmin_rows(np.where(usable, near_z, np.iinfo(np.int32).max))
        options.append((usable[0], near_z[best_k, np.arange(unc.size)], 3))
        mode = _choose(options, ctx, 4)
        mode = np.where(mode == MODE_NEAR, MODE_NEAR + best_k, mode)
    is_ref, is_next, is_anc, is_near = (mode == MODE_REFERENCE, mode == MODE_NEXT, mode == MODE_ANCHORED,
                                         mode >= MODE_NEAR)
    next_val = val[is_next]
    streams += [
        (ref_dist[is_ref], ctx[is_ref], 4),
        (zigzag(next_val - np.r_[0, next_val[:-1] + 1]), attached[cell_of[unc[is_next]]], 2),
        (anchored_z[is_anc], ctx[is_anc], 4),
        (near_z[mode[is_near] - MODE_NEAR, np.flatnonzero(is_near)], ctx[is_near], 4),
    ]
    del options, near_z, usable, anchored_z, ref_dist, guess, seen, val, covered
    values = Body()
    for x, c, n_ctx in streams:
        values.bucketed(x, c, n_ctx)
    del streams
    tail = values.finish()
    del values
    layouts = []
    separate = Body()
    if facets is not None:
        separate.symbols(copy_code(choice, ATTACH_EXPLICIT + WINDOW + 1))
        separate.symbols(fsym, (choice[ia] != ATTACH_EXPLICIT).astype(np.int64), 2)
    separate.symbols(copy_code(mode, _N_MODES, ctx), ctx, 4)
    layouts.append(bytes([LAYOUT_SEPARATE]) + b"".join(separate.parts) + tail)
    if facets is not None:
        joint = Body()
        cell_fsym = np.full(n_cells, -1, np.int64)
        cell_fsym[ia] = fsym
        # the uncovered corners of a cell, in position order, fill its mode digits 0, 1, ...
        digit = np.arange(unc.size) - np.searchsorted(cell_of[unc], cell_of[unc])
        combo = choice * (len(facets) ** 2 * len(perms) + 1) + cell_fsym + 1
        modes = np.zeros(n_cells, np.int64)
        np.add.at(modes, cell_of[unc], mode * _N_MODES ** digit)
        combo = combo * _N_MODES ** kind.corners + modes
        ids, rank = np.unique(combo, return_inverse=True)
        if ids.size <= MAX_COMBOS:
            joint.parts.append(struct.pack("<I", ids.size))
            joint.symbols(np.diff(ids, prepend=0))
            joint.symbols(copy_code(rank.reshape(-1), ids.size))
            layouts.append(bytes([LAYOUT_JOINT]) + b"".join(joint.parts) + tail)
    return min(layouts, key=len)


def encode_connectivity(topology: Topology) -> bytes:
    """The reference-coded cells of ``topology``.

    The caller writes the kind, counts and polygon sizes; this is the body after them.
    """
    return _encode_body(topology)


# ----------------------------------------------------------------- decoder


def _read_joint(br: BodyReader, r: ByteReader, kind: CellKind, n_cells: int, n_fsym: int, what: str):
    """Attach choices, facet symbols (-1: none) and per-cell mode digits of a joint layout."""
    (n_ids,) = r.unpack("I")
    if n_ids > min(MAX_COMBOS, n_cells) or n_ids == 0:
        raise StreamError(f"{what}: connectivity table too large (corrupt)")
    n_modes_cell = _N_MODES ** kind.corners
    top = (ATTACH_EXPLICIT + WINDOW + 1) * (n_fsym + 1) * n_modes_cell
    ids = np.cumsum(br.symbols(n_ids, top))
    if n_ids and (np.any(np.diff(ids) <= 0) or ids[-1] >= top):
        raise StreamError(f"{what}: connectivity table is not increasing (corrupt)")
    combo = ids[copy_decode(br.symbols(n_cells, COPY_WINDOW + n_ids), what)]
    modes = combo % n_modes_cell
    choice, fsym = np.divmod(combo // n_modes_cell, n_fsym + 1)
    fsym -= 1
    if np.any((choice == ATTACH_NONE) != (fsym < 0)):
        raise StreamError(f"{what}: connectivity cell symbol is inconsistent (corrupt)")
    return choice, fsym, modes


def decode_connectivity(
    r: ByteReader, kind: CellKind, n_cells: int, n: int, sizes: np.ndarray | None, what: str
) -> np.ndarray:
    """The flat int64 corner array of a reference-coded body (counts already validated)."""
    start, j = _layout(kind, n_cells, sizes)
    cell_of = np.repeat(np.arange(n_cells, dtype=np.int64), np.diff(np.append(start, n)))
    facets = FACETS.get(kind)
    layout = r.u8()
    if layout not in (LAYOUT_SEPARATE, LAYOUT_JOINT) or (layout == LAYOUT_JOINT and facets is None):
        raise StreamError(f"{what}: unknown connectivity layout {layout}")
    br = BodyReader(r, what)
    ref = np.arange(n, dtype=np.int32)  # every reference is checked to lie in 0 .. n - 1 < 2**24
    off = np.zeros(n, np.int64)
    covered = np.zeros(n, bool)
    attached = np.zeros(n_cells, bool)
    first_shared = np.zeros(n_cells, np.int64)
    if facets is not None:
        m = len(facets[0])
        fac = np.asarray(facets, np.int64)
        perms = _perms(m)
        n_fsym = len(facets) ** 2 * len(perms)
        if layout == LAYOUT_JOINT:
            choice, cell_fsym, cell_modes = _read_joint(br, r, kind, n_cells, n_fsym, what)
        else:
            choice = copy_decode(br.symbols(n_cells, COPY_WINDOW + ATTACH_EXPLICIT + WINDOW + 1), what)
        attached = choice != ATTACH_NONE
        explicit, chained = choice == ATTACH_EXPLICIT, choice > ATTACH_EXPLICIT
        ia = np.flatnonzero(attached)
        if layout == LAYOUT_JOINT:
            fsym = cell_fsym[ia]
        else:
            fsym = br.symbols(ia.size, n_fsym, (choice[ia] != ATTACH_EXPLICIT).astype(np.int64), 2)
        pi, fcfp = fsym % len(perms), fsym // len(perms)
        fc, fp = fcfp // len(facets), fcfp % len(facets)
        dst = (start[ia][:, None] + fac[fc]).reshape(-1)
        covered[dst] = True
        first_shared[ia] = start[ia] + fac[fc, 0]
    unc = np.flatnonzero(~covered)
    ctx = _corner_ctx(attached[cell_of[unc]], j[unc])
    if layout == LAYOUT_JOINT:
        cu = cell_of[unc]
        per_cell = np.bincount(cu, minlength=n_cells)
        digit = np.arange(unc.size) - (np.cumsum(per_cell) - per_cell)[cu]
        mode = (cell_modes[cu] // _N_MODES ** digit) % _N_MODES
        if np.any(cell_modes >= _N_MODES ** per_cell):
            raise StreamError(f"{what}: connectivity cell symbol is inconsistent (corrupt)")
    else:
        mode = copy_decode(br.symbols(unc.size, COPY_WINDOW + _N_MODES, ctx, 4), what)
    is_ref, is_next, is_anc, is_near = (mode == MODE_REFERENCE, mode == MODE_NEXT, mode == MODE_ANCHORED,
                                         mode >= MODE_NEAR)
    next_pos = unc[is_next]
    if facets is not None:
        br.bucketed(int(explicit.sum()))
        br.bucketed(int(chained.sum()))
    br.bucketed(int(is_ref.sum()), ctx[is_ref], 4)
    br.bucketed(next_pos.size, attached[cell_of[next_pos]], 2)
    br.bucketed(int(is_anc.sum()), ctx[is_anc], 4)
    br.bucketed(int(is_near.sum()), ctx[is_near], 4)
    values = br.finish()
    if facets is not None:
        d_explicit, z_chained = values[0], values[1]
        values = values[2:]
        # target cells: explicit i - d, or a chained target's + difference (resolved as chains)
        i = np.arange(n_cells, dtype=np.int64)
        tref, toff = i.copy(), np.zeros(n_cells, np.int64)
        ie, ic = np.flatnonzero(explicit), np.flatnonzero(chained)
        toff[ie] = ie - d_explicit - 1
        k = choice[ic] - ATTACH_EXPLICIT
        if np.any(k > ic) or not np.all(attached[ic - np.minimum(k, ic)]):
            raise StreamError(f"{what}: connectivity chains a cell without a shared facet (corrupt)")
        tref[ic], toff[ic] = ic - k, unzigzag(z_chained)
        target = resolve(tref, toff, what)[ia]
        if np.any(target < 0) or np.any(target >= ia):
            raise StreamError(f"{what}: connectivity refers outside the earlier cells (corrupt)")
        src = (start[target][:, None] + fac[fp][np.arange(ia.size)[:, None], perms[pi]]).reshape(-1)
        ref[dst] = src
    ref_dist, next_z, anc_z, near_z = values
    ref_pos = unc[is_ref]
    dist = ref_dist + 1
    if np.any(dist > ref_pos):
        raise StreamError(f"{what}: connectivity refers before the first corner (corrupt)")
    ref[ref_pos] = ref_pos - dist
    # next: the previous next-coded vertex + 1 + delta (the first: delta)
    # (a prefix sum: no chain to resolve)
    off[next_pos] = np.cumsum(unzigzag(next_z) + 1) - 1
    # anchored: the anchor's vertex + delta (no anchor: delta)
    anc_pos = unc[is_anc]
    anchor = _anchors(attached, first_shared, start, cell_of, j, anc_pos)
    ref[anc_pos] = np.where(anchor >= 0, anchor, anc_pos)
    off[anc_pos] = unzigzag(anc_z)
    # near: the vertex of the corner k back + delta
    near_pos = unc[is_near]
    k = mode[is_near] - MODE_NEAR + 1
    if np.any(k > near_pos):
        raise StreamError(f"{what}: connectivity refers before the first corner (corrupt)")
    ref[near_pos], off[near_pos] = near_pos - k, unzigzag(near_z)
    del start, j, cell_of, unc, ctx, mode, covered, values, ref_dist, next_z, anc_z, near_z
    del is_ref, is_next, is_anc, is_near, next_pos, anc_pos, anchor, near_pos, ref_pos, dist, k
    return resolve(ref, off, what)
