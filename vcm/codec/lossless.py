"""Lossless v2 (stream version 6): float32 values on a decimal grid coded as integers.

Exporters round: Blender writes OBJ coordinates with ``%.6f`` (every value is the float32
nearest ``k * 1e-6``), capture pipelines with ``%g`` (six significant digits, a quantum per
decade). The float32 bit patterns of such values are sparse (most patterns never occur), so the
mode-6 coding of bit patterns spends bits on what cannot happen. Here each axis of a chunk may
be *mapped*: its values become the integers ``u`` of a decimal grid, coded by the kernel like
the bit patterns (temporal differencing, spatial prediction, the same range coder), and the
decoder turns them back into float32 with exact IEEE operations. Values the grid does not
reproduce bit for bit (a ``-0.0``, a stray full-precision value) are *exceptions*, stored as
raw float32 bits after the kernel data. docs/format.md §3.3.4 "Lossless v2" is the byte layout.

Mappings per axis (``kind``, ``a``, ``b``):

- ``MAP_BITS`` (0, 0, 0): the float32 bit pattern as an ordered integer (version 3's mode 6);
- ``MAP_FIXED`` (1, d, 0): magnitude ``float64(i) / 10^d``, ``0 <= d <= 22``;
- ``MAP_DIGITS`` (2, s, p0): ``s`` significant decimal digits (1..9), ``p0`` the lowest decade
  (``-22 + s - 1 <= p0 <= 22``): ``i = 0`` is zero; ``i - 1 = j * 9 * 10^(s-1) + (m - 10^(s-1))``
  with mantissa ``10^(s-1) <= m < 10^s`` and decade ``p0 + j``, exponent ``e = p0 + j - s + 1``
  (``e <= 22``), magnitude ``float64(m) * 10^e`` (``e >= 0``) or ``float64(m) / 10^-e``.

For both, ``u = i`` for a value whose sign bit is clear and ``u = -i - 1`` for one whose sign
bit is set (the bit patterns' own order: ``-0.0`` is ``-1``); the decoder negates the float64
magnitude for ``u < 0`` and rounds to float32.

Powers of ten up to 10^22 are exact in float64, so every step is one correctly rounded IEEE
operation: the same values on every machine, in numpy, C and the independent spec reader.
"""

from __future__ import annotations

import struct

import numpy as np

from vcm.codec.quantize import predict, unpredict
from vcm.errors import StreamError

MAP_BITS, MAP_FIXED, MAP_DIGITS, MAP_BINARY = 0, 1, 2, 3
#: MAP_BINARY: |k| below this (24 bits, a float32 significand), so |k|·2^Q + remainder is exact.
K_LIMIT = 1 << 24
#: MAP_BINARY's a = Q + this (Q from -149, the subnormal spacing, to 104 = 127 - 23).
Q_BIAS = 149
#: The binary grid replaces an axis' bit patterns when its trial size is below this share.
_BINARY_GAIN = 0.97
#: Stream version that first carries mapped lossless blocks.
VERSION = 6
#: Bit of the lossless block's σ byte announcing the per-axis mappings (version >= 6).
MAPPED = 2
#: Bit of the σ byte: the unmapped axes are predicted in time in float arithmetic (version >= 6).
FLOAT_TEMPORAL = 4
#: Bit of the σ byte: the rigid pose predictor, every axis binary (version >= 8,
#: :mod:`vcm.codec.lossless_rigid`).
RIGID = 8
#: Stream version that first carries rigid pose blocks.
RIGID_VERSION = 8
#: Bit of a grid-first block's τ byte (mode 4): the rigid pose predictor on the grid
#: (:mod:`vcm.codec.lossless_rigid`, docs/format.md §3.3.9), first in stream version 9.
GRID_RIGID = 0x80
GRID_RIGID_VERSION = 9
#: The float-domain prediction replaces the integer one when its proxy is below this share.
_FLOAT_GAIN = 0.98
#: Largest decimal exponent: 10^22 is the largest power of ten exact in float64.
MAX_EXP = 22
#: |u| bound of a mapped axis (the bit patterns' own range).
U_LIMIT = 1 << 31
#: Most significant digits a grid is looked for with: 10^(1 - s) of a decade's top value must
#: exceed float32's relative spacing there (2^-23 · 10), i.e. s <= 6 (see :func:`_candidates`).
_MAX_DIGITS = 6
#: Values sampled per axis to find candidate grids before the full check.
_SAMPLE = 20000
#: A grid is kept only when at most this share of its axis' values (plus two, for small
#: chunks) are exceptions.
_MAX_EXCEPTION_SHARE = 0.002


def _few(n_bad: int, n: int) -> bool:
    """Whether ``n_bad`` exceptions among ``n`` values are few enough for a grid."""
    return n_bad <= _MAX_EXCEPTION_SHARE * n + 2
#: Estimated bits of one exception (u32 position and u32 bits).
_EXCEPTION_BITS = 64
#: A grid replaces an axis' bit patterns only when its estimate is below this share of theirs,
#: so the version-6 layout is written where it pays clearly, not on the proxy's noise
#: (lowpoly-cat-run's 10^-6 grid: 0.36 to 0.62 of the bits' estimate per axis).
_MIN_GAIN = 0.9

_POW10 = np.array([10.0 ** i for i in range(MAX_EXP + 1)], np.float64)


def _digits_span(s: int, p0: int) -> tuple[int, int]:
    """(values per decade, largest |u|) of a MAP_DIGITS grid: decades up to exponent 22."""
    per = 9 * 10 ** (s - 1)
    decades = MAX_EXP + s - p0  # decades p0 .. 22 + s - 1 (exponent e <= 22)
    return per, min(decades * per, U_LIMIT - 2)  # so that -idx - 1 stays within (-U_LIMIT, U_LIMIT)


def check_map(kind: int, a: int, b: int, what: str) -> None:
    """Refuse a mapping record a decoder does not understand (hostile or corrupt stream)."""
    ok = (kind == MAP_BITS and a == 0 and b == 0) or (kind == MAP_FIXED and a <= MAX_EXP and b == 0) or (
        kind == MAP_DIGITS and 1 <= a <= 9 and -MAX_EXP + a - 1 <= b <= MAX_EXP) or (
        kind == MAP_BINARY and a <= Q_BIAS + 104 and b == 0)
    if not ok:
        raise StreamError(f"{what}: corrupt lossless mapping ({kind}, {a}, {b})")


def float_to_ordered(x: np.ndarray) -> np.ndarray:
    """float32 bit patterns mapped monotonically and one-to-one to int64 in [-2^31, 2^31):
    non-negative floats keep their bits, a negative one (sign-magnitude ``b``) becomes
    ``-(b & 0x7fffffff) - 1``, so -0.0 is -1 and +0.0 is 0 (fpzip's ordering)."""
    b = np.ascontiguousarray(x, np.float32).view(np.int32).astype(np.int64)
    return np.where(b >= 0, b, -(b & 0x7FFFFFFF) - 1)


def ordered_to_float(u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`float_to_ordered` (``u`` within [-2^31, 2^31))."""
    u = np.asarray(u, np.int64)
    b = np.where(u >= 0, u, (-(u + 1)) | 0x80000000).astype(np.uint32)
    return b.view(np.float32)


def forward(x: np.ndarray, kind: int, a: int, b: int) -> np.ndarray:
    """Encoder side: the integers ``u`` of float32 values ``x`` on a grid (int64, clamped to the
    grid's range; where the grid does not hold a value :func:`inverse` differs from it)."""
    if kind == MAP_BITS:
        return float_to_ordered(x)
    mag = np.abs(x.astype(np.float64))
    if kind == MAP_FIXED:
        idx = np.minimum(np.rint(mag * _POW10[a]), U_LIMIT - 2).astype(np.int64)
    else:
        idx = _digits_index(mag, a, b)
    # The sign as in the bit patterns' order: a set sign bit (-0.0 too) gives -idx - 1.
    return np.where(np.signbit(x), -idx - 1, idx)


def _digits_index(mag: np.ndarray, s: int, p0: int) -> np.ndarray:
    """MAP_DIGITS index (0 for zero) of magnitudes ``mag`` (float64)."""
    per, top = _digits_span(s, p0)
    nz = mag > 0
    with np.errstate(divide="ignore"):
        p = np.floor(np.log10(np.where(nz, mag, 1.0))).astype(np.int64)  # a guess, corrected below
    p = np.clip(p, p0, p0 + top // per + 1)
    m = np.rint(_scale(mag, s - 1 - p))
    for _ in range(2):  # log10's last-bit error can put a value one decade off
        hi = m >= 10 ** s
        lo = (m < 10 ** (s - 1)) & nz & (p > p0)
        if not (hi.any() or lo.any()):
            break
        p = p + hi - lo
        m = np.rint(_scale(mag, s - 1 - p))
    idx = (p - p0) * per + (m.astype(np.int64) - 10 ** (s - 1)) + 1
    return np.where(nz, np.clip(idx, 1, top), 0)


def _scale(mag: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``mag * 10^e`` per element (encoder only: :func:`inverse` checks every value), exponents
    clamped to ±MAX_EXP; a division by an exact power for e < 0 (one correctly rounded step)."""
    e = np.clip(e, -MAX_EXP, MAX_EXP)
    f = _POW10[np.abs(e)]
    return np.where(e >= 0, mag * f, mag / f)


def inverse(u: np.ndarray, kind: int, a: int, b: int, what: str = "chunk") -> np.ndarray:
    """Decoder side: float32 values of the integers ``u`` (int64) of one axis; refuses a ``u``
    outside the grid's range (corrupt)."""
    if u.size and (u.min() <= -U_LIMIT or u.max() >= U_LIMIT):
        raise StreamError(f"{what}: lossless value out of range (corrupt)")
    if kind == MAP_BITS:
        return ordered_to_float(u)
    neg = u < 0
    idx = np.where(neg, -u - 1, u)
    if kind == MAP_FIXED:
        val = idx.astype(np.float64) / _POW10[a]
    else:
        s, p0 = a, b
        per, top = _digits_span(s, p0)
        if idx.size and idx.max() > top:
            raise StreamError(f"{what}: lossless value out of range (corrupt)")
        j, r = np.divmod(np.maximum(idx - 1, 0), per)
        m = (r + 10 ** (s - 1)).astype(np.float64)
        e = p0 + j - (s - 1)  # <= 22 by the range check
        val = np.where(e >= 0, m * _POW10[np.clip(e, 0, MAX_EXP)], m / _POW10[np.clip(-e, 0, MAX_EXP)])
        val = np.where(idx == 0, 0.0, val)
    # Negation after the division: rounding is symmetric, and 0 becomes -0.0.
    return np.where(neg, -val, val).astype(np.float32)


def _candidates(v: np.ndarray, top: float) -> list[tuple[int, int, int]]:
    """Grids that hold (nearly) all of the sample ``v`` (float32, one axis whose largest magnitude
    is ``top``), coarsest first. Only grids coarser than float32 over the whole axis are tried: a
    finer one holds full-precision values by chance (an 8-digit grid holds most float32 values),
    so its passing the check says nothing about the data."""
    out: list[tuple[int, int, int]] = []
    head = v[:: max(1, v.size // 256)]

    def holds(m: tuple[int, int, int]) -> bool:
        # a few hundred values first: most grids fail on them at once
        return all(_few(int(np.count_nonzero(inverse(forward(w, *m), *m) != w)), w.size) for w in (head, v))

    with np.errstate(over="ignore"):  # float32's largest value: an infinite spacing, no grid
        ulp = float(np.spacing(np.float32(top)))
    for d in range(10):
        if 10.0 ** -d < ulp:
            break
        if holds((MAP_FIXED, d, 0)):
            out.append((MAP_FIXED, d, 0))
            break
    mag = np.abs(v[v != 0]).astype(np.float64)
    if mag.size:
        lo = int(np.floor(np.log10(mag.min())))
        for s in range(1, _MAX_DIGITS + 1):
            p0 = max(lo, -MAX_EXP + s - 1)
            if p0 > MAX_EXP:
                break
            m = (MAP_DIGITS, s, p0)
            if holds(m):
                out.append(m)
                break
    return out


def choose(x: np.ndarray, cost, trial=None) -> tuple[list[tuple[int, int, int]], np.ndarray, np.ndarray] | None:
    """Per-axis mappings of chunk ``x`` [n, V, 3] (finite float32), with the field ``u`` and the
    flat indices of the exceptions; None when every axis keeps its bit patterns.

    ``cost(u)`` estimates the coded bits of an integer field [n, V, 3] (the kernel's proxy on a few
    frames); a grid is kept for an axis when its estimate plus its exceptions beats the bits'.
    ``trial(field)``: per-axis coded bits of an integer field [n, V, 3] and the frames it coded;
    with it, an axis left with its bit patterns is tried on the binary grid (MAP_BINARY).
    """
    axes = [np.ascontiguousarray(x[..., axis]) for axis in range(3)]
    found = [_candidates(xa.reshape(-1)[:: max(1, xa.size // _SAMPLE)], float(np.abs(xa).max(initial=0.0)))
             for xa in axes]
    if not any(found):  # no decimal grid: the bit patterns, without the cost of estimating them
        return _binary(axes, [(MAP_BITS, 0, 0)] * 3, [float_to_ordered(xa) for xa in axes], [None] * 3, trial)
    maps: list[tuple[int, int, int]] = []
    cols = []
    for xa, cands in zip(axes, found, strict=True):
        flat = xa.reshape(-1)
        best = ((MAP_BITS, 0, 0), forward(xa, MAP_BITS, 0, 0), None)
        limit = _MIN_GAIN * cost(best[1]) if cands else 0
        for m in cands:
            u = forward(xa, *m)
            bad = np.flatnonzero(inverse(u, *m).reshape(-1).view(np.uint32) != flat.view(np.uint32))
            if not _few(len(bad), flat.size):
                continue
            bits = cost(u) + _EXCEPTION_BITS * len(bad)
            if bits < limit:
                best, limit = (m, u, bad), bits
        maps.append(best[0])
        cols.append(best)
    return _binary(axes, maps, [c[1] for c in cols], [c[2] for c in cols], trial)


def _binary(axes: list[np.ndarray], maps: list[tuple[int, int, int]], us: list[np.ndarray],
            bads: list[np.ndarray | None], trial) -> tuple[list, np.ndarray, np.ndarray] | None:
    """The axes still on their bit patterns tried on the binary grid (one trial coding of the
    sampled frames each way: the kernel's per-axis bytes, plus the raw remainder bits); then the
    plan of :func:`choose`."""
    maps, us = list(maps), list(us)
    todo = [a for a, m in enumerate(maps) if m[0] == MAP_BITS and binary_q(axes[a]) is not None]
    if trial is not None and todo:
        ks = {a: binary_k(axes[a], binary_q(axes[a])) for a in todo}
        field = np.stack(us, axis=-1)
        bits_size, frames = trial(field)
        for a in todo:
            field[..., a] = ks[a]
        bin_size, _ = trial(field)
        for a in todo:
            q = binary_q(axes[a])
            raw = int(_remainder_widths(ks[a][frames], q).sum())
            if bin_size[a] + raw < _BINARY_GAIN * bits_size[a]:
                maps[a], us[a] = (MAP_BINARY, q + Q_BIAS, 0), ks[a]
    if all(m[0] == MAP_BITS for m in maps):
        return None
    u = np.stack(us, axis=-1)
    exc = [b * 3 + axis for axis, b in enumerate(bads) if b is not None]
    return maps, u, np.sort(np.concatenate(exc)) if exc else np.zeros(0, np.int64)


def pack_remainders(x: np.ndarray, u: np.ndarray, maps: list[tuple[int, int, int]]) -> bytes:
    """u32 byte count and the remainder bits of the MAP_BINARY axes (values in (t, v, axis)
    order); empty when no axis is binary."""
    if not any(m[0] == MAP_BINARY for m in maps):
        return b""
    nb = np.zeros(u.shape, np.int64)
    r = np.zeros(u.shape, np.int64)
    for a, m in enumerate(maps):
        if m[0] == MAP_BINARY:
            nb[..., a], r[..., a] = binary_remainders(np.ascontiguousarray(x[..., a]), u[..., a], m[1] - Q_BIAS)
    data = pack_bits(nb, r)
    return struct.pack("<I", len(data)) + data


def binary_q(xa: np.ndarray) -> int | None:
    """MAP_BINARY's exponent Q for one axis: the spacing of its largest magnitude's binade
    (every |x| / 2^Q then truncates below 2^24); None for an axis of zeros."""
    top = float(np.abs(xa).max(initial=0.0))
    if top == 0.0:
        return None
    return max(int(np.frexp(top)[1]) - 1 - 23, -Q_BIAS)


def binary_k(xa: np.ndarray, q: int) -> np.ndarray:
    """MAP_BINARY's integers: ``trunc(x / 2^Q)`` (exact: a power-of-two scaling), signed."""
    return np.trunc(np.ldexp(xa.astype(np.float64), -q)).astype(np.int64)


def _remainder_widths(k: np.ndarray, q: int) -> np.ndarray:
    """Bits of each value's remainder below ``|k|·2^Q``: ``min(23 - floor(log2|k|), Q + 149)``,
    32 (the whole float32 pattern) for k = 0."""
    mag = np.abs(k)
    e = np.frexp(np.maximum(mag, 1).astype(np.float64))[1] - 1  # floor(log2 |k|), exact below 2^53
    return np.where(mag == 0, 32, np.minimum(23 - e, q + Q_BIAS)).astype(np.int64)


def binary_remainders(xa: np.ndarray, k: np.ndarray, q: int) -> tuple[np.ndarray, np.ndarray]:
    """(widths, values) of one MAP_BINARY axis: ``(|x| - |k|·2^Q) / ulp(x)``, or x's bit pattern
    where k = 0 (|x| < 2^Q: zeros of either sign, tiny values)."""
    nb = _remainder_widths(k, q)
    mag = np.abs(xa.astype(np.float64))
    ulp_exp = q - np.where(k == 0, 0, nb)
    r = np.ldexp(mag - np.ldexp(np.abs(k).astype(np.float64), q), -ulp_exp).astype(np.int64)
    r = np.where(k == 0, np.ascontiguousarray(xa, np.float32).view(np.uint32).astype(np.int64), r)
    return nb, r


def pack_bits(nb: np.ndarray, r: np.ndarray) -> bytes:
    """Values ``r`` of ``nb`` bits each (flat, in order; widths <= 32), MSB first, zero-padded to
    a byte."""
    nb, r = nb.reshape(-1), r.reshape(-1)
    keep = nb > 0  # values of the largest binade have no remainder
    nb, r = nb[keep], r[keep]
    parts = []
    step = 1 << 20  # values per pass: bounded temporaries (32 bytes a value)
    for a in range(0, len(nb), step):
        bits = np.unpackbits(r[a:a + step].astype(">u4").view(np.uint8)).reshape(-1, 32)
        parts.append(bits[np.arange(32) >= 32 - nb[a:a + step, None]])  # each value's low bits, in order
    return np.packbits(np.concatenate(parts)).tobytes() if parts else b""


def unpack_bits(data: bytes, nb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_bits` (``nb`` the widths, each <= 32; ``data`` long enough)."""
    nb = nb.reshape(-1).astype(np.int64)
    off = np.cumsum(nb) - nb
    buf = np.frombuffer(bytes(data) + bytes(8), np.uint8)
    out = np.zeros(len(nb), np.uint64)
    step = 1 << 20
    for a in range(0, len(nb), step):
        o, w = off[a:a + step], nb[a:a + step]
        word = np.zeros(len(o), np.uint64)
        for i in range(5):  # the 5 bytes from the value's first (<= 7 + 32 bits), big-endian
            word = (word << np.uint64(8)) | buf[(o >> 3) + i].astype(np.uint64)
        word = word << np.uint64(24) << (o & 7).astype(np.uint64)  # the value's first bit at bit 63
        out[a:a + step] = np.where(w > 0, word >> (64 - np.maximum(w, 1)).astype(np.uint64), 0)
    return out.astype(np.int64)


def binary_values(k: np.ndarray, r: np.ndarray, q: int, what: str) -> np.ndarray:
    """Float32 values of one MAP_BINARY axis from its integers and remainders (exact in float64)."""
    if k.size and np.abs(k).max() >= K_LIMIT:
        raise StreamError(f"{what}: lossless value out of range (corrupt)")
    nb = _remainder_widths(k, q)
    mag = np.ldexp(np.abs(k).astype(np.float64), q) + np.ldexp(r.astype(np.float64), q - nb)
    val = np.where(k < 0, -mag, mag)
    if val.size and np.abs(val).max() > float(np.finfo(np.float32).max):
        raise StreamError(f"{what}: lossless value out of range (corrupt)")
    out = val.astype(np.float32)
    zero = k == 0
    out[zero] = r[zero].astype(np.uint32).view(np.float32)
    return out


def pack_maps(maps: list[tuple[int, int, int]]) -> bytes:
    """The three mapping records (u8 kind, u8 a, i8 b)."""
    return b"".join(struct.pack("<BBb", *m) for m in maps)


def pack_exceptions(x: np.ndarray, exc: np.ndarray) -> bytes:
    """u32 count, u32 flat positions (ascending), u32 float32 bit patterns."""
    bits = np.ascontiguousarray(x, np.float32).reshape(-1).view(np.uint32)[exc]
    return struct.pack("<I", len(exc)) + exc.astype("<u4").tobytes() + bits.astype("<u4").tobytes()


def read_exceptions(r, total: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """The exception list of a mapped block (``r`` a ByteReader), checked: count within the
    chunk's values and the bytes left, positions ascending and inside, values finite."""
    (count,) = r.unpack("I")
    if count > total or 8 * count > r.remaining():
        raise StreamError(f"{what}: corrupt lossless exception list")
    pos = np.frombuffer(bytes(r.take(4 * count)), "<u4").astype(np.int64)
    bits = np.frombuffer(bytes(r.take(4 * count)), "<u4").astype(np.uint32)
    if count and (pos[-1] >= total or np.any(np.diff(pos) <= 0)):
        raise StreamError(f"{what}: corrupt lossless exception list (positions)")
    if count and not np.all(np.isfinite(bits.view(np.float32))):
        raise StreamError(f"{what}: corrupt lossless exception list (non-finite value)")
    return pos, bits


def block_version(block: bytes) -> int:
    """The stream version a residual block needs beyond version 4's rules: :data:`RIGID_VERSION`
    for a rigid pose block, :data:`GRID_RIGID_VERSION` for a rigid grid-first block,
    :data:`VERSION` for another lossless v2 block (mapped axes or float-domain prediction), else
    0 (``block`` starts with the residual mode byte)."""
    if len(block) > 4 and block[0] == 6 and block[4] & RIGID:
        return RIGID_VERSION
    if len(block) > 9 and block[0] == 4 and block[9] & GRID_RIGID:  # τ after the mode byte and the f64 step
        return GRID_RIGID_VERSION
    return VERSION if len(block) > 4 and block[0] == 6 and block[4] & (MAPPED | FLOAT_TEMPORAL) else 0


def _float_prediction(prev: list[np.ndarray], order: int) -> np.ndarray:
    """float32 prediction of a frame from the decoded frames before it (``prev[-1]`` the last,
    float32), in float64: ``a``; ``2a - b``; ``(3a - 3b) + c``, then rounded to float32."""
    a = prev[-1].astype(np.float64)
    if order == 1:
        return prev[-1]
    b = prev[-2].astype(np.float64)
    if order == 2:
        p = 2.0 * a - b
    else:
        p = (3.0 * a - 3.0 * b) + prev[-3].astype(np.float64)
    with np.errstate(over="ignore"):  # beyond float32's range: ±inf, a pattern like any other
        return p.astype(np.float32)


def _float_row(xa: np.ndarray, qa: np.ndarray, t: int, tmode: int) -> np.ndarray:
    """Frame ``t`` (>= 1) of one unmapped axis' field: ``u(x[t]) - u(prediction)``."""
    return qa[t] - float_to_ordered(_float_prediction([xa[t - k] for k in (3, 2, 1) if t >= k], min(tmode, t)))


def float_field(x: np.ndarray, q: np.ndarray, maps: list[tuple[int, int, int]], tmode: int) -> np.ndarray:
    """The kernel's field for :data:`FLOAT_TEMPORAL`: per unmapped axis, frame 0's ordered bits
    and then ``u(x[t]) - u(prediction)``; a mapped axis' integers ``q`` differenced as usual."""
    y = predict(q, tmode)
    for axis, m in enumerate(maps):
        if m[0] == MAP_BITS:
            xa, qa = np.ascontiguousarray(x[..., axis]), np.ascontiguousarray(q[..., axis])
            for t in range(1, len(x)):
                y[t, :, axis] = _float_row(xa, qa, t, tmode)
    return y


def float_unpredict(y: np.ndarray, tmode: int, what: str) -> np.ndarray:
    """Inverse of :func:`float_field` for one unmapped axis ``y`` [n, V]: float32 frames; refuses a
    value outside the bit patterns' range or a non-finite frame (its prediction would then depend
    on how a machine propagates NaN)."""
    out: list[np.ndarray] = []
    for t in range(len(y)):
        u = y[t] if t == 0 else y[t] + float_to_ordered(_float_prediction(out[-3:], min(tmode, t)))
        if u.size and (u.min() < -U_LIMIT or u.max() >= U_LIMIT):
            raise StreamError(f"{what}: lossless value out of range (corrupt)")
        f = ordered_to_float(u)
        if not np.all(np.isfinite(f)):
            raise StreamError(f"{what}: lossless value not finite (corrupt)")
        out.append(f)
    return np.stack(out) if out else np.zeros(y.shape, np.float32)


def decode_v2(y: np.ndarray, tmode: int, maps: list[tuple[int, int, int]] | None, float_temporal: bool,
              r, what: str) -> np.ndarray:
    """Float32 positions [n, V, 3] of a lossless v2 block from the kernel's field ``y``; reads the
    exception list (``r`` a ByteReader) when the block is mapped."""
    axes = maps or [(MAP_BITS, 0, 0)] * 3
    out = np.empty(y.shape, np.float32)
    ks = {}
    for axis, m in enumerate(axes):
        if float_temporal and m[0] == MAP_BITS:
            out[..., axis] = float_unpredict(np.ascontiguousarray(y[..., axis]), tmode, what)
            continue
        q = unpredict(y[..., axis], tmode, limit=None)  # inverse() / binary_values() check the range
        if m[0] == MAP_BINARY:
            if q.size and (q.min() <= -K_LIMIT or q.max() >= K_LIMIT):
                raise StreamError(f"{what}: lossless value out of range (corrupt)")
            ks[axis] = q
        else:
            out[..., axis] = inverse(q, *m, what=what)
    if maps is None:
        return out
    pos, bits = read_exceptions(r, y.size, what)
    if ks:
        nb = np.zeros(y.shape, np.int64)
        for axis, k in ks.items():
            nb[..., axis] = _remainder_widths(k, axes[axis][1] - Q_BIAS)
        (size,) = r.unpack("I")
        if size != (int(nb.sum()) + 7) // 8:
            raise StreamError(f"{what}: corrupt lossless remainder bits (length)")
        data = bytes(r.take(size))
        pad = -int(nb.sum()) % 8
        if pad and data[-1] & ((1 << pad) - 1):
            raise StreamError(f"{what}: corrupt lossless remainder bits (padding)")
        rem = unpack_bits(data, nb).reshape(y.shape)
        for axis, k in ks.items():
            out[..., axis] = binary_values(k, rem[..., axis], axes[axis][1] - Q_BIAS, what)
    out.reshape(-1).view(np.uint32)[pos] = bits
    return out


def choose_temporal(x: np.ndarray, q: np.ndarray, maps: list[tuple[int, int, int]], frames: np.ndarray,
                    int_rows, int_cost: int, cost) -> tuple[int, np.ndarray] | None:
    """(τ, field) of the float-domain prediction when its ``cost`` (the kernel's proxy of the
    rows of ``frames``, the frames the integer choice of τ sampled; its cost ``int_cost``) is
    clearly lower; None otherwise, or when every axis is mapped (nothing to predict in float).
    ``int_rows(τ)``: the integer-differenced rows of ``frames`` (the mapped axes keep them). τ = 1
    is not tried: its float prediction is the previous value itself, the integer delta."""
    if all(m[0] != MAP_BITS for m in maps) or len(x) < 3:
        return None
    axes = [a for a, m in enumerate(maps) if m[0] == MAP_BITS]
    cols = {a: (np.ascontiguousarray(x[..., a]), np.ascontiguousarray(q[..., a])) for a in axes}
    best = None
    for tmode in (2, 3) if len(x) > 3 else (2,):
        rows = int_rows(tmode)
        for a in axes:
            for i, t in enumerate(frames):
                rows[i, :, a] = _float_row(*cols[a], int(t), tmode)
        c = cost(rows)
        if c < _FLOAT_GAIN * int_cost and (best is None or c < best[0]):
            best = (c, tmode)
    return None if best is None else (best[1], float_field(x, q, maps, best[1]))


def describe_chunk(head: bytes) -> str | None:
    """What a chunk payload (its first 16 bytes, from the kind byte) holds when it is a lossless
    v2 block, for ``vcm info``: ``"x 1e-6, y 1e-6, z 6 digits"`` (the axes' grids), ``"float
    prediction"`` or both; None for any other chunk, or a record a reader would refuse."""
    block = head[1:]
    # kind byte: no LATENTS, no REFERENCE, residual coding 7 (lossless, r = 6)
    if len(head) < 6 or head[0] != 7 << 1 or block_version(block) not in (VERSION, RIGID_VERSION):
        return None
    parts = []
    if block[4] & MAPPED:
        if len(block) < 14:
            return None
        for axis, off in zip("xyz", (5, 8, 11), strict=True):
            kind, a, b = struct.unpack_from("<BBb", block, off)
            try:
                check_map(kind, a, b, "")
            except StreamError:
                return None
            grid = {MAP_BITS: "bits", MAP_FIXED: f"1e-{a}", MAP_DIGITS: f"{a} digits",
                    MAP_BINARY: f"2^{a - Q_BIAS}"}[kind]
            parts.append(f"{axis} {grid}")
    if block[4] & FLOAT_TEMPORAL:
        parts.append("float prediction")
    if block[4] & RIGID:
        if len(block) < 15:
            return None
        parts.append(f"rigid pose prediction (W {block[14] or 'all'})")
    return ", ".join(parts)
