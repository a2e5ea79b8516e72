"""The building blocks of the connectivity coding (vcm.codec.connectivity): bucketed integers
with a raw low-bit string, copy-coded symbol blocks, chains resolved by pointer jumping, and
the body writer / reader that put integer blocks (vcm.codec.entropy) in order. Byte layout:
docs/format-topology.md (§3.1, §3.5).
"""

from __future__ import annotations

import numpy as np

from vcm.codec.entropy import (
    ALL_METHODS,
    MAX_HIST_BINS,
    METHOD_CATEGORICAL,
    ByteReader,
    decode_ints,
    encode_ints,
)
from vcm.errors import StreamError

#: A copy-coded block's symbols below COPY_WINDOW repeat one of the previous COPY_WINDOW items.
COPY_WINDOW = 8
#: Values below this are their own symbol; larger ones are a bit-length class plus raw bits.
EXACT = 16
#: Symbols of the bucketed unsigned coding (values up to 2**32 - 1).
N_BUCKET_SYMBOLS = EXACT + 2 * (32 - 5) + 2
#: Blocks at least this long with a small alphabet are coded with histograms only.
LONG_BLOCK = 1 << 16
#: Most pointer-jumping rounds: chains are shorter than 2**27 corners (docs/security.md caps).
MAX_ROUNDS = 40


def bucket(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(symbol, low bits, bit count)`` of non-negative ints below 2**32."""
    x = np.asarray(x, np.int64)
    sym = x.copy()
    low = np.zeros(x.size, np.int64)
    nbits = np.zeros(x.size, np.int64)
    big = np.flatnonzero(x >= EXACT)
    if big.size:
        xb = x[big]
        b = np.frexp(xb.astype(np.float64))[1].astype(np.int64)  # bit length, exact below 2**53
        nb = b - 2
        sym[big] = EXACT + 2 * (b - 5) + ((xb >> nb) & 1)
        low[big] = xb & ((np.int64(1) << nb) - 1)
        nbits[big] = nb
    return sym, low, nbits


def bucket_symbols(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(symbol, bit count)`` of :func:`bucket` as uint8, without the low bits."""
    x = np.asarray(x, np.int64)
    sym = np.minimum(x, EXACT).astype(np.uint8)  # the large ones are set below
    nbits = np.zeros(x.size, np.uint8)
    big = np.flatnonzero(x >= EXACT)
    if big.size:
        xb = x[big]
        b = np.frexp(xb.astype(np.float64))[1].astype(np.int64)
        sym[big] = EXACT + 2 * (b - 5) + ((xb >> (b - 2)) & 1)
        nbits[big] = b - 2
    return sym, nbits


def unbucket(sym: np.ndarray, low: np.ndarray) -> np.ndarray:
    """The values of bucket symbols ``sym`` with their low bits ``low`` (inverse of :func:`bucket`)."""
    val = sym.astype(np.int64)
    big = np.flatnonzero(sym >= EXACT)
    if big.size:
        s = sym[big] - EXACT
        b = s // 2 + 5
        val[big] = (np.int64(1) << (b - 1)) | ((s % 2) << (b - 2)) | low[big]
    return val


def bucket_bits(sym: np.ndarray) -> np.ndarray:
    """How many raw low bits each bucket symbol carries."""
    return np.where(sym >= EXACT, (sym - EXACT) // 2 + 3, 0)


def pack_bits(values: np.ndarray, nbits: np.ndarray) -> bytes:
    """Concatenate each value's ``nbits`` low bits, least significant first, into bytes."""
    has = np.flatnonzero(nbits)
    values, nbits = values[has], nbits[has]
    total = int(nbits.sum())
    bits = np.zeros(total, np.uint8)
    start = np.cumsum(nbits) - nbits
    for k in range(int(nbits.max(initial=0))):
        m = nbits > k
        bits[start[m] + k] = (values[m] >> k) & 1
    return np.packbits(bits, bitorder="little").tobytes()


def unpack_bits(data: memoryview, nbits: np.ndarray, what: str) -> np.ndarray:
    """Split ``data`` into fields of ``nbits`` bits (inverse of :func:`pack_bits`); the length
    and the zero padding are checked."""
    total = int(nbits.sum())
    if len(data) != (total + 7) // 8:
        raise StreamError(f"{what}: raw bits have the wrong length (corrupt)")
    raw = np.frombuffer(data, np.uint8)
    if total % 8 and raw[-1] >> (total % 8):
        raise StreamError(f"{what}: raw bits have nonzero padding (corrupt)")
    out = np.zeros(nbits.size, np.int64)
    has = np.flatnonzero(nbits)
    if has.size:
        nb = nbits[has]
        start = np.cumsum(nb) - nb
        padded = np.concatenate([raw, np.zeros(8, np.uint8)]).astype(np.uint64)
        # the 8 bytes from each field's first byte, as one little-endian word (fields < 40 bits)
        first = start // 8
        word = np.zeros(has.size, np.uint64)
        for t in range(8):
            word |= padded[first + t] << np.uint64(8 * t)
        word >>= (start % 8).astype(np.uint64)
        out[has] = (word & ((np.uint64(1) << nb.astype(np.uint64)) - np.uint64(1))).astype(np.int64)
    return out


def zigzag(x: np.ndarray) -> np.ndarray:
    """Signed to unsigned: 0, -1, 1, -2, ... -> 0, 1, 2, 3, ..."""
    return np.where(x >= 0, 2 * x, -2 * x - 1)


def unzigzag(z: np.ndarray) -> np.ndarray:
    """Inverse of :func:`zigzag`."""
    return np.where(z % 2 == 0, z // 2, -(z + 1) // 2)


def argmin_rows(cost: np.ndarray) -> np.ndarray:
    """``np.argmin(cost, axis=0)`` (first minimum) for a few long rows, row by row: much faster
    than numpy's strided reduction over the short axis."""
    best = cost[0].copy()
    arg = np.zeros(cost.shape[1], np.int64)
    for o in range(1, cost.shape[0]):
        better = cost[o] < best
        best[better] = cost[o][better]
        arg[better] = o
    return arg


class Body:
    """Collects the entropy-coded blocks and the raw low bits of a body, in order."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.low: list[np.ndarray] = []
        self.nbits: list[np.ndarray] = []

    def symbols(self, sym: np.ndarray, ctx: np.ndarray | None = None, n_ctx: int = 1) -> None:
        """Append one integer block of ``sym`` (contexts ``ctx`` of ``n_ctx``)."""
        # a long block of a small alphabet: the histogram method wins, skip trying the others
        small = sym.size >= LONG_BLOCK and int(sym.max()) - int(sym.min()) < MAX_HIST_BINS
        self.parts.append(encode_ints(sym, ctx, n_ctx, (METHOD_CATEGORICAL,) if small else ALL_METHODS))

    def bucketed(self, x: np.ndarray, ctx: np.ndarray | None = None, n_ctx: int = 1) -> None:
        """Append the bucket symbols of ``x`` as a block; their low bits go to the raw string."""
        sym, low, nb = bucket(x)
        self.symbols(sym, ctx, n_ctx)
        keep = nb > 0  # only the values with low bits are needed at finish()
        self.low.append(low[keep]), self.nbits.append(nb[keep])

    def finish(self) -> bytes:
        """The blocks, then the raw low bits of the bucketed ones."""
        bits = pack_bits(np.concatenate(self.low), np.concatenate(self.nbits))
        return b"".join(self.parts) + len(bits).to_bytes(4, "little") + bits


class BodyReader:
    """Reads a body's blocks in order; bucketed values get their low bits at :meth:`finish`."""

    def __init__(self, r: ByteReader, what: str) -> None:
        self.r, self.what = r, what
        self.syms: list[np.ndarray] = []

    def symbols(self, n: int, n_sym: int, ctx: np.ndarray | None = None, n_ctx: int = 1) -> np.ndarray:
        """The next block's ``n`` symbols, each checked to lie in ``0 .. n_sym - 1``."""
        sym = decode_ints(self.r, n, None if ctx is None else ctx.astype(np.int64), n_ctx)
        if sym.size and (sym.min() < 0 or sym.max() >= n_sym):
            raise StreamError(f"{self.what}: connectivity symbol out of range (corrupt)")
        return sym

    def bucketed(self, n: int, ctx: np.ndarray | None = None, n_ctx: int = 1) -> np.ndarray:
        """The bucket symbols now (symbols below 16 are the values themselves)."""
        sym = self.symbols(n, N_BUCKET_SYMBOLS, ctx, n_ctx)
        self.syms.append(sym)
        return sym

    def finish(self) -> list[np.ndarray]:
        """The values of every :meth:`bucketed` block, in order."""
        allsym = np.concatenate(self.syms)
        nbits = bucket_bits(allsym)
        (nbytes,) = self.r.unpack("I")
        values = unbucket(allsym, unpack_bits(self.r.take(nbytes), nbits, self.what))
        return np.split(values, np.cumsum([s.size for s in self.syms])[:-1])


def resolve(ref: np.ndarray, off: np.ndarray, what: str) -> np.ndarray:
    """Values of ``value[p] = value[ref[p]] + off[p]`` (roots: ``ref[p] == p``, value ``off[p]``)."""
    n = ref.size
    ref = ref.astype(np.int32, copy=False)  # n <= 2**27: halves the memory traffic of every round
    val = off.copy()
    done = ref == np.arange(n, dtype=np.int32)
    todo = np.flatnonzero(~done).astype(np.int32)
    for _ in range(MAX_ROUNDS):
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


def entropy_bits(sym: np.ndarray, ctx: np.ndarray | None) -> float:
    """Empirical entropy of ``sym`` in bits, per context, plus 16 bits per histogram bin."""
    key = sym if ctx is None else sym * 64 + ctx
    _, counts = np.unique(key, return_counts=True)
    return float(-(counts * np.log2(counts / counts.sum())).sum() + 16 * counts.size) if counts.size else 0.0


def copy_code(values: np.ndarray, n_values: int, ctx: np.ndarray | None = None) -> np.ndarray:
    """Copy-coded symbols: ``k - 1`` for "the value of item i - k" (k = 1..COPY_WINDOW), else
    COPY_WINDOW + the value; per item the cheaper by the frequencies of a previous pass, and
    no copies at all where that is estimated smaller."""
    n = values.size
    usable = np.zeros((COPY_WINDOW, n), bool)
    for k in range(1, COPY_WINDOW + 1):
        usable[k - 1, k:] = values[k:] == values[:-k]
    literal = COPY_WINDOW + values
    # first pass: the nearest copy wherever there is one
    nearest = np.full(n, -1, np.int64)
    for k in range(COPY_WINDOW, 0, -1):
        nearest[usable[k - 1]] = k - 1
    sym = np.where(nearest >= 0, nearest, literal)
    for _ in range(2):
        hist = np.bincount(sym, minlength=COPY_WINDOW + n_values) + 0.5
        bits = -np.log2(hist / hist.sum())
        best, best_cost = nearest.copy(), np.where(nearest >= 0, bits[np.maximum(nearest, 0)], np.inf)
        for k in range(COPY_WINDOW):
            better = usable[k] & (bits[k] < best_cost)
            best[better], best_cost[better] = k, bits[k]
        sym = np.where(best_cost < bits[literal], best, literal)
    return sym if entropy_bits(sym, ctx) < entropy_bits(literal, ctx) else literal


def copy_decode(sym: np.ndarray, what: str) -> np.ndarray:
    """The values of copy-coded symbols (copies resolved as chains)."""
    i = np.arange(sym.size, dtype=np.int64)
    literal = sym >= COPY_WINDOW
    if np.any(~literal & (sym >= i)):
        raise StreamError(f"{what}: connectivity copies an item before the first (corrupt)")
    return resolve(np.where(literal, i, i - sym - 1), np.where(literal, sym - COPY_WINDOW, 0), what)
