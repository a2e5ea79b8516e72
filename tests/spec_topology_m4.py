"""An independent reader of the topology section's methods 3, 4 and 5 (docs/format-topology.md
§4, §4.6, §4.7), written from that page alone: it imports nothing from vcm.

``method4_cells(data, nv, sizes, tetra)`` decodes a method-4 body (the bytes after the head and,
for polygons, the sizes block) to the flat corner array; ``adaptive_cells(..., method=3)`` a
method-3 one. tests/spec_reader.py reads the head; for method 4 it hands the body here, exactly
as it hands a method-3 body to its own ``adaptive_cells``. Slow and plain on purpose: lists, a
dict of probabilities keyed by what they mean, sorted lists for the two sets of §4.6, and the
recency order sorted afresh at each distance row.
"""

from __future__ import annotations

import bisect

import numpy as np

RING, MAX_CAND, MAX_ANCHORS, CELL_SCAN, EXCL_TAIL = 8, 12, 4, 8, 7
OUT, IN = 1, 2
CLOSE, OPEN_AFTER, OPEN_BEFORE, NEAR_PREV, NEAR_FIRST, CELL1, CELL2, CELL_OPEN = range(8)


class _Bits:
    """§4.1: LZMA's binary range decoder, 12-bit probabilities (start 2048), shift 4."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos, self.range, self.code = data, 0, 0xFFFFFFFF, 0
        self.probs: dict = {}
        for _ in range(5):
            self.code = ((self.code << 8) | self._byte()) & 0xFFFFFFFF

    def _byte(self) -> int:
        self.pos += 1
        return self.data[self.pos - 1] if self.pos <= len(self.data) else 0

    def _norm(self) -> None:
        while self.range < 1 << 24:
            self.range = (self.range << 8) & 0xFFFFFFFF
            self.code = ((self.code << 8) | self._byte()) & 0xFFFFFFFF

    def bit(self, key) -> int:
        p = self.probs.get(key, 2048)
        bound = (self.range >> 12) * p
        if self.code < bound:
            self.range = bound
            self.probs[key] = p + ((4096 - p) >> 4)
            b = 0
        else:
            self.code -= bound
            self.range -= bound
            self.probs[key] = p - (p >> 4)
            b = 1
        self._norm()
        return b

    def direct(self) -> int:
        self.range >>= 1
        b = int(self.code >= self.range)
        if b:
            self.code -= self.range
        self._norm()
        return b

    def uint(self, ctx) -> int:
        b = 0
        while b < 32 and self.bit(("L", ctx, b)):
            b += 1
        y = 1
        if b >= 1:
            first = self.bit(("M", ctx, b, 1))
            y = 2 | first
            if b >= 2:
                y = (y << 1) | self.bit(("M", ctx, b, 2 + first))
                for _ in range(b - 2):
                    y = (y << 1) | self.direct()
        return y - 1

    def sint(self, ctx) -> int:
        z = self.uint(ctx)
        return z >> 1 if z % 2 == 0 else -(z >> 1) - 1


class _Rings:
    """§4.2: up to RING neighbours per vertex in cyclic insertion slots, with OUT / IN flags."""

    def __init__(self, nv: int) -> None:
        self.u = [[0] * RING for _ in range(nv)]
        self.f = [[0] * RING for _ in range(nv)]
        self.n = [0] * nv

    def add(self, a: int, u: int, flag: int) -> None:
        for s in range(min(self.n[a], RING)):
            if self.u[a][s] == u:
                self.f[a][s] |= flag
                return
        s = self.n[a] % RING
        self.u[a][s], self.f[a][s] = u, flag
        self.n[a] += 1

    def recent(self, a: int) -> list[tuple[int, int]]:
        n = self.n[a]
        return [(self.u[a][s % RING], self.f[a][s % RING]) for s in range(n - 1, n - 1 - min(n, RING), -1)]

    def flags(self, a: int, u: int) -> int:
        return next((f for w, f in self.recent(a) if w == u), 0)


def _pairs(cell: list[int], tetra: bool) -> list[tuple[int, int]]:
    k = len(cell)
    if tetra:
        return [(cell[a], cell[b]) for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))]
    if k == 2:
        return [(cell[0], cell[1])]
    return [(cell[q], cell[(q + 1) % k]) for q in range(k)]


def _candidates(rings: _Rings, cur: list[int], k: int, tetra: bool, cell1: list[int],
                cell2: list[int]) -> list[tuple[int, int]]:
    """§4.3, step by step."""
    q = len(cur)
    excluded = set(cur[:1]) | set(cur[max(1, q - 7) : q])
    out: list[tuple[int, int]] = []

    def put(u: int, cls: int) -> None:
        if len(out) < MAX_CAND and u not in excluded and all(u != w for w, _ in out):
            out.append((u, cls))

    if q >= 1:
        a, f = cur[q - 1], cur[0]
        ring_a, ring_f = rings.recent(a), rings.recent(f)
        last = q == k - 1
        if tetra:
            if q >= 2:
                for u, _ in ring_a:
                    if rings.flags(f, u):
                        put(u, CLOSE)
        else:
            if last and q >= 2:
                for u, fl in ring_a:
                    if fl & IN and not fl & OUT and rings.flags(f, u) == OUT:
                        put(u, CLOSE)
            for u, fl in ring_a:
                if fl & IN and not fl & OUT:
                    put(u, OPEN_AFTER)
            if last and q >= 2:
                for u, fl in ring_f:
                    if fl & OUT and not fl & IN:
                        put(u, OPEN_BEFORE)
        for u, _ in ring_a:
            put(u, NEAR_PREV)
        if q >= 2:
            for u, _ in ring_f:
                put(u, NEAR_FIRST)
    for u in cell1[:CELL_SCAN]:
        put(u, CELL1)
    for u in cell2[:CELL_SCAN]:
        put(u, CELL2)
    for w in cell1[:CELL_SCAN] + cell2[:CELL_SCAN]:
        for u, fl in rings.recent(w):
            if fl in (IN, OUT):
                put(u, CELL_OPEN)
    return out


def _step(members: list[int], b: int, s: int) -> int:
    """§4.6: the member s steps from b (s >= 0: the (s+1)-th above, s < 0: the (-s)-th below)."""
    above = [m for m in members[bisect.bisect_right(members, b) :]]
    below = members[: bisect.bisect_left(members, b)]
    if s >= 0:
        assert s < len(above), "step past the set"
        return above[s]
    assert -s <= len(below), "step past the set"
    return below[s]


def adaptive_cells(data: bytes, nv: int, sizes: list[int], tetra: bool, method: int = 4) -> np.ndarray:
    """§4 (method 3), §4.6 (method 4) or §4.7 (method 5): the flat corners of cells of ``sizes``
    corners each."""
    assert method in (3, 4, 5), "unknown method"
    rc, rings = _Bits(data), _Rings(nv)
    flat: list[int] = []
    cells: list[list[int]] = []
    unseen = list(range(nv))
    live: list[int] = []
    latest: dict[int, int] = {}  # seen vertex -> its latest corner
    last_cell: dict[int, int] = {}  # vertex -> the last finished cell with a corner at it (§4.7)
    max_seen = prev_new = -1
    state = 0
    for i, k in enumerate(sizes):
        cell1 = cells[i - 1] if i >= 1 else []
        cell2 = cells[i - 2] if i >= 2 else []
        cur: list[int] = []
        for q in range(k):
            p = len(flat)
            role = 0 if q == 0 else (2 if q == k - 1 else 1)
            cand = _candidates(rings, cur, k, tetra, cell1, cell2)
            v = -1
            for t, (u, cls) in enumerate(cand):
                key = ("cand", cls, min(t, 3), role, state)
                if method == 5:  # §4.7: also by the candidate's liveness and age
                    key += (u in live, min(i - last_cell[u], 4) if u in last_cell else 4)
                if rc.bit(key):
                    v, state = u, (1 if t == 0 else 2)
                    break
            if v < 0:
                state = 0
                nonempty = int(bool(cand))
                anchors = (cur[::-1] + cell1[::-1])[:MAX_ANCHORS] or [0]

                def esc(j: int, _role=role, _nonempty=nonempty) -> int:
                    return rc.bit(("esc", _role, _nonempty, j))

                def anchor(seen: int, _anchors=anchors, _role=role) -> int:
                    for t in range(len(_anchors) - 1):
                        if rc.bit(("anchor", _role, seen, t)):
                            return _anchors[t]
                    return _anchors[-1]

                if not esc(0):
                    if not esc(1):
                        base, e, off = prev_new, 0, 1
                    elif not esc(2):
                        base, e, off = max_seen, 1, 1
                    else:
                        base, e, off = anchor(0), 2, 0
                    z = rc.sint((e, role))
                    v = _step(unseen, base, z) if method >= 4 else base + off + z
                    prev_new = v
                elif not esc(3):
                    d = rc.uint((3, role))
                    if method >= 4:  # §4.6: recency order, live first, latest corner first
                        live_now = set(live)
                        order = sorted(latest, key=lambda u: (u not in live_now, -latest[u]))
                        assert d < len(order), "rank past the seen vertices"
                        v = order[d]
                    else:
                        assert d < p, "distance before the first corner"
                        v = flat[p - d - 1]
                else:
                    a = anchor(1)
                    z = rc.sint((4, role))
                    v = _step(live, a, z) if method >= 4 else a + z
                assert 0 <= v < nv, "escaped vertex out of range"
            assert rc.pos <= len(data), "coded string read past its end"  # §4.1: 0 bytes of slack
            flat.append(v)
            cur.append(v)
            latest[v] = p
            max_seen = max(max_seen, v)
            j = bisect.bisect_left(unseen, v)
            if j < len(unseen) and unseen[j] == v:
                unseen.pop(j)
        cells.append(cur)
        for u in cur:
            last_cell[u] = i
        for a, b in _pairs(cur, tetra):
            if a != b:
                rings.add(a, b, OUT)
                rings.add(b, a, IN)
        for u in set(cur):  # §4.6: liveness after the cell, for its vertices
            is_live = any(fl in (IN, OUT) for _, fl in rings.recent(u))
            j = bisect.bisect_left(live, u)
            there = j < len(live) and live[j] == u
            if is_live and not there:
                live.insert(j, u)
            elif there and not is_live:
                live.pop(j)
    assert rc.pos == len(data), "coded string not used exactly"
    return np.asarray(flat, np.int64)


def method4_cells(data: bytes, nv: int, sizes: list[int], tetra: bool) -> np.ndarray:
    """§4.6: a method-4 body (what tests/spec_reader.py calls for method byte 4)."""
    return adaptive_cells(data, nv, sizes, tetra, method=4)
