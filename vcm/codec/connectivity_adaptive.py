"""Adaptive connectivity coding (topology methods 3, 4 and 5): the readable pure-Python reference.

Cells are coded in file order, corner by corner, with an adaptive binary range coder (the
LZMA one: 12-bit probabilities). Each corner's vertex is first looked for in a short list of
*candidates* the decoder can build too: the vertices that would close an open edge of the
mesh coded so far (each vertex keeps a ring of its last RING neighbours with the direction of
the half-edges seen), then the vertices of the two previous cells. The corner codes its place
in the list with one adaptive bit per candidate (contexts: the candidate's class, its place,
the corner's role), or an escape: a vertex never seen (a difference from the largest vertex
seen + 1), or a seen one as the distance back to its latest corner or a difference from the
previous corner's vertex. Registered meshes list neighbouring cells together, so most corners
are a candidate and cost a fraction of a bit. Method 4 (what vcm writes) codes those escapes'
values as steps through the vertices they can be (the unseen ones for a new vertex, those with
an open edge for a seen one) instead of index differences, and a distance back as a recency
rank (how many distinct seen vertices, open-edge ones first, were used since). Method 5 is
method 4 with each candidate bit's probability also chosen by what the decoder knows of the
candidate vertex: whether it has an open edge, and how many cells back it was last used.

vcm.codec.kernels._cconnect is the same coder in C (same bytes, same decoded cells); this
module is used where it is not built or with ``VCM_KERNELS=python``, and by the tests as the
reference. Byte layout: docs/format-topology.md §4, §4.6, §4.7. Decoding errors are ``ValueError`` (the
caller names the stream).
"""

from __future__ import annotations

import bisect

import numpy as np

#: Neighbours remembered per vertex (most recent first; older ones are overwritten).
RING = 8
#: Most candidates a corner's list holds.
MAX_CANDIDATES = 12
#: A corner's candidates exclude the cell's first corner and its last EXCL_TAIL earlier ones;
#: at most CELL_SCAN corners of each previous cell are candidates.
EXCL_TAIL = 7
CELL_SCAN = 8
#: Candidate classes (context of the "is it this one?" bit).
(CLS_CLOSE, CLS_OPEN_AFTER, CLS_OPEN_BEFORE, CLS_NEAR_PREV, CLS_NEAR_FIRST, CLS_CELL1, CLS_CELL2,
 CLS_CELL_OPEN) = range(8)
N_CLASSES = 8
#: Half-edge flags of a ring entry u of vertex a: a -> u seen, u -> a seen.
OUT, IN = 1, 2
#: Corner roles: first corner of its cell, a middle one, the last one.
N_ROLES = 3
#: Escapes of a corner not in its list: a new vertex as a difference from the previous new
#: vertex + 1, from the largest vertex seen + 1 or from the anchor; a seen vertex as the distance
#: back to its latest corner or a difference from the anchor (the cell's first corner, or for
#: a first corner the previous corner).
NEW_NEXT, NEW_MAX, NEW_ANCHOR, SEEN_REF, SEEN_ANCHOR = range(5)
N_ESCAPES = 5
_PROB_BITS = 12
_PROB_INIT = 1 << (_PROB_BITS - 1)
_MOVE = 4
_TOP = 1 << 24
_MASK32 = 0xFFFFFFFF
#: Probabilities of one integer context: 33 unary length bits, then 4 per length for the two
#: leading mantissa bits (a 2-level tree).
_INT_LEN = 33
_INT_SIZE = _INT_LEN + 4 * _INT_LEN
#: Integer contexts: one per escape and role.
_N_INT_CTX = N_ESCAPES * N_ROLES
#: Most anchors of a corner: the cell's earlier corners, then the previous cell's (latest first).
MAX_ANCHORS = 4
#: Probability layout (one flat table): candidate bits, escape-kind bits, then the integers.
_P_CAND = 0
_N_CAND = N_CLASSES * 4 * N_ROLES * 3
_P_ESC = _P_CAND + _N_CAND
_N_ESC = 2 * N_ROLES * 4
_P_ANC = _P_ESC + _N_ESC
_N_ANC = 2 * N_ROLES * 4
_P_INT = _P_ANC + _N_ANC
N_PROBS = _P_INT + _N_INT_CTX * _INT_SIZE
#: Method 5: the candidate bits' probabilities in _N_AGE * 2 copies, one per (candidate vertex
#: live or not, cells since its latest corner capped at _N_AGE - 1), after the table (where
#: method 5 leaves method 4's own candidate probabilities unused).
_N_AGE = 5
_P_CAND5 = N_PROBS
N_PROBS5 = _P_CAND5 + 2 * _N_AGE * _N_CAND
_METHODS = (3, 4, 5)


class _Encoder:
    """LZMA-style binary range encoder."""

    def __init__(self) -> None:
        self.low, self.range, self.cache, self.cache_size = 0, _MASK32, 0, 1
        self.out = bytearray()

    def _shift_low(self) -> None:
        if self.low < 0xFF000000 or self.low >= 1 << 32:
            carry = self.low >> 32
            temp = self.cache
            while True:
                self.out.append((temp + carry) & 0xFF)
                temp = 0xFF
                self.cache_size -= 1
                if not self.cache_size:
                    break
            self.cache = (self.low >> 24) & 0xFF
        self.cache_size += 1
        self.low = (self.low & 0x00FFFFFF) << 8

    def bit(self, probs: list[int], i: int, b: int) -> None:
        p = probs[i]
        bound = (self.range >> _PROB_BITS) * p
        if b:
            self.low += bound
            self.range -= bound
            probs[i] = p - (p >> _MOVE)
        else:
            self.range = bound
            probs[i] = p + (((1 << _PROB_BITS) - p) >> _MOVE)
        while self.range < _TOP:
            self.range = (self.range << 8) & _MASK32
            self._shift_low()

    def direct(self, value: int, n: int) -> None:
        for k in range(n - 1, -1, -1):
            self.range >>= 1
            if (value >> k) & 1:
                self.low += self.range
            while self.range < _TOP:
                self.range = (self.range << 8) & _MASK32
                self._shift_low()

    def finish(self) -> bytes:
        for _ in range(5):
            self._shift_low()
        return bytes(self.out)


class _Decoder:
    """The matching decoder; reading past the end yields zero bytes (the caller refuses the
    string at the corner that did so: a valid string is read exactly to its end, which
    :meth:`finish` checks)."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos, self.range = data, 0, _MASK32
        self.code = 0
        for _ in range(5):
            self.code = ((self.code << 8) | self._byte()) & _MASK32

    def _byte(self) -> int:
        p = self.pos
        self.pos += 1
        return self.data[p] if p < len(self.data) else 0

    def bit(self, probs: list[int], i: int) -> int:
        p = probs[i]
        bound = (self.range >> _PROB_BITS) * p
        if self.code < bound:
            self.range = bound
            probs[i] = p + (((1 << _PROB_BITS) - p) >> _MOVE)
            b = 0
        else:
            self.code -= bound
            self.range -= bound
            probs[i] = p - (p >> _MOVE)
            b = 1
        while self.range < _TOP:
            self.range = (self.range << 8) & _MASK32
            self.code = ((self.code << 8) | self._byte()) & _MASK32
        return b

    def direct(self, n: int) -> int:
        v = 0
        for _ in range(n):
            self.range >>= 1
            b = 1 if self.code >= self.range else 0
            if b:
                self.code -= self.range
            v = (v << 1) | b
            while self.range < _TOP:
                self.range = (self.range << 8) & _MASK32
                self.code = ((self.code << 8) | self._byte()) & _MASK32
        return v

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise ValueError("adaptive connectivity data has the wrong length")


def _put_uint(enc: _Encoder, probs: list[int], ctx: int, x: int) -> None:
    """``x`` (0 .. 2**32 - 2) as its bit length (unary, adaptive) and mantissa bits (the two
    leading ones adaptive, the rest direct)."""
    base = _P_INT + ctx * _INT_SIZE
    y = x + 1
    nb = y.bit_length() - 1
    for i in range(nb):
        enc.bit(probs, base + i, 1)
    if nb < _INT_LEN - 1:
        enc.bit(probs, base + nb, 0)
    tree = base + _INT_LEN + 4 * nb
    node = 1
    for k in range(nb - 1, max(nb - 2, 0) - 1, -1):
        b = (y >> k) & 1
        enc.bit(probs, tree + node, b)
        node = 2 * node + b
    if nb > 2:
        enc.direct(y & ((1 << (nb - 2)) - 1), nb - 2)


def _get_uint(dec: _Decoder, probs: list[int], ctx: int) -> int:
    base = _P_INT + ctx * _INT_SIZE
    nb = 0
    while nb < _INT_LEN - 1 and dec.bit(probs, base + nb):
        nb += 1
    tree = base + _INT_LEN + 4 * nb
    node = 1
    y = 1
    for _ in range(min(nb, 2)):
        b = dec.bit(probs, tree + node)
        node = 2 * node + b
        y = 2 * y + b
    if nb > 2:
        y = (y << (nb - 2)) | dec.direct(nb - 2)
    return y - 1


def _zigzag(x: int) -> int:
    return 2 * x if x >= 0 else -2 * x - 1


def _unzigzag(z: int) -> int:
    return z >> 1 if not z & 1 else -((z + 1) >> 1)


def _ilog16(x: int) -> int:
    """log2(x) in 1/16 bits, integer-only (linear between powers of two): the encoder's cost
    estimates must not depend on a machine's floating point."""
    e = x.bit_length() - 1
    return 16 * e + (((x - (1 << e)) << 4) >> e)


def _bit_cost(p: int, b: int) -> int:
    """Estimated cost in 1/16 bits of coding ``b`` with probability-of-zero ``p``."""
    return _ilog16(1 << _PROB_BITS) - _ilog16((1 << _PROB_BITS) - p if b else p)


def _uint_cost(probs: list[int], ctx: int, x: int) -> int:
    """Estimated cost of :func:`_put_uint` (1/16 bits), probabilities left as they are."""
    base = _P_INT + ctx * _INT_SIZE
    y = x + 1
    nb = y.bit_length() - 1
    c = sum(_bit_cost(probs[base + i], 1) for i in range(nb))
    if nb < _INT_LEN - 1:
        c += _bit_cost(probs[base + nb], 0)
    tree = base + _INT_LEN + 4 * nb
    node = 1
    for k in range(nb - 1, max(nb - 2, 0) - 1, -1):
        b = (y >> k) & 1
        c += _bit_cost(probs[tree + node], b)
        node = 2 * node + b
    return c + 16 * max(nb - 2, 0)


class _Rings:
    """Each vertex's last RING neighbours (most recent first) with their half-edge flags."""

    def __init__(self, n_vertices: int) -> None:
        # lists of [u, flags], oldest first; None until the vertex's first edge (a section's
        # V comes from its head: no per-vertex object before the data shows the vertex)
        self.nbr: list[list[list[int]] | None] = [None] * n_vertices
        self.written = [0] * n_vertices

    def add(self, a: int, u: int, flag: int) -> None:
        ring = self.nbr[a]
        if ring is None:
            ring = self.nbr[a] = []
        for e in ring:
            if e[0] == u:
                e[1] |= flag
                return
        if len(ring) < RING:
            ring.append([u, flag])
        else:  # overwrite the oldest slot (the C ring's write pointer)
            ring[self.written[a] % RING] = [u, flag]
        self.written[a] += 1

    def recent(self, a: int) -> list[list[int]]:
        ring = self.nbr[a] or []
        w = self.written[a]
        if w <= RING:
            return ring[::-1]
        return [ring[(w - 1 - t) % RING] for t in range(RING)]

    def flags(self, a: int, u: int) -> int:
        for e in self.nbr[a] or ():
            if e[0] == u:
                return e[1]
        return 0


def _register(rings: _Rings, cell: list[int], tetra: bool) -> None:
    """The cell's edges into the rings: its cycle's half-edges, or (tetrahedra) all 6 pairs."""
    k = len(cell)
    if tetra:
        pairs = [(cell[a], cell[b]) for a in range(4) for b in range(a + 1, 4)]
    elif k == 2:
        pairs = [(cell[0], cell[1])]
    else:
        pairs = [(cell[q], cell[(q + 1) % k]) for q in range(k)]
    for a, b in pairs:
        if a != b:
            rings.add(a, b, OUT)
            rings.add(b, a, IN)


def _candidates(rings: _Rings, cur: list[int], k: int, tetra: bool,
                cell1: list[int], cell2: list[int]) -> list[tuple[int, int]]:
    """``[(vertex, class)]`` for the next corner of a cell whose first corners are ``cur``."""
    out: list[tuple[int, int]] = []
    q = len(cur)
    # excluded: the cell's first corner and its last EXCL_TAIL earlier ones (bounded work per
    # corner even for a polygon of millions of corners)
    used = set(cur[:1] + cur[max(1, q - EXCL_TAIL):])

    def push(u: int, cls: int) -> None:
        if u not in used and len(out) < MAX_CANDIDATES:
            used.add(u)
            out.append((u, cls))

    if q:
        a, first = cur[-1], cur[0]
        prev_ring = rings.recent(a)
        if tetra:
            if q >= 2:
                for u, _ in prev_ring:
                    if rings.flags(first, u):
                        push(u, CLS_CLOSE)
        else:
            last = q == k - 1
            if last and q >= 2:
                for u, f in prev_ring:
                    if f & IN and not f & OUT and (rings.flags(first, u) & (OUT | IN)) == OUT:
                        push(u, CLS_CLOSE)
            for u, f in prev_ring:
                if f & IN and not f & OUT:
                    push(u, CLS_OPEN_AFTER)
            if last and q >= 2:
                for u, f in rings.recent(first):
                    if f & OUT and not f & IN:
                        push(u, CLS_OPEN_BEFORE)
        for u, _ in prev_ring:
            push(u, CLS_NEAR_PREV)
        if q >= 2:
            for u, _ in rings.recent(first):
                push(u, CLS_NEAR_FIRST)
    for u in cell1[:CELL_SCAN]:
        push(u, CLS_CELL1)
    for u in cell2[:CELL_SCAN]:
        push(u, CLS_CELL2)
    # the open edges (one half-edge seen) of those corners lead to the region's boundary
    for w in cell1[:CELL_SCAN] + cell2[:CELL_SCAN]:
        for u, f in rings.recent(w):
            if (f & (IN | OUT)) in (IN, OUT):
                push(u, CLS_CELL_OPEN)
    return out


def _anchors(cur: list[int], cell1: list[int]) -> list[int]:
    """Vertices an escaped corner may be a difference from: the cell's earlier corners, then
    the previous cell's, latest first (none at the very first corner: the value 0)."""
    out = (cur[::-1] + cell1[::-1])[:MAX_ANCHORS]
    return out or [0]


def _anchor_bits(n: int, t: int, base: int) -> list[tuple[int, int]]:
    """Selector bits of anchor ``t`` of ``n``: truncated unary (1 = this one)."""
    return [(base + s, int(s == t)) for s in range(min(t + 1, n - 1))]


def _role(q: int, k: int) -> int:
    return 0 if q == 0 else (2 if q == k - 1 else 1)


def _cand_index(cls: int, t: int, role: int, state: int) -> int:
    """Probability of "candidate t is it"; ``state``: how the previous corner was coded (0 an
    escape, 1 its first candidate, 2 a later one)."""
    return _P_CAND + ((cls * 4 + min(t, 3)) * N_ROLES + role) * 3 + state


def _cand_index5(cls: int, t: int, role: int, state: int, live: bool, last_cell: int, i: int) -> int:
    """Method 5's: also by the candidate's liveness and its age in cell ``i``, the cells since
    ``last_cell``, the last earlier cell with a corner at it (-1: none, a polygon's own earlier
    corner; age _N_AGE - 1)."""
    age = _N_AGE - 1 if last_cell < 0 else min(i - last_cell, _N_AGE - 1)
    return _P_CAND5 + (2 * age + live) * _N_CAND + _cand_index(cls, t, role, state)


class _Ranks:
    """Method 4: the unseen vertices and the live ones (a ring entry with one flag, an open
    edge), as sorted lists; a "new" or anchored escape is a step through one of them, and a
    distance row a recency rank: the seen vertices by latest corner, the live ones first, most
    recent first (docs/format-topology.md §4.6), kept as two sorted lists of latest corners."""

    def __init__(self, n_vertices: int) -> None:
        self.unseen = list(range(n_vertices))
        self.live: list[int] = []
        self.seen = [False] * n_vertices
        self.is_live = [False] * n_vertices
        self.latest = [-1] * n_vertices
        self.by_corner: tuple[list[int], list[int]] = ([], [])  # latest corners: not live, live

    def saw(self, v: int, p: int) -> None:
        """Corner ``p`` (the latest so far) is vertex ``v``."""
        lst = self.by_corner[self.is_live[v]]
        if self.latest[v] >= 0:
            lst.pop(bisect.bisect_left(lst, self.latest[v]))
        lst.append(p)
        self.latest[v] = p
        if not self.seen[v]:
            self.seen[v] = True
            self.unseen.pop(bisect.bisect_left(self.unseen, v))

    def recency(self, v: int) -> int:
        """The recency rank of seen vertex ``v``."""
        dead, live = self.by_corner
        if self.is_live[v]:
            return len(live) - bisect.bisect_right(live, self.latest[v])
        return len(live) + len(dead) - bisect.bisect_right(dead, self.latest[v])

    def corner_of_rank(self, r: int) -> int:
        """The latest corner of the vertex of recency rank ``r``; ValueError if there is none."""
        for lst in reversed(self.by_corner):  # the live ones first
            if r < len(lst):
                return lst[len(lst) - 1 - r]
            r -= len(lst)
        raise ValueError("adaptive connectivity ranks past its seen vertices")

    def cell_done(self, rings: _Rings, cell: list[int]) -> None:
        for u in cell:  # only these vertices' rings changed
            now = any((f & (IN | OUT)) in (IN, OUT) for _, f in rings.nbr[u] or ())
            if now != self.is_live[u]:
                self.is_live[u] = now
                if now:
                    bisect.insort(self.live, u)
                else:
                    self.live.pop(bisect.bisect_left(self.live, u))
                src, dst = self.by_corner[not now], self.by_corner[now]  # its latest corner moves
                src.pop(bisect.bisect_left(src, self.latest[u]))
                bisect.insort(dst, self.latest[u])


def _rank_of(members: list[int], b: int, v: int) -> int:
    """The step from ``b`` to member ``v != b``: s >= 0 for the (s + 1)-th member above b, s < 0
    for the (-s)-th below."""
    if v > b:
        return bisect.bisect_left(members, v) - bisect.bisect_right(members, b)
    return -(bisect.bisect_left(members, b) - bisect.bisect_left(members, v))


def _rank_step(members: list[int], b: int, s: int) -> int:
    """The member ``s`` steps from ``b`` (inverse of :func:`_rank_of`); ValueError if none."""
    k = bisect.bisect_right(members, b) + s if s >= 0 else bisect.bisect_left(members, b) + s
    if not 0 <= k < len(members):
        raise ValueError("adaptive connectivity steps past its vertex set")
    return members[k]


def _cells_of(flat: list[int], start: list[int]) -> list[list[int]]:
    return [flat[start[i] : start[i + 1]] for i in range(len(start) - 1)]


def encode(flat: np.ndarray, start: np.ndarray, n_vertices: int, tetra: bool, method: int = 3) -> bytes:
    """Range-coded corners of the cells ``flat[start[i]:start[i+1]]`` (vertices < n_vertices);
    ``method`` 3, 4 (escapes as steps through the unseen / live vertices) or 5 (method 4 with
    candidate bits also in the context of the candidate's liveness and age)."""
    if method not in _METHODS:
        raise ValueError("unknown adaptive method")
    ranks = _Ranks(n_vertices) if method >= 4 else None
    by_age = method == 5
    last_cell = [-1] * n_vertices
    flat_l = [int(v) for v in flat]
    start_l = [int(s) for s in start]
    probs = [_PROB_INIT] * (N_PROBS5 if by_age else N_PROBS)
    enc = _Encoder()
    rings = _Rings(n_vertices)
    last_seen = [-1] * n_vertices
    max_seen = prev_new = -1
    state = 0
    cells = _cells_of(flat_l, start_l)
    for i, cell in enumerate(cells):
        k = len(cell)
        base = start_l[i]
        cell1 = cells[i - 1] if i >= 1 else []
        cell2 = cells[i - 2] if i >= 2 else []
        for q, v in enumerate(cell):
            pos = base + q
            role = _role(q, k)
            cand = _candidates(rings, cell[:q], k, tetra, cell1, cell2)
            hit = -1
            for t, (u, cls) in enumerate(cand):
                is_it = u == v
                ix = (_cand_index5(cls, t, role, state, ranks.is_live[u], last_cell[u], i) if by_age
                      else _cand_index(cls, t, role, state))
                enc.bit(probs, ix, int(is_it))
                if is_it:
                    hit = t
                    break
            state = 0 if hit < 0 else (1 if hit == 0 else 2)
            if hit < 0:
                esc = _P_ESC + (role * 2 + (1 if cand else 0)) * 4
                anchors = _anchors(cell[:q], cell1)
                if last_seen[v] < 0:
                    anc = _P_ANC + role * 8
                    if ranks:
                        x_next, x_max = _rank_of(ranks.unseen, prev_new, v), _rank_of(ranks.unseen, max_seen, v)
                    else:
                        x_next, x_max = v - prev_new - 1, v - max_seen - 1
                    options = [(NEW_NEXT, _zigzag(x_next), [(esc + 1, 0)]),
                               (NEW_MAX, _zigzag(x_max), [(esc + 1, 1), (esc + 2, 0)])]
                    options += [(NEW_ANCHOR, _zigzag(_rank_of(ranks.unseen, a, v) if ranks else v - a),
                                 [(esc + 1, 1), (esc + 2, 1)] + _anchor_bits(len(anchors), t, anc))
                                for t, a in enumerate(anchors) if not ranks or a != v]
                    enc.bit(probs, esc, 0)
                    prev_new = v
                else:
                    anc = _P_ANC + role * 8 + 4
                    back = ranks.recency(v) if ranks else pos - last_seen[v] - 1
                    options = [(SEEN_REF, back, [(esc + 3, 0)])]
                    options += [(SEEN_ANCHOR, _zigzag(_rank_of(ranks.live, a, v) if ranks else v - a),
                                 [(esc + 3, 1)] + _anchor_bits(len(anchors), t, anc))
                                for t, a in enumerate(anchors) if not ranks or (ranks.is_live[v] and a != v)]
                    enc.bit(probs, esc, 1)
                costs = [sum(_bit_cost(probs[i], b) for i, b in sel) + _uint_cost(probs, e * N_ROLES + role, x)
                         for e, x, sel in options]
                e, x, sel = options[costs.index(min(costs))]
                for ix, b in sel:
                    enc.bit(probs, ix, b)
                _put_uint(enc, probs, e * N_ROLES + role, x)
            last_seen[v] = pos
            max_seen = max(max_seen, v)
            if ranks:
                ranks.saw(v, pos)
        _register(rings, cell, tetra)
        if ranks:
            ranks.cell_done(rings, cell)
        for u in cell:
            last_cell[u] = i
    return enc.finish()


def _read_anchor(dec: _Decoder, probs: list[int], anchors: list[int], base: int) -> int:
    for t in range(len(anchors) - 1):
        if dec.bit(probs, base + t):
            return anchors[t]
    return anchors[-1]


def decode(data: bytes, start: np.ndarray, n_vertices: int, tetra: bool, method: int = 3) -> np.ndarray:
    """The flat int64 corners coded by :func:`encode` with ``method`` (``start``: cell starts +
    total, checked by the caller); ``ValueError`` on corrupt data."""
    if method not in _METHODS:
        raise ValueError("unknown adaptive method")
    ranks = _Ranks(n_vertices) if method >= 4 else None
    by_age = method == 5
    last_cell = [-1] * n_vertices
    start_l = np.asarray(start, np.int64).tolist()
    n = start_l[-1]
    flat = [0] * n
    probs = [_PROB_INIT] * (N_PROBS5 if by_age else N_PROBS)
    dec = _Decoder(data)
    n_data = len(data)
    rings = _Rings(n_vertices)
    max_seen = prev_new = -1
    state = 0
    for i in range(len(start_l) - 1):
        base, k = start_l[i], start_l[i + 1] - start_l[i]
        cell1 = flat[start_l[i - 1] : base] if i >= 1 else []
        cell2 = flat[start_l[i - 2] : start_l[i - 1]] if i >= 2 else []
        for q in range(k):
            pos = base + q
            role = _role(q, k)
            cur = flat[base:pos]
            cand = _candidates(rings, cur, k, tetra, cell1, cell2)
            v = hit = -1
            for t, (u, cls) in enumerate(cand):
                ix = (_cand_index5(cls, t, role, state, ranks.is_live[u], last_cell[u], i) if by_age
                      else _cand_index(cls, t, role, state))
                if dec.bit(probs, ix):
                    v, hit = u, t
                    break
            state = 0 if hit < 0 else (1 if hit == 0 else 2)
            if v < 0:
                esc = _P_ESC + (role * 2 + (1 if cand else 0)) * 4
                anchors = _anchors(cur, cell1)
                if not dec.bit(probs, esc):
                    if not dec.bit(probs, esc + 1):
                        b, off, e = prev_new, 1, NEW_NEXT
                    elif not dec.bit(probs, esc + 2):
                        b, off, e = max_seen, 1, NEW_MAX
                    else:
                        b, off, e = _read_anchor(dec, probs, anchors, _P_ANC + role * 8), 0, NEW_ANCHOR
                    z = _unzigzag(_get_uint(dec, probs, e * N_ROLES + role))
                    v = _rank_step(ranks.unseen, b, z) if ranks else b + off + z
                    prev_new = v
                elif not dec.bit(probs, esc + 3):
                    dist = _get_uint(dec, probs, SEEN_REF * N_ROLES + role)
                    if ranks:
                        v = flat[ranks.corner_of_rank(dist)]
                    elif dist >= pos:
                        raise ValueError("adaptive connectivity refers before the first corner")
                    else:
                        v = flat[pos - dist - 1]
                else:
                    a = _read_anchor(dec, probs, anchors, _P_ANC + role * 8 + 4)
                    z = _unzigzag(_get_uint(dec, probs, SEEN_ANCHOR * N_ROLES + role))
                    v = _rank_step(ranks.live, a, z) if ranks else a + z
                if not 0 <= v < n_vertices:
                    raise ValueError("adaptive connectivity has an out-of-range vertex")
            flat[pos] = v
            max_seen = max(max_seen, v)
            if ranks:
                ranks.saw(v, pos)
            if dec.pos > n_data:  # a valid string is read exactly to its end (section 4.1)
                raise ValueError("adaptive connectivity data is truncated")
        _register(rings, flat[base : base + k], tetra)
        if ranks:
            ranks.cell_done(rings, flat[base : base + k])
        for u in flat[base : base + k]:
            last_cell[u] = i
    dec.finish()
    return np.array(flat, np.int64)
