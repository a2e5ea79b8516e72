"""Pure-Python reference of the compiled kernel (``_ckernel.c``): the same bitstream, readable.

Stream version 3's residual modes 4-6 (docs/format.md, section 3.3.4) are one adaptive binary
range coder (LZMA's: 32-bit range, 12-bit probabilities of a 0, adaptation shift 5) run over
the chunk in traversal order, frame by frame; each value is predicted from the decoded
neighbours of the same frame and its residual binarised as zero flag, sign, unary magnitude
class, then mantissa bits. Stream version 4 codes the same values with three coders, one per
axis, whose bytes are three substreams (``split``). Every function here gives exactly the bytes / values of its
compiled twin (tests/test_kernels.py checks it); it is slow (a Python loop per value) and
meant for small inputs, for reading, and for machines without a C compiler.
"""

from __future__ import annotations

import struct
from collections import deque

import numpy as np

PROB_BITS = 12
PROB_INIT = 1 << (PROB_BITS - 1)
ADAPT_SHIFT = 5
_TOP = 1 << 24
_MASK32 = 0xFFFFFFFF
N_BUCKETS = 48
N_PREV = 4
N_CLASS = 49
ABS_SAT = 1 << 20
VALUE_CAP = 1 << 50
R_MAX = 1 << 49


class _Models:
    """Adaptive bit models (probability of a 0 in 1/4096), all starting at one half."""

    def __init__(self) -> None:
        self.zero = [PROB_INIT] * (3 * N_BUCKETS * N_PREV)
        self.sign = [PROB_INIT] * 9
        self.cls = [PROB_INIT] * (3 * N_BUCKETS * (N_CLASS - 1))
        self.mant = [PROB_INIT] * (3 * N_CLASS)


def _adapt(p: int, bit: int) -> int:
    return p + (((1 << PROB_BITS) - p) >> ADAPT_SHIFT) if bit == 0 else p - (p >> ADAPT_SHIFT)


class RangeEncoder:
    """LZMA-style range encoder; the always-zero first output byte is not stored."""

    def __init__(self) -> None:
        self.low, self.range, self.cache, self.cache_size = 0, _MASK32, 0, 1
        self.out = bytearray()
        self.first = True

    def _byte(self, b: int) -> None:
        if self.first:
            self.first = False
        else:
            self.out.append(b & 0xFF)

    def _shift_low(self) -> None:
        if (self.low & _MASK32) < 0xFF000000 or (self.low >> 32) != 0:
            carry = self.low >> 32
            temp = self.cache
            while True:
                self._byte(temp + carry)
                temp = 0xFF
                self.cache_size -= 1
                if self.cache_size == 0:
                    break
            self.cache = (self.low >> 24) & 0xFF
        self.cache_size += 1
        self.low = (self.low & 0x00FFFFFF) << 8

    def _normalise(self) -> None:
        while self.range < _TOP:
            self.range = (self.range << 8) & _MASK32
            self._shift_low()

    def bit(self, probs: list[int], i: int, bit: int) -> None:
        p = probs[i]
        bound = (self.range >> PROB_BITS) * p
        if bit == 0:
            self.range = bound
        else:
            self.low += bound
            self.range -= bound
        probs[i] = _adapt(p, bit)
        self._normalise()

    def direct(self, value: int, c: int) -> None:
        """``c`` (1..8) equiprobable bits at once."""
        self.range >>= c
        self.low += self.range * value
        self._normalise()

    def finish(self) -> bytes:
        for _ in range(5):
            self._shift_low()
        return bytes(self.out)


class RangeDecoder:
    """Inverse of :class:`RangeEncoder`; reads past the end give zeros and set ``overrun``."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos, self.overrun = bytes(data), 0, False
        self.range, self.code = _MASK32, 0
        for _ in range(4):
            self.code = (self.code << 8) | self._byte()

    def _byte(self) -> int:
        if self.pos < len(self.data):
            self.pos += 1
            return self.data[self.pos - 1]
        self.overrun = True
        return 0

    def _normalise(self) -> None:
        while self.range < _TOP:
            self.range = (self.range << 8) & _MASK32
            self.code = ((self.code << 8) | self._byte()) & _MASK32

    def bit(self, probs: list[int], i: int) -> int:
        p = probs[i]
        bound = (self.range >> PROB_BITS) * p
        if self.code < bound:
            self.range, bit = bound, 0
        else:
            self.code -= bound
            self.range -= bound
            bit = 1
        probs[i] = _adapt(p, bit)
        self._normalise()
        return bit

    def direct(self, c: int) -> int:
        self.range >>= c
        value = self.code // self.range
        if value >> c:  # no encoder writes it: corrupt data
            self.overrun, value = True, 0
        self.code -= value * self.range
        self._normalise()
        return value


def _zero_i(a: int, b: int, pc: int) -> int:
    return (a * N_BUCKETS + b) * N_PREV + pc


def _cls_i(a: int, b: int, j: int) -> int:
    return (a * N_BUCKETS + b) * (N_CLASS - 1) + j


def encode_value(e: RangeEncoder, m: _Models, a: int, b: int, pc: int, sc: int, r: int) -> None:
    """Binarise residual ``r`` of axis ``a`` in bucket ``b`` (``pc``/``sc``: previous frame)."""
    e.bit(m.zero, _zero_i(a, b, pc), int(r != 0))
    if r == 0:
        return
    e.bit(m.sign, a * 3 + sc, int(r < 0))
    mag = abs(r)
    k = mag.bit_length() - 1
    for j in range(k):
        e.bit(m.cls, _cls_i(a, b, j), 1)
    if k < N_CLASS - 1:
        e.bit(m.cls, _cls_i(a, b, k), 0)
    if k >= 1:
        e.bit(m.mant, a * N_CLASS + k, (mag >> (k - 1)) & 1)
        left = k - 1  # bits k-2 .. 0, up to 8 at a time, high first
        while left > 0:
            c = min(left, 8)
            left -= c
            e.direct((mag >> left) & ((1 << c) - 1), c)


def decode_value(d: RangeDecoder, m: _Models, a: int, b: int, pc: int, sc: int) -> int:
    """Inverse of :func:`encode_value`."""
    if not d.bit(m.zero, _zero_i(a, b, pc)):
        return 0
    neg = d.bit(m.sign, a * 3 + sc)
    k = 0
    while k < N_CLASS - 1 and d.bit(m.cls, _cls_i(a, b, k)):
        k += 1
    mag = 1
    if k >= 1:
        mag = (mag << 1) | d.bit(m.mant, a * N_CLASS + k)
        left = k - 1
        while left > 0:
            c = min(left, 8)
            left -= c
            mag = (mag << c) | d.direct(c)
    return -mag if neg else mag


def _prev_code(r: int) -> int:
    pc = 0 if r == 0 else 1 if abs(r) == 1 else 2
    sc = 0 if r == 0 else 1 if r > 0 else 2
    return pc * 4 + sc


def _bucket(sum_abs: int, c: int) -> int:
    if c == 0:
        return N_BUCKETS - 1
    t = (4 * sum_abs) // c
    if t == 0:
        return 0
    L = t.bit_length() - 1
    second = (t >> (L - 1)) & 1 if L > 0 else 0
    return min(1 + 2 * L + second, N_BUCKETS - 2)


def _pred_all(tables, i: int, f: np.ndarray) -> tuple[list[int], list[int], list[int], list[int]]:
    """Mean, average, parallelogram and zero predictions (weights 0, 1, 2, 3) of the 3 axes."""
    order, mptr, midx, pptr, pidx = tables
    nb = midx[mptr[i] : mptr[i + 1]]
    c = len(nb)
    pm = [0, 0, 0]
    if c:
        sm = [int(s) for s in f[nb].sum(axis=0, dtype=object)]
        pm = [(2 * s + c) // (2 * c) for s in sm]
    rules = pidx[3 * pptr[i] : 3 * pptr[i + 1]].reshape(-1, 3)
    q = len(rules)
    if not q:
        return pm, pm, pm, [0, 0, 0]
    sp = [0, 0, 0]
    for ra, rb, ro in rules:
        for a in range(3):
            sp[a] += int(f[ra, a]) + int(f[rb, a]) - int(f[ro, a])
    pp = [(2 * s + q) // (2 * q) for s in sp]
    pa = [(x + y + 1) // 2 for x, y in zip(pm, pp, strict=True)]
    return pm, pa, pp, [0, 0, 0]


def _contexts(tables, i: int, absr: np.ndarray) -> list[int]:
    order, mptr, midx, _, _ = tables
    nb = midx[mptr[i] : mptr[i + 1]]
    return [_bucket(int(absr[nb, a].sum()), len(nb)) for a in range(3)]


def _chunk(tables, n: int, fine: int, w0: int, w1: int, src: np.ndarray | None,
           e: list[RangeEncoder] | None, d: list[RangeDecoder] | None) -> np.ndarray:
    """The kernel's chunk loop (``chunk_run`` in _ckernel.c): grid-first when ``fine`` is 0
    (``src`` the field y, or None to decode), closed loop otherwise (``src`` the targets X in
    fine-grid units); ``e[a]`` / ``d[a]`` code axis ``a`` (version 3: one coder three times).
    Returns the decoded values [n, V, 3] (Python ints)."""
    V = len(tables[0])
    m = _Models()
    y = np.zeros((n, V, 3), object) if (d is not None or fine) else src.astype(object)
    dx = np.zeros((V, 3), object)
    absr = np.zeros((V, 3), np.int64)
    prev = np.full((V, 3), 12, np.int64)
    for t in range(n):
        loop_motion = fine and t > 0
        field, w = (dx if loop_motion else y[t]), (w0 if t == 0 else w1)
        for i, v in enumerate(tables[0]):
            pred = _pred_all(tables, i, field)[w]
            bucket = _contexts(tables, i, absr)
            for a in range(3):
                base = pred[a] + (y[t - 1, v, a] if loop_motion else 0)
                pk = int(prev[v, a])
                if e is not None:
                    if fine:
                        z = (float(src[t, v, a]) - float(base)) / float(fine)
                        r = round(z) if -R_MAX < z < R_MAX else R_MAX  # round: half to even
                    else:
                        r = int(y[t, v, a]) - base
                    if abs(r) >= R_MAX:
                        raise OverflowError("residual out of the coder's range")
                    encode_value(e[a], m, a, bucket[a], pk >> 2, pk & 3, r)
                else:
                    r = decode_value(d[a], m, a, bucket[a], pk >> 2, pk & 3)
                if fine or d is not None:
                    val = base + (fine or 1) * r
                    if abs(val) > VALUE_CAP:
                        if e is not None:
                            raise OverflowError("residual out of the coder's range")
                        raise ValueError("decoded value out of range (corrupt)")
                    y[t, v, a] = val
                    if loop_motion:
                        dx[v, a] = val - y[t - 1, v, a]
                absr[v, a], prev[v, a] = min(abs(r), ABS_SAT), _prev_code(r)
            if d is not None and any(c.overrun for c in d):
                raise ValueError("range-coded data ends early (truncated or corrupt)")
    return y


def _check_end(d: RangeDecoder) -> None:
    if d.overrun:
        raise ValueError("range-coded data ends early (truncated or corrupt)")
    if d.pos != len(d.data):
        raise ValueError("range-coded data does not end where expected")


def _encoders(split: bool) -> list[RangeEncoder]:
    return [RangeEncoder() for _ in range(3)] if split else [RangeEncoder()] * 3


def _finish(e: list[RangeEncoder], split: bool) -> bytes:
    """Version 3: the coder's bytes; version 4: u32 len_x, u32 len_y, then the x, y, z substreams."""
    if not split:
        return e[0].finish()
    x, y, z = (c.finish() for c in e)
    return struct.pack("<II", len(x), len(y)) + x + y + z


def _decoders(data: bytes, split: bool) -> list[RangeDecoder]:
    if not split:
        return [RangeDecoder(data)] * 3
    if len(data) < 8:
        raise ValueError("range-coded data ends early (truncated or corrupt)")
    lx, ly = struct.unpack_from("<II", data)
    if 8 + lx + ly > len(data):
        raise ValueError("range-coded data ends early (truncated or corrupt)")
    cuts = (8, 8 + lx, 8 + lx + ly, len(data))
    return [RangeDecoder(data[cuts[a]:cuts[a + 1]]) for a in range(3)]


def encode_grid(y: np.ndarray, tables: tuple, w0: int, w1: int, split: bool = False) -> bytes:
    """Grid-first chunk: ``y`` [n, V, 3] int64 predicted in space, range coded (``split``:
    version 4's three axis substreams)."""
    e = _encoders(split)
    _chunk(tables, y.shape[0], 0, w0, w1, y, e, None)
    return _finish(e, split)


def decode_grid(data: bytes, n: int, tables: tuple, w0: int, w1: int, split: bool = False) -> np.ndarray:
    """Inverse of :func:`encode_grid`: ``y`` [n, V, 3] int64."""
    d = _decoders(data, split)
    y = _chunk(tables, n, 0, w0, w1, None, None, d)
    for c in d[: 3 if split else 1]:
        _check_end(c)
    return y.astype(np.int64)


def encode_loop(X: np.ndarray, tables: tuple, fine: int, w0: int, w1: int,
                split: bool = False) -> tuple[bytes, np.ndarray]:
    """Closed-loop chunk: targets ``X`` [n, V, 3] float64 in fine units -> (bytes, decoded xh)."""
    e = _encoders(split)
    xh = _chunk(tables, X.shape[0], fine, w0, w1, X, e, None)
    return _finish(e, split), xh.astype(np.int64)


def decode_loop(data: bytes, n: int, tables: tuple, fine: int, w0: int, w1: int,
                split: bool = False) -> np.ndarray:
    """Inverse of :func:`encode_loop`: the decoded fine-grid values ``xh`` [n, V, 3] int64."""
    d = _decoders(data, split)
    xh = _chunk(tables, n, fine, w0, w1, None, None, d)
    for c in d[: 3 if split else 1]:
        _check_end(c)
    return xh.astype(np.int64)


def grid_cost(y: np.ndarray, tables: tuple, stride: int = 1, block: int = 64) -> tuple[int, int, int, int]:
    """Exp-Golomb size proxy of the spatial residuals of ``y`` for weights 0, 1, 2, 3, over the
    traversal positions ``i`` with ``(i // block) % stride == 0`` (stride 1: all)."""
    cost = [0, 0, 0, 0]
    for t in range(y.shape[0]):
        f = y[t].astype(object)
        for i, v in enumerate(tables[0]):
            if (i // block) % stride:
                continue
            for w, pred in enumerate(_pred_all(tables, i, f)):
                for a in range(3):
                    r = abs(int(f[v, a]) - pred[a])
                    cost[w] += 2 * r.bit_length() + 1 if r else 1
    return cost[0], cost[1], cost[2], cost[3]


def greedy_colours(ptr: np.ndarray, idx: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Smallest colour unused by earlier-coloured same-level neighbours, in vertex order."""
    V = len(level)
    colour = np.full(V, -1, np.int32)
    for v in range(V):
        nb = idx[ptr[v] : ptr[v + 1]]
        used = {int(colour[u]) for u in nb if level[u] == level[v] and colour[u] >= 0}
        c = 0
        while c in used:
            c += 1
        colour[v] = c
    return colour


def bfs(ptr: np.ndarray, idx: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Hop distance to the nearest source (-1: unreachable)."""
    dist = np.full(len(ptr) - 1, -1, np.int32)
    queue = deque()
    for s in sources:
        if dist[s] < 0:
            dist[s] = 0
            queue.append(int(s))
    while queue:
        v = queue.popleft()
        for u in idx[ptr[v] : ptr[v + 1]]:
            if dist[u] < 0:
                dist[u] = dist[v] + 1
                queue.append(int(u))
    return dist


def components(ptr: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Component labels in the order of each component's smallest vertex."""
    label = np.full(len(ptr) - 1, -1, np.int32)
    n = 0
    for start in range(len(label)):
        if label[start] >= 0:
            continue
        label[start] = n
        queue = deque([start])
        while queue:
            v = queue.popleft()
            for u in idx[ptr[v] : ptr[v + 1]]:
                if label[u] < 0:
                    label[u] = n
                    queue.append(int(u))
        n += 1
    return label
