"""A reader of model-free ``.vcm`` version-2 to version-9 streams written from docs/format.md §3 alone.

It imports nothing from ``vcm.codec``: header (§3.1), topology section (§3.2b; and from
docs/format-topology.md the newer codings' head, method 2 and method 3 (§4, the adaptive
coding: ``adaptive_cells``); method 1 through tests/test_connectivity_spec.py's reader, written
from that page too and imported only when a stream carries method 1), chunk index
and trailer (§3.6, §3.7), chunk records and kind byte (§3.3, §3.3.1), integer blocks
(§3.4), the spatial residual with its traversal (§3.3.2, §3.3.3) and version 3's range-coded
kernel blocks (§3.3.4: grid-first, closed-loop, lossless), and version 5's reference chunks
(§3.3.5: held and lag bases from earlier decoded frames), version 6's lossless v2 blocks (§3.3.6:
per-axis decimal grids and exceptions), version 7's warp chunks (§3.3.7:
``warp_chunk``), version 8's rigid pose blocks (§3.3.8: ``rigid_poses``, every value in
Python floats) and version 9's rigid grid-first blocks (§3.3.9: ``rigid_grid``).
tests/test_spec_conformance.py and tests/test_kernels_spec.py check that it decodes vcm's
streams bit for bit, which keeps the spec exact.
"""

from __future__ import annotations

import functools
import lzma
import math
import struct
import zlib

import constriction
import numpy as np
from scipy.sparse import csgraph, csr_matrix

HEAD = struct.Struct("<8sHHI32s32sIIIIIIBBHdd")
THRESHOLDS = [0.25, 0.75, 1.25, 2.0, 3.0, 4.5, 7.0, 11.0, 18.0, 30.0, 60.0]


class Bytes:
    def __init__(self, data: bytes) -> None:
        self.d, self.p = memoryview(data), 0

    def take(self, n: int) -> bytes:
        assert self.p + n <= len(self.d), "truncated"
        out = bytes(self.d[self.p : self.p + n])
        self.p += n
        return out

    def get(self, fmt: str):
        v = struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt)))
        return v if len(v) > 1 else v[0]


class Block:
    """§3.4: one integer block, read in segments with per-symbol contexts."""

    def __init__(self, r: Bytes, n_ctx: int) -> None:
        self.method = r.get("B")
        self.values = None
        model = constriction.stream.model
        if self.method == 4:
            self.const = r.get("i")
        elif self.method == 3:
            z = r.take(r.get("I"))
            self.values = np.frombuffer(zlib.decompress(z), "<i4").astype(np.int64)
            self.pos = 0
        elif self.method in (1, 2):
            assert r.get("I") == n_ctx
            lo, hi = r.get("ii")
            self.loc = np.frombuffer(r.take(2 * n_ctx), "<f2").astype(np.float64)
            self.scale = np.frombuffer(r.take(2 * n_ctx), "<f2").astype(np.float64)
            fam = model.QuantizedLaplace if self.method == 1 else model.QuantizedGaussian
            self.family = fam(lo, hi)  # both bounds inclusive
            words = np.frombuffer(r.take(4 * r.get("I")), "<u4").astype(np.uint32)
            self.coder = constriction.stream.stack.AnsCoder(words)
        elif self.method == 5:
            assert r.get("I") == n_ctx
            meta = [r.get("iH") for _ in range(n_ctx)]
            counts = np.frombuffer(r.take(2 * sum(nb for _, nb in meta)), "<u2").astype(np.float64)
            self.lo, self.models, off = [lo for lo, _ in meta], {}, 0
            for k, (_, nb) in enumerate(meta):
                if nb:
                    h = counts[off : off + nb]
                    self.models[k] = model.Categorical(h / h.sum(), perfect=False)
                    off += nb
            words = np.frombuffer(r.take(4 * r.get("I")), "<u4").astype(np.uint32)
            self.coder = constriction.stream.stack.AnsCoder(words)
        else:
            assert self.method == 0

    def segment(self, ctx: np.ndarray) -> np.ndarray:
        m = ctx.size
        if self.method == 4:
            return np.full(m, self.const, np.int64)
        if self.method == 3:
            out = self.values[self.pos : self.pos + m]
            self.pos += m
            return out
        if self.method in (1, 2):
            return np.asarray(self.coder.decode(self.family, self.loc[ctx], self.scale[ctx]), np.int64)
        out = np.empty(m, np.int64)
        for k in sorted(set(ctx.tolist())):  # context by context, ascending; position order inside
            where = np.flatnonzero(ctx == k)
            out[where] = np.asarray(self.coder.decode(self.models[k], len(where)), np.int64) + self.lo[k]
        return out


def topology_cells(payload: bytes) -> tuple[int, int, np.ndarray, np.ndarray | None]:
    """§3.2b and docs/format-topology.md §1: (kind code, V, flat cells, polygon sizes or None).
    Reads version 2, method 2 (xz), method 3 (adaptive, §4) and method 4 (§4.6) from the spec; method 1 through
    tests/test_connectivity_spec.py's reader (written from the same page)."""
    if payload[0] & 0x80:
        return newer_topology(payload)
    r = Bytes(payload)
    kind, nv, n_cells, n_idx = r.get("BIII")
    sizes = None
    if kind == 3:
        sizes = Block(r, 1).segment(np.zeros(n_cells, np.int64))
        pos = np.arange(n_idx) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    else:
        k = {1: 3, 2: 4, 4: 4, 5: 2}[kind]
        pos = np.tile(np.arange(k), n_cells)
    s = Block(r, 8).segment(np.minimum(pos, 7)) if n_idx else np.zeros(0, np.int64)
    first = np.flatnonzero(pos == 0)
    firsts = np.cumsum(s[first])
    flat = s + firsts[np.cumsum(pos == 0) - 1]
    flat[first] = firsts
    return kind, nv, flat, sizes


def newer_topology(payload: bytes) -> tuple[int, int, np.ndarray, np.ndarray | None]:
    """docs/format-topology.md §1 head, then the body of method 1, 2, 3, 4 or 5 (method 4's and
    5's bodies through tests/spec_topology_m4.py and _m5.py, written from §4.6 and §4.7)."""
    r = Bytes(payload)
    t, method, nv, n_cells, n_idx = r.get("BBIII")
    kind = t & 0x7F
    assert t & 0x80 and kind in (1, 2, 3, 4, 5) and method in (1, 2, 3, 4, 5), "unknown coding"
    assert 0 < n_idx <= 1 << 27 and n_cells <= n_idx, "bad counts"
    if method == 1:
        from test_connectivity_spec import read_section  # noqa: PLC0415  (needs vcm only for its tests)

        kind1, flat, sizes = read_section(payload)
        return kind1, nv, flat, sizes
    sizes = None
    if kind == 3:
        sizes = Block(r, 1).segment(np.zeros(n_cells, np.int64))
        assert sizes.min() >= 3 and int(sizes.sum()) == n_idx, "bad polygon sizes"
        per_cell = sizes.tolist()
    else:
        k = {1: 3, 2: 4, 4: 4, 5: 2}[kind]
        assert n_cells * k == n_idx, "cell count does not match"
        per_cell = [k] * n_cells
    rest = payload[r.p :]
    if method == 2:
        flat = np.frombuffer(lzma.decompress(rest, lzma.FORMAT_XZ), "<i4").astype(np.int64)
        assert flat.size == n_idx
    else:
        assert n_idx <= 1 << 24 and nv <= n_idx + (1 << 16), "method 3 and 4 limits"
        if method == 5:
            from spec_topology_m5 import method5_cells  # noqa: PLC0415  (its own module, from §4.7)

            flat = method5_cells(rest, nv, per_cell, kind == 4)
        elif method == 4:
            from spec_topology_m4 import method4_cells  # noqa: PLC0415  (its own module, from §4.6)

            flat = method4_cells(rest, nv, per_cell, kind == 4)
        else:
            flat = adaptive_cells(rest, nv, per_cell, kind == 4)
    assert flat.size == 0 or 0 <= flat.min() <= flat.max() < nv
    return kind, nv, flat, sizes


def edges_of(kind: int, flat: np.ndarray, sizes: np.ndarray | None) -> np.ndarray:
    if kind == 3:
        starts = np.cumsum(sizes) - sizes
        nxt = np.arange(flat.size) + 1
        last = starts + sizes - 1
        nxt[last] = starts
        e = np.stack([flat, flat[nxt]], 1)
    else:
        k = {1: 3, 2: 4, 4: 4, 5: 2}[kind]
        c = flat.reshape(-1, k)
        if kind == 4:
            pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
        elif kind == 5:
            pairs = [(0, 1)]
        else:
            pairs = [(j, (j + 1) % k) for j in range(k)]
        e = np.concatenate([c[:, [a, b]] for a, b in pairs])
    e = np.sort(e, 1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def prediction_triangles(kind: int, flat: np.ndarray, sizes: np.ndarray | None) -> np.ndarray:
    if kind == 1:
        return flat.reshape(-1, 3)
    if kind == 2:
        c = flat.reshape(-1, 4)
        return np.concatenate([c[:, [0, 1, 2]], c[:, [0, 2, 3]]])
    if kind == 4:
        c = flat.reshape(-1, 4)
        return np.concatenate([c[:, [0, 1, 2]], c[:, [0, 1, 3]], c[:, [0, 2, 3]], c[:, [1, 2, 3]]])
    if kind == 5:
        return np.zeros((0, 3), np.int64)
    tris, start = [], 0
    for n in sizes:
        f = flat[start : start + n]
        tris += [(f[0], f[j], f[j + 1]) for j in range(1, n - 1)]
        start += n
    return np.asarray(tris, np.int64).reshape(-1, 3)


def traversal(nv: int, edges: np.ndarray, tris: np.ndarray):
    """§3.3.2: groups, decoded-neighbour lists and parallelogram rules."""
    nbrs = [[] for _ in range(nv)]
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    adj = csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(nv, nv))
    n_comp, label = csgraph.connected_components(adj, directed=False)
    comps = [np.flatnonzero(label == c) for c in range(n_comp)]  # ascending indices

    def dist(src: int) -> np.ndarray:
        return csgraph.shortest_path(adj, unweighted=True, indices=[src], directed=False)[0]

    seeds = []
    for idx in comps:
        f0 = int(idx[0])
        if n_comp > 64:
            seeds.append(f0)
            continue
        f = int(idx[np.argmax(dist(f0)[idx])])
        df = dist(f)
        g = int(idx[np.argmax(df[idx])])
        dg = dist(g)
        seeds.append(int(idx[np.argmin(np.maximum(df, dg)[idx])]))
    level = csgraph.shortest_path(adj, unweighted=True, indices=seeds, directed=False)
    level = np.atleast_2d(level).min(0).astype(np.int64)
    colour = np.zeros(nv, np.int64)
    for v in range(nv):
        taken = {colour[u] for u in nbrs[v] if u < v and level[u] == level[v]}
        c = 0
        while c in taken:
            c += 1
        colour[v] = c
    key = level * (colour.max() + 1) + colour
    order = sorted(range(nv), key=lambda v: (key[v], v))
    groups, cur = [], []
    for v in order:
        if cur and key[cur[-1]] != key[v]:
            groups.append(cur)
            cur = []
        cur.append(v)
    groups.append(cur)
    decoded = [[u for u in nbrs[v] if key[u] < key[v]] for v in range(nv)]
    opposite: dict[tuple[int, int], list[int]] = {}
    for t in tris:
        for j in range(3):
            v, a, b = t[j], t[(j + 1) % 3], t[(j + 2) % 3]
            opposite.setdefault((min(a, b), max(a, b)), []).append(v)
    rules = [[] for _ in range(nv)]
    for (a, b), corners in opposite.items():
        for i, v in enumerate(corners):
            for j, o in enumerate(corners):
                if i != j and o != v and max(key[a], key[b], key[o]) < key[v]:
                    rules[v].append((a, b, o))
    return groups, decoded, rules


def spatial_block(r: Bytes, n: int, groups, decoded, rules, nv: int, scale: int = 1) -> np.ndarray:
    if n == 0:
        return np.zeros((0, nv, 3), np.int64)
    w = r.get("B")
    blk = Block(r, 39)
    y = np.zeros((nv, n, 3), np.int64)
    res = np.zeros((nv, n, 3), np.int64)

    def rnd(num, den):
        return np.floor(np.asarray(num, np.float64) / np.float64(den) + 0.5).astype(np.int64)

    for g in groups:
        ctx = np.empty((len(g), n, 3), np.int64)
        for i, v in enumerate(g):
            c = len(decoded[v])
            if c == 0:
                ctx[i] = np.arange(3) * 13 + 12
            else:
                m = np.abs(res[decoded[v]]).sum(0) / np.float64(c)
                ctx[i] = np.arange(3) * 13 + np.searchsorted(THRESHOLDS, m, side="right")
        vals = blk.segment(ctx.reshape(-1)).reshape(len(g), n, 3)
        for i, v in enumerate(g):
            c, q = len(decoded[v]), len(rules[v])
            sm = y[decoded[v]].sum(0) if c else np.zeros((n, 3), np.int64)
            if w == 0 or q == 0:
                pred = rnd(sm, c) if c else np.zeros((n, 3), np.int64)
            else:
                sp = sum(y[a] + y[b] - y[o] for a, b, o in rules[v])
                pred = rnd(sp, q) if w == 2 else rnd(q * sm + c * sp, 2 * c * q)
            y[v] = pred + scale * vals[i]
            res[v] = vals[i]
    return y.transpose(1, 0, 2)


class RangeDecoder:
    """§3.3.4: the binary range decoder (32-bit range, 12-bit probabilities of a 0, shift 5)."""

    shift = 5

    def __init__(self, data: bytes) -> None:
        self.d, self.p, self.range, self.code = data, 0, 0xFFFFFFFF, 0
        for _ in range(4):
            self.code = (self.code << 8) | self.byte()

    def byte(self) -> int:
        assert self.p < len(self.d), "range-coded data ends early"
        self.p += 1
        return self.d[self.p - 1]

    def norm(self) -> None:
        while self.range < 1 << 24:
            self.range = (self.range << 8) & 0xFFFFFFFF
            self.code = ((self.code << 8) | self.byte()) & 0xFFFFFFFF

    def bit(self, probs: dict, key) -> int:
        p = probs.get(key, 2048)
        bound = (self.range >> 12) * p
        if self.code < bound:
            self.range, b, p = bound, 0, p + ((4096 - p) >> self.shift)
        else:
            self.code, self.range, b, p = self.code - bound, self.range - bound, 1, p - (p >> self.shift)
        probs[key] = p
        self.norm()
        return b

    def direct(self, c: int) -> int:
        self.range >>= c
        v = self.code // self.range
        assert v < 1 << c, "corrupt direct bits"
        self.code -= v * self.range
        self.norm()
        return v


class LzmaBits(RangeDecoder):
    """docs/format-topology.md §4.1: LZMA's binary range decoder (shift 4) over a byte string."""

    shift = 4

    def __init__(self, data: bytes) -> None:
        self.d, self.p, self.range, self.code = data, 0, 0xFFFFFFFF, 0
        for _ in range(5):
            self.code = ((self.code << 8) | self.byte()) & 0xFFFFFFFF

    def byte(self) -> int:
        self.p += 1  # past the end: 0, and the exact-length check below fails
        return self.d[self.p - 1] if self.p <= len(self.d) else 0

    def direct_bit(self) -> int:  # §4.1: one direct bit (LZMA: range halves, no division)
        self.range >>= 1
        b = int(self.code >= self.range)
        if b:
            self.code -= self.range
        self.norm()
        return b

    def uint(self, probs: dict, ctx: int) -> int:
        b = 0
        while b < 32 and self.bit(probs, ("L", ctx, b)):
            b += 1
        y = 1
        if b >= 1:
            first = self.bit(probs, ("M", ctx, b, 1))
            y = 2 | first
            if b >= 2:
                y = (y << 1) | self.bit(probs, ("M", ctx, b, 2 + first))
                for _ in range(b - 2):
                    y = (y << 1) | self.direct_bit()
        return y - 1

    def sint(self, probs: dict, ctx: int) -> int:
        z = self.uint(probs, ctx)
        return z >> 1 if z % 2 == 0 else -(z >> 1) - 1


RING, OUT, IN = 8, 1, 2
CLOSE, OPEN_AFTER, OPEN_BEFORE, NEAR_PREV, NEAR_FIRST, CELL1, CELL2, CELL_OPEN = range(8)


def _put(cand: list, listed: set, u: int, cls: int) -> None:
    if len(cand) < 12 and u not in listed:
        listed.add(u)
        cand.append((u, cls))


def _anchor(rc: LzmaBits, probs: dict, anchors: list[int], role: int, seen: int) -> int:
    for t in range(len(anchors) - 1):
        if rc.bit(probs, ("anchor", role, seen, t)):
            return anchors[t]
    return anchors[-1]


def _esc(rc: LzmaBits, probs: dict, role: int, nonempty: int, j: int) -> int:
    return rc.bit(probs, ("esc", role, nonempty, j))


def adaptive_cells(data: bytes, nv: int, sizes: list[int], tetra: bool) -> np.ndarray:
    """docs/format-topology.md §4: method 3, the adaptive coding; ``sizes`` the corner count of each cell."""
    rc, probs = LzmaBits(data), {}
    ring_v = [[0] * RING for _ in range(nv)]
    ring_f = [[0] * RING for _ in range(nv)]
    ring_n = [0] * nv

    def ring(a: int) -> list[tuple[int, int]]:  # (u, flags), most recent first
        n = ring_n[a]
        return [(ring_v[a][s % RING], ring_f[a][s % RING]) for s in range(n - 1, n - 1 - min(n, RING), -1)]

    def flags_in(a: int, u: int) -> int:
        return next((f for w, f in ring(a) if w == u), 0)

    def add(a: int, u: int, flag: int) -> None:
        for s in range(min(ring_n[a], RING)):
            if ring_v[a][s] == u:
                ring_f[a][s] |= flag
                return
        s = ring_n[a] % RING
        ring_v[a][s], ring_f[a][s] = u, flag
        ring_n[a] += 1

    out: list[int] = []
    cells: list[list[int]] = []
    max_seen, prev_new, state = -1, -1, 0
    for i, k in enumerate(sizes):
        cell1 = cells[i - 1] if i >= 1 else []
        cell2 = cells[i - 2] if i >= 2 else []
        cur: list[int] = []
        for q in range(k):
            role = 0 if q == 0 else (2 if q == k - 1 else 1)
            cand: list[tuple[int, int]] = []
            listed = set(cur[:1]) | set(cur[max(1, q - 7) : q])  # the excluded, then the listed
            put = functools.partial(_put, cand, listed)
            if q >= 1:
                a, f = cur[q - 1], cur[0]
                ra = ring(a)
                if tetra:
                    if q >= 2:
                        in_f = {w for w, _ in ring(f)}
                        for u, _ in ra:
                            if u in in_f:
                                put(u, CLOSE)
                else:
                    closing = q == k - 1 and q >= 2
                    if closing:
                        for u, fl in ra:
                            if fl == IN and flags_in(f, u) == OUT:
                                put(u, CLOSE)
                    for u, fl in ra:
                        if fl == IN:
                            put(u, OPEN_AFTER)
                    if closing:
                        for u, fl in ring(f):
                            if fl == OUT:
                                put(u, OPEN_BEFORE)
                for u, _ in ra:
                    put(u, NEAR_PREV)
                if q >= 2:
                    for u, _ in ring(f):
                        put(u, NEAR_FIRST)
            for u in cell1[:8]:
                put(u, CELL1)
            for u in cell2[:8]:
                put(u, CELL2)
            for w in cell1[:8] + cell2[:8]:
                for u, fl in ring(w):
                    if fl in (IN, OUT):
                        put(u, CELL_OPEN)
            v = None
            for t, (u, cls) in enumerate(cand):
                if rc.bit(probs, ("cand", cls, min(t, 3), role, state)):
                    v, state = u, (1 if t == 0 else 2)
                    break
            if v is None:
                state, ne = 0, int(bool(cand))
                anchors = (cur[::-1] + cell1[::-1])[:4] or [0]
                anchor = functools.partial(_anchor, rc, probs, anchors, role)
                e = functools.partial(_esc, rc, probs, role, ne)
                p = len(out)
                if not e(0):
                    if not e(1):
                        v = prev_new + 1 + rc.sint(probs, 0 * 3 + role)
                    elif not e(2):
                        v = max_seen + 1 + rc.sint(probs, 1 * 3 + role)
                    else:
                        base = anchor(0)
                        v = base + rc.sint(probs, 2 * 3 + role)
                    prev_new = v
                elif not e(3):
                    d = rc.uint(probs, 3 * 3 + role)
                    assert d < p, "distance back before corner 0"
                    v = out[p - d - 1]
                else:
                    base = anchor(1)
                    v = base + rc.sint(probs, 4 * 3 + role)
                assert 0 <= v < nv, "escaped vertex out of range"
            out.append(v)
            cur.append(v)
            max_seen = max(max_seen, v)
        cells.append(cur)
        pairs = ([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)] if tetra
                 else [(0, 1)] if k == 2 else [(q, (q + 1) % k) for q in range(k)])
        for x, y in pairs:
            a, b = cur[x], cur[y]
            if a != b:
                add(a, b, OUT)
                add(b, a, IN)
    assert rc.p == len(data), "range-coded string not used exactly"
    return np.asarray(out, np.int64)


def kernel_values(data: bytes, n: int, nv: int, order, decoded, rules, w0: int, w1: int,
                  loop_fine: int = 0, split: bool = False) -> np.ndarray:
    """§3.3.4: the values of a kernel block: grid-first field y (loop_fine 0) or the
    closed-loop fine-grid positions (loop_fine = the fine factor). Version 3: one range-coded
    stream; version 4 (split): u32 len_x, u32 len_y, then one stream per axis x, y, z."""
    if split:
        lx, ly = struct.unpack_from("<II", data, 0)
        assert 8 + lx + ly <= len(data), "substream lengths pass the block"
        subs = [data[8 : 8 + lx], data[8 + lx : 8 + lx + ly], data[8 + lx + ly :]]
    else:
        subs = [data]
    coders, probs = [RangeDecoder(d) for d in subs], {}
    out = [[[0] * 3 for _ in range(nv)] for _ in range(n)]
    motion = [[0] * 3 for _ in range(nv)]
    absr = [[0] * 3 for _ in range(nv)]
    prev = [[None] * 3 for _ in range(nv)]
    for t in range(n):
        w = w0 if t == 0 else w1
        field = motion if (loop_fine and t > 0) else out[t]
        for v in order:
            nb, rl = decoded[v], rules[v]
            c, q = len(nb), len(rl)
            for a in range(3):
                pm = (2 * sum(field[u][a] for u in nb) + c) // (2 * c) if c else 0
                pred = 0 if w == 3 else pm
                if w in (1, 2) and q:
                    pp = (2 * sum(field[x][a] + field[y][a] - field[o][a] for x, y, o in rl) + q) // (2 * q)
                    pred = pp if w == 2 else (pm + pp + 1) // 2
                if c == 0:
                    bucket = 47
                else:
                    tq = 4 * sum(absr[u][a] for u in nb) // c
                    L = tq.bit_length() - 1
                    bucket = 0 if tq == 0 else min(46, 1 + 2 * L + ((tq >> (L - 1)) & 1 if L else 0))
                pr = prev[v][a]
                pc = 3 if pr is None else min(abs(pr), 2)
                sc = 0 if not pr else (1 if pr > 0 else 2)
                r = 0
                rc = coders[a if split else 0]
                if rc.bit(probs, ("zero", a, bucket, pc)):
                    neg = rc.bit(probs, ("sign", a, sc))
                    k = 0
                    while k < 48 and rc.bit(probs, ("class", a, bucket, k)):
                        k += 1
                    mag = 1
                    if k:
                        mag = 2 + rc.bit(probs, ("mantissa", a, k))
                        left = k - 1  # bits k-2 .. 0, up to 8 at a time, high first
                        while left > 0:
                            nbits = min(left, 8)
                            left -= nbits
                            mag = (mag << nbits) | rc.direct(nbits)
                    r = -mag if neg else mag
                if loop_fine:
                    base = pred + (out[t - 1][v][a] if t else 0)
                    out[t][v][a] = base + loop_fine * r
                    if t:
                        motion[v][a] = out[t][v][a] - out[t - 1][v][a]
                else:
                    out[t][v][a] = pred + r
                absr[v][a], prev[v][a] = min(abs(r), 1 << 20), r
    assert all(rc.p == len(rc.d) for rc in coders), "range-coded data does not end where its length says"
    return np.asarray(out, np.int64).reshape(n, nv, 3)


def untemporal(y: np.ndarray, tmode: int) -> np.ndarray:
    q = y.copy()
    for t in range(1, len(y)):
        order = min(tmode, t)
        if order == 1:
            q[t] = y[t] + q[t - 1]
        elif order == 2:
            q[t] = y[t] + 2 * q[t - 1] - q[t - 2]
        else:
            q[t] = y[t] + 3 * q[t - 1] - 3 * q[t - 2] + q[t - 3]
    return q


def ordered(x: np.ndarray) -> np.ndarray:
    """§3.3.4's u: a float32's bits as an integer (sign clear: the bits; set: -(b & 0x7FFFFFFF) - 1)."""
    b = np.ascontiguousarray(x, np.float32).view(np.uint32).astype(np.int64)
    return np.where(b & 0x80000000, -(b & 0x7FFFFFFF) - 1, b)


def float_temporal(y: np.ndarray, tmode: int, axes: list[int]) -> np.ndarray:
    """§3.3.6: axes ``axes`` predicted in time in binary64 arithmetic, frame by frame, value by
    value (Python floats): ``u(x[t]) = y[t] + u(float32(p))``."""
    out = np.zeros(y.shape, np.float32)
    for d in axes:
        for t in range(len(y)):
            for v in range(y.shape[1]):
                if t == 0:
                    u = int(y[0, v, d])
                else:
                    a = float(out[t - 1, v, d])
                    o = min(tmode, t)
                    if o == 1:
                        p = a
                    elif o == 2:
                        p = 2.0 * a - float(out[t - 2, v, d])
                    else:
                        p = (3.0 * a - 3.0 * float(out[t - 2, v, d])) + float(out[t - 3, v, d])
                    with np.errstate(over="ignore"):
                        pu = ordered(np.array([p], np.float64).astype(np.float32))[0]
                    u = int(y[t, v, d]) + int(pu)
                assert -(1 << 31) <= u < 1 << 31
                bits = u if u >= 0 else (-(u + 1)) | 0x80000000
                val = struct.unpack("<f", struct.pack("<I", bits))[0]
                assert np.isfinite(val)
                out[t, v, d] = val
    return out


def lossless_v2(r: Bytes, u: np.ndarray, maps, done: np.ndarray | None = None) -> np.ndarray:
    """§3.3.6 "Lossless v2" (version 6): each axis' integers through its decimal grid, one value
    at a time in Python floats (IEEE binary64), then the exceptions' raw bits; ``done``: the
    axes already decoded by the float-domain prediction (kind 0 with σ bit 2)."""
    out = np.empty(u.shape, np.float32)
    for d, (kind, a, b) in enumerate(maps):
        if done is not None and kind == 0:
            out[..., d] = done[..., d]
            continue
        if kind == 3:  # binary grid: after the exception list, from the remainder bits
            assert a <= 149 + 104 and b == 0 and np.abs(u[..., d]).max(initial=0) < 1 << 24
            continue
        col = u[..., d].reshape(-1)
        vals = []
        for v in col.tolist():
            if kind == 0:
                bits = v if v >= 0 else (-(v + 1)) | 0x80000000
                vals.append(struct.unpack("<f", struct.pack("<I", bits))[0])
                continue
            i = v if v >= 0 else -v - 1
            if kind == 1:
                assert a <= 22 and b == 0
                mag = float(i) / float(10**a)
            else:
                assert kind == 2 and 1 <= a <= 9 and -22 + a - 1 <= b <= 22
                assert i <= min((22 + a - b) * 9 * 10 ** (a - 1), 2**31 - 2)
                if i == 0:
                    mag = 0.0
                else:
                    j, rem = divmod(i - 1, 9 * 10 ** (a - 1))
                    e = b + j - (a - 1)
                    assert e <= 22
                    m = float(rem + 10 ** (a - 1))
                    mag = m * float(10**e) if e >= 0 else m / float(10**-e)
            vals.append(-mag if v < 0 else mag)
        out[..., d] = np.array(vals, np.float64).reshape(u.shape[:-1]).astype(np.float32)
    n_exc = r.get("I")
    pos = struct.unpack(f"<{n_exc}I", r.take(4 * n_exc))
    bits = struct.unpack(f"<{n_exc}I", r.take(4 * n_exc))
    binary = [d for d in range(3) if maps[d][0] == 3]
    if binary:
        size = r.get("I")
        stream = "".join(f"{byte:08b}" for byte in r.take(size))
        at = 0
        for t in range(u.shape[0]):
            for v in range(u.shape[1]):
                for d in binary:
                    k, q = int(u[t, v, d]), maps[d][1] - 149
                    nb = 32 if k == 0 else min(23 - (abs(k).bit_length() - 1), q + 149)
                    rem = int(stream[at : at + nb], 2) if nb else 0
                    at += nb
                    if k == 0:
                        out[t, v, d] = struct.unpack("<f", struct.pack("<I", rem))[0]
                    else:
                        mag = math.ldexp(abs(k), q) + math.ldexp(rem, q - nb)
                        assert mag <= 3.4028234663852886e38
                        out[t, v, d] = -mag if k < 0 else mag
        assert size == (at + 7) // 8 and set(stream[at:]) <= {"0"}
    flat = out.reshape(-1).view(np.uint32)
    assert list(pos) == sorted(set(pos)) and all(p < flat.size for p in pos)
    for p, b in zip(pos, bits, strict=True):
        flat[p] = b
    return out


def _frame3(u: list[float], w: list[float]):
    """§3.3.8: the orthonormal frame (e1, e2, n̂) of edges u, w in Python floats, None when
    degenerate (u·u = 0 or n·n = 0)."""

    def dot(p, q):
        return (p[0] * q[0] + p[1] * q[1]) + p[2] * q[2]

    def cross(p, q):
        return [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]]

    n = cross(u, w)
    uu, nn = dot(u, u), dot(n, n)
    if uu == 0.0 or nn == 0.0:
        return None
    su, sn = math.sqrt(uu), math.sqrt(nn)
    e1 = [c / su for c in u]
    nh = [c / sn for c in n]
    return e1, cross(nh, e1), nh


def rigid_prediction(v: int, X, S, rules: list[tuple[int, int, int]], nbrs: list[int]) -> list[float]:
    """§3.3.8: the float64 prediction P of vertex v from reference frame S (lists of Python
    floats per vertex), frame t's decoded values X; ``rules`` and ``nbrs`` in canonical order."""
    if rules:
        sr, sd, bad = [0.0] * 3, [0.0] * 3, False
        for a, b, o in rules:
            pt = [(X[a][j] + X[b][j]) - X[o][j] for j in range(3)]
            off = [S[v][j] - ((S[a][j] + S[b][j]) - S[o][j]) for j in range(3)]
            fs = _frame3([S[a][j] - S[o][j] for j in range(3)], [S[b][j] - S[o][j] for j in range(3)])
            ft = _frame3([X[a][j] - X[o][j] for j in range(3)], [X[b][j] - X[o][j] for j in range(3)])
            for j in range(3):
                sd[j] += pt[j] + off[j]
            if fs is None or ft is None:
                bad = True
                continue
            l0, l1, l2 = ((e[0] * off[0] + e[1] * off[1]) + e[2] * off[2] for e in fs)
            for j in range(3):
                sr[j] += pt[j] + ((ft[0][j] * l0 + ft[1][j] * l1) + ft[2][j] * l2)
        return [c / float(len(rules)) for c in (sd if bad else sr)]
    if nbrs:
        acc = [0.0] * 3
        for u in nbrs:
            for j in range(3):
                acc[j] += X[u][j] - S[u][j]
        return [S[v][j] + acc[j] / float(len(nbrs)) for j in range(3)]
    return list(S[v])


def rigid_poses(r: Bytes, y: np.ndarray, maps, window: int, order, decoded, rules) -> np.ndarray:
    """§3.3.8 (version 8): the frames of a rigid pose block from the kernel's values ``y``,
    frame by frame and vertex by vertex in traversal order, every value in Python floats."""
    n, nv, _ = y.shape
    qs = [m[1] - 149 for m in maps]
    rules = [sorted((min(a, b), max(a, b), o) for a, b, o in rl) for rl in rules]
    decoded = [sorted(nb) for nb in decoded]
    size = r.get("I")
    stream = "".join(f"{byte:08b}" for byte in r.take(size))
    at = 0
    out = np.zeros((n, nv, 3), np.float32)
    frames: list[list[list[float]]] = []
    for t in range(n):
        X = [[0.0] * 3 for _ in range(nv)]
        kt = [[0] * 3 for _ in range(nv)]
        cands = list(range(max(0, t - window) if window else 0, t))
        kp = {s: [[0] * 3 for _ in range(nv)] for s in cands}
        for v in order:
            if t == 0:
                k = [int(y[0, v, d]) for d in range(3)]
            else:
                for s in cands:
                    P = rigid_prediction(v, X, frames[s], rules[v], decoded[v])
                    for d in range(3):
                        scaled = min(max(P[d] * math.ldexp(1.0, -qs[d]), -(2.0**24 - 1)), 2.0**24 - 1)
                        kp[s][v][d] = int(scaled)  # truncation toward zero
                k = []
                for d in range(3):
                    cost = {s: sum(abs(kt[u][d] - kp[s][u][d]) for u in decoded[v]) for s in cands}
                    best = min(cands, key=lambda s: (cost[s], s))  # ties to the smallest s
                    k.append(kp[best][v][d] + int(y[t, v, d]))
            for d in range(3):
                assert abs(k[d]) < 1 << 24
                q = qs[d]
                w = 32 if k[d] == 0 else min(23 - (abs(k[d]).bit_length() - 1), q + 149)
                assert at + w <= len(stream), "remainder bits end early"
                rem = int(stream[at : at + w], 2) if w else 0
                at += w
                if k[d] == 0:
                    val = struct.unpack("<f", struct.pack("<I", rem))[0]
                else:
                    mag = math.ldexp(abs(k[d]), q) + math.ldexp(rem, q - w)
                    assert mag <= 3.4028234663852886e38
                    val = -mag if k[d] < 0 else mag
                assert math.isfinite(val)
                out[t, v, d] = val
                X[v][d] = float(out[t, v, d])
                kt[v][d] = k[d]
        frames.append(X)
    assert size == (at + 7) // 8 and set(stream[at:]) <= {"0"}
    return out


def rigid_grid(y: np.ndarray, window: int, order, decoded, rules) -> np.ndarray:
    """§3.3.9 (version 9): the grid integers k of a rigid grid-first block from the kernel's
    values ``y``, frame by frame and vertex by vertex in traversal order, §3.3.8's prediction
    made on the integers (as Python floats), rounded by floor(clamp(P) + 0.5)."""
    n, nv, _ = y.shape
    lim = 2**46
    rules = [sorted((min(a, b), max(a, b), o) for a, b, o in rl) for rl in rules]
    decoded = [sorted(nb) for nb in decoded]
    k = np.zeros((n, nv, 3), np.int64)
    frames: list[list[list[float]]] = []
    for t in range(n):
        X = [[0.0] * 3 for _ in range(nv)]
        kt = [[0] * 3 for _ in range(nv)]
        cands = list(range(max(0, t - window) if window else 0, t))
        kp = {s: [[0] * 3 for _ in range(nv)] for s in cands}
        for v in order:
            if t == 0:
                kv_ = [int(y[0, v, d]) for d in range(3)]
            else:
                for s in cands:
                    P = rigid_prediction(v, X, frames[s], rules[v], decoded[v])
                    for d in range(3):
                        kp[s][v][d] = math.floor(min(max(P[d], -(lim - 1.0)), lim - 1.0) + 0.5)
                kv_ = []
                for d in range(3):
                    cost = {s: sum(abs(kt[u][d] - kp[s][u][d]) for u in decoded[v]) for s in cands}
                    best = min(cands, key=lambda s: (cost[s], s))  # ties to the smallest s
                    assert abs(int(y[t, v, d])) < lim
                    kv_.append(kp[best][v][d] + int(y[t, v, d]))
            for d in range(3):
                assert abs(kv_[d]) < lim
                X[v][d] = float(kv_[d])
                kt[v][d] = kv_[d]
                k[t, v, d] = kv_[d]
        frames.append(X)
    return k


def kernel_chunk(r: Bytes, mode: int, count: int, nv: int, trav, version: int = 3,
                 rec: np.ndarray | None = None) -> np.ndarray:
    """Version 3-5 residual modes 4 (grid-first), 5 (closed loop), 6 (lossless) of a model-free
    chunk, over the base ``rec`` (§3.3.5; None: zeros)."""
    groups, decoded, rules = trav
    base = np.zeros((count, nv, 3)) if rec is None else rec.astype(np.float64)
    kv = functools.partial(kernel_values, split=version >= 4)
    order = [v for g in groups for v in g]
    if mode == 6:
        tmode, w0, w1, sigma = r.get("BBBB")
        # lossless v2 (σ bits 1, 2): version 6, over a base of +0.0 only; σ bit 3: version 8
        assert sigma < 16 and (sigma < 2 or (version >= 6 and (rec is None or not rec.view(np.uint32).any())))
        maps = [r.get("BBb") for _ in range(3)] if sigma & 2 else None
        if sigma & 8:  # §3.3.8 rigid pose prediction
            assert version >= 8 and sigma == 11 and tmode == 1 and w1 == 3 and w0 <= 3
            assert all(m[0] == 3 and m[1] <= 149 + 104 and m[2] == 0 for m in maps)
            window = r.get("B")
            assert window <= 64
            size = r.get("I")
            y = kv(r.take(size), count, nv, order, decoded, rules, w0, w1)
            return rigid_poses(r, y, maps, window, order, decoded, rules)
        size = r.get("I")
        if not sigma & 1:
            order, decoded, rules = list(range(nv)), [[] for _ in range(nv)], [[] for _ in range(nv)]
        y = kv(r.take(size), count, nv, order, decoded, rules, w0, w1)
        u = untemporal(y, tmode)
        if rec is not None:
            u = u + ordered(rec)
        if sigma & 4:  # float-domain prediction of the unmapped axes
            out = float_temporal(y, tmode, [d for d in range(3) if maps is None or maps[d][0] == 0])
            if maps is None:
                return out
            return lossless_v2(r, u, maps, out)
        assert u.min(initial=0) >= -(1 << 31) and u.max(initial=0) < 1 << 31
        if maps is not None:
            return lossless_v2(r, u, maps)
        bits = np.where(u >= 0, u, (-(u + 1)) | 0x80000000).astype(np.uint32)
        return bits.view(np.float32)
    s, extra, w0, w1 = r.get("dBBB")
    if mode == 4 and extra & 0x80:  # §3.3.9 the rigid pose predictor on the grid
        assert version >= 9 and extra == 0x80 and w1 == 3 and w0 <= 3 and rec is None
        window = r.get("B")
        assert window <= 64
        y = kv(r.take(r.get("I")), count, nv, order, decoded, rules, w0, w1)
        k = rigid_grid(y, window, order, decoded, rules)
        return (k.astype(np.float64) * s).astype(np.float32)
    size = r.get("I")
    if mode == 5:
        fine = 1 << extra
        xh = kv(r.take(size), count, nv, order, decoded, rules, w0, w1, loop_fine=fine)
        return (base + xh.astype(np.float64) * (s / fine)).astype(np.float32)
    q = untemporal(kv(r.take(size), count, nv, order, decoded, rules, w0, w1), extra)
    return (base + q.astype(np.float64) * s).astype(np.float32)


def warp_chunk(r: Bytes, kind_byte: int, count: int, nv: int, trav, version: int, prev: np.ndarray,
               edges: np.ndarray) -> np.ndarray:
    """§3.3.7: a warp chunk's frames after its reference field, ``prev`` the decoded frame before
    it, ``edges`` the topology's unique edges."""
    k, passes, pi = r.get("BBB")
    c = np.array(r.get("ddd"))
    sig_a, sig_d = r.get("dd")
    assert 1 <= k <= 64 and k * nv <= 1 << 22 and passes <= 32 and passes * k * nv <= 1 << 24 and pi in (0, 1)
    assert np.isfinite([*c, sig_a, sig_d]).all() and sig_a > 0 and sig_d > 0
    runs = r.get("I")
    assert 1 <= runs <= nv
    labels_of_runs = Block(r, 1).segment(np.zeros(runs, np.int64))
    lengths = Block(r, 1).segment(np.zeros(runs, np.int64)) + 1
    assert labels_of_runs.min() >= 0 and labels_of_runs.max() < k and lengths.min() >= 1 and lengths.sum() == nv
    labels = np.repeat(labels_of_runs, lengths)
    ctx = np.tile(np.arange(12), count * k)
    sym = Block(r, 12).segment(ctx).reshape(count, k, 12)
    assert np.abs(sym).max(initial=0) <= 1 << 30
    q = sym if pi == 0 else np.cumsum(sym, 0)
    assert np.abs(q).max(initial=0) <= 1 << 30
    # Weights: integer means over each vertex and its edge neighbours, P times.
    w = np.zeros((nv, k), np.int64)
    w[np.arange(nv), labels] = 65536
    a, b = edges[:, 0], edges[:, 1]
    deg = np.bincount(np.concatenate([a, b]), minlength=nv) + 1
    for _ in range(passes):
        acc = w.copy()
        np.add.at(acc, a, w[b])
        np.add.at(acc, b, w[a])
        w = acc // deg[:, None]
    total = w.sum(1)
    assert total.min() >= 1
    out, y = [], prev
    for t in range(count):
        x = y.astype(np.float64)
        rel = [x[:, 0] - c[0], x[:, 1] - c[1], x[:, 2] - c[2]]
        acc = np.zeros((nv, 3))
        for seg in range(k):
            on = w[:, seg] > 0
            wk = w[:, seg].astype(np.float64)
            for i in range(3):
                A = [float(np.float64(q[t, seg, 4 * i + j]) * sig_a) + (1.0 if i == j else 0.0)
                     for j in range(3)]
                d = float(np.float64(q[t, seg, 4 * i + 3]) * sig_d)
                p = ((((rel[0] * A[0]) + rel[1] * A[1]) + rel[2] * A[2]) + c[i]) + d
                acc[on, i] = acc[on, i] + wk[on] * p[on]
        with np.errstate(over="ignore", invalid="ignore"):
            base = (acc / total[:, None].astype(np.float64)).astype(np.float32)
        assert np.isfinite(base).all()
        mode = r.get("B")
        assert mode in (4, 5) and (t > 0 or kind_byte >> 1 & 7 == mode + 1)
        y = kernel_chunk(r, mode, 1, nv, trav, version, base[None])[0]
        out.append(y)
    return np.stack(out)


def read_stream(data: bytes) -> tuple[np.ndarray, int, np.ndarray, np.ndarray | None]:
    """Decode a model-free version-2 to -8 stream: (positions float32, kind code, cells, sizes).
    Version 5 (§3.3.5): a chunk with kind bit 4 codes its residual over earlier decoded frames
    of its key group (held: the frame before it; lag L: frame t - L)."""
    f = HEAD.unpack_from(data, 0)
    magic, version, flags, hsize = f[:4]
    nframes, nv, L, C, _, nchunks, _, _, _, max_error = f[6:16]
    assert magic == b"\x89VCM\r\n\x1a\n" and version in (2, 3, 4, 5, 6, 7, 8, 9)
    assert L == C == 0 and flags & 1 and flags & 8
    assert (max_error == 0) == bool(flags & 16) and (version >= 3 or not flags & 16)
    assert zlib.crc32(data[: hsize - 4]) == struct.unpack_from("<I", data, hsize - 4)[0]
    pos = hsize
    assert data[pos : pos + 4] == b"VTOP"
    (m,) = struct.unpack_from("<Q", data, pos + 4)
    payload = data[pos + 12 : pos + 12 + m]
    assert zlib.crc32(payload) == struct.unpack_from("<I", data, pos + 12 + m)[0]
    kind, nv2, flat, sizes = topology_cells(payload)
    assert nv2 == nv
    edges = edges_of(kind, flat, sizes)
    groups, decoded, rules = traversal(nv, edges, prediction_triangles(kind, flat, sizes))
    index_offset, _, end = struct.unpack_from("<QI4s", data, len(data) - 16)
    assert end == b"VEND" and data[index_offset : index_offset + 4] == b"VIDX"
    frames, modes = [], []
    chunk_frames = f[10]
    done = np.zeros((0, nv, 3), np.float32)  # every frame decoded so far
    key_first = 0
    refs = []
    for i in range(nchunks):
        off, size, first, count = struct.unpack_from("<QIII", data, index_offset + 8 + 20 * i)
        rec = data[off : off + size]
        assert rec[:4] == b"VCHK"
        r = Bytes(rec[20:])
        kind_byte = r.get("B")
        base = None
        assert kind_byte >> 6 == 0
        if kind_byte & 32:  # §3.3.7: a warp chunk (a held reference chunk)
            assert version >= 7 and kind_byte & 16 and i > 0 and max_error > 0
            assert r.get("B") == 1 and first - 1 >= key_first and first + count - key_first <= chunk_frames
            trav = (groups, decoded, rules)
            frames.append(warp_chunk(r, kind_byte, count, nv, trav, version, done[first - 1], edges))
            assert r.p == len(r.d)
            modes.append("warp")
            refs.append(("warp", 0))
            done = np.concatenate([done, frames[-1]])
            continue
        if kind_byte & 16:  # §3.3.5: a reference chunk
            assert version >= 5 and i > 0
            rho = r.get("B")
            assert rho in (1, 2)
            if rho == 1:
                at = np.full(count, first - 1)
            else:
                lag = r.get("H")
                assert lag >= count
                at = np.arange(first - lag, first - lag + count)
            assert at.min() >= key_first and first + count - key_first <= chunk_frames
            base = done[at]
            kind_byte &= ~16
            refs.append(("held", 0) if rho == 1 else ("lag", lag))
        else:
            key_first = first
        mode = r.get("B")
        assert kind_byte == (mode + 1) << 1  # no latents, a residual block
        if mode in (4, 5, 6):
            assert version >= 3 and (mode == 6) == (max_error == 0)
            frames.append(kernel_chunk(r, mode, count, nv, (groups, decoded, rules), version, base))
            assert r.p == len(r.d)
            modes.append(mode)
            done = np.concatenate([done, frames[-1]])
            continue
        assert mode in (2, 3)
        s, tmode = r.get("dB")
        if mode == 3:  # closed loop on a fine grid; tmode is log2 of its factor
            fine = 1 << tmode
            x0 = spatial_block(r, 1, groups, decoded, rules, nv, fine)
            motion = spatial_block(r, count - 1, groups, decoded, rules, nv, fine)
            q = np.concatenate([x0, x0 + np.cumsum(motion, 0)])
            step = s / fine
        else:
            assert tmode in (1, 2)
            y0 = spatial_block(r, 1, groups, decoded, rules, nv)
            y1 = spatial_block(r, count - 1, groups, decoded, rules, nv)
            y = np.concatenate([y0, y1])
            q = y.copy()
            if tmode == 1 or count < 3:
                q = np.cumsum(y, 0)
            else:
                for t in range(1, count):
                    q[t] = (y[t] + q[t - 1]) if t == 1 else (y[t] + 2 * q[t - 1] - q[t - 2])
            step = s
        assert r.p == len(r.d)
        modes.append(mode)
        zero = np.zeros(q.shape) if base is None else base.astype(np.float64)
        frames.append((zero + q.astype(np.float64) * step).astype(np.float32))
        done = np.concatenate([done, frames[-1]])
    read_stream.modes = modes  # the residual modes met, for the test's coverage check
    read_stream.references = refs  # the references met (versions 5 and 7)
    return np.concatenate(frames), kind, flat, sizes
