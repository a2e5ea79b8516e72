"""Entropy coding of integer symbols with constriction's ANS coder.

One *block* codes ``n`` integer symbols, each with a context id in ``[0, n_ctx)``; every
context has its own quantised Laplace or Gaussian (location, scale) stored in the block as
float16. The encoder fits the parameters to the symbols it codes (two-pass, per chunk) and
keeps whichever family is smaller; a symbol range too wide for a leaky quantised model falls
back to zlib-compressed int32. Block layout: docs/format.md (section 3) ("Integer block").
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence

import constriction
import numpy as np

from vcm.errors import StreamError

METHOD_EMPTY, METHOD_LAPLACE, METHOD_GAUSSIAN, METHOD_RAW, METHOD_CONST, METHOD_CATEGORICAL = range(6)
ALL_METHODS = (METHOD_LAPLACE, METHOD_GAUSSIAN, METHOD_CATEGORICAL)
#: Most bins one context's histogram may have (wider: the parametric models are used).
MAX_HIST_BINS = 4096

#: Widest symbol range coded with a model: constriction's models use 24-bit probabilities and
#: give every symbol in range a nonzero share, so a wider range would waste rate (or fail).
MAX_MODEL_RANGE = 1 << 18
_F16_MAX = 65000.0
_MIN_SCALE = 0.01


class ByteReader:
    """Bounds-checked little-endian reads from a bytes-like object.

    Every read that would pass the end raises :class:`StreamError`, so a corrupt length can
    never become an IndexError or an oversized allocation.
    """

    def __init__(self, data: bytes | memoryview, pos: int = 0, what: str = "chunk") -> None:
        self.data = memoryview(data)
        self.pos = pos
        self.what = what

    def remaining(self) -> int:
        return len(self.data) - self.pos

    def take(self, n: int) -> memoryview:
        if n < 0 or n > self.remaining():
            raise StreamError(f"{self.what} is truncated or corrupt (needs {n} more bytes)")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt: str) -> tuple:
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt)))

    def u8(self) -> int:
        return self.unpack("B")[0]

    def peek_u8(self) -> int:
        """The next byte without consuming it, or -1 at the end."""
        return self.data[self.pos] if self.pos < len(self.data) else -1

    def u32(self) -> int:
        return self.unpack("I")[0]

    def array(self, dtype: str, count: int) -> np.ndarray:
        dt = np.dtype(dtype)
        return np.frombuffer(self.take(count * dt.itemsize), dtype=dt, count=count)


def _fit(symbols: np.ndarray, ctx: np.ndarray, n_ctx: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-context mean and mean absolute deviation / std, as float16-representable values."""
    x = symbols.astype(np.float64)
    cnt = np.bincount(ctx, minlength=n_ctx).astype(np.float64)
    safe = np.maximum(cnt, 1.0)
    loc = np.bincount(ctx, x, minlength=n_ctx) / safe
    loc = np.clip(loc, -_F16_MAX, _F16_MAX).astype(np.float16)
    dev = x - loc.astype(np.float64)[ctx]
    mad = np.bincount(ctx, np.abs(dev), minlength=n_ctx) / safe
    std = np.sqrt(np.bincount(ctx, dev * dev, minlength=n_ctx) / safe)
    return loc, np.stack([mad, std])


def _scale16(s: np.ndarray) -> np.ndarray:
    return np.clip(s, _MIN_SCALE, _F16_MAX).astype(np.float16)


def _family(method: int, lo: int, hi: int):
    m = constriction.stream.model
    return m.QuantizedLaplace(lo, hi) if method == METHOD_LAPLACE else m.QuantizedGaussian(lo, hi)


def _categorical(probs: np.ndarray):
    return constriction.stream.model.Categorical(probs / probs.sum(), perfect=False)


def _hist_counts(counts: np.ndarray) -> np.ndarray:
    """Counts scaled into u16, keeping every observed symbol nonzero."""
    m = counts.max(initial=0)
    if m <= 65535:
        return counts.astype(np.uint16)
    return np.where(counts > 0, np.maximum(1, np.round(counts * (65535 / m))), 0).astype(np.uint16)


def _segments(n: int, segment: int | Sequence[int] | None) -> list[tuple[int, int]]:
    """Segment bounds: equal lengths (an int), the given lengths (a sequence), or one."""
    if segment is not None and not isinstance(segment, (int, np.integer)):
        ends = np.cumsum(np.asarray(segment, np.int64))
        if len(ends) == 0 or ends[-1] != n:
            raise ValueError("segment lengths do not add up to the symbol count")
        starts = np.r_[0, ends[:-1]]
        return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True) if b > a]
    seg = n if not segment else int(segment)
    return [(a, min(a + seg, n)) for a in range(0, n, seg)]


def _histograms(s: np.ndarray, c: np.ndarray, n_ctx: int):
    """Per-context alphabets and counts: ``(lo, nbins, offsets, counts, used)``, or None when a
    context's range is wider than :data:`MAX_HIST_BINS`."""
    lo = np.full(n_ctx, np.iinfo(np.int64).max)
    hi = np.full(n_ctx, np.iinfo(np.int64).min)
    np.minimum.at(lo, c, s)
    np.maximum.at(hi, c, s)
    used = hi >= lo
    # At least two bins: constriction's Categorical refuses a one-symbol alphabet.
    nb = np.where(used, np.maximum(hi - lo + 1, 2), 0)
    if nb.max() > MAX_HIST_BINS:
        return None
    lo = np.where(used, lo, 0)
    off = np.concatenate([[0], np.cumsum(nb)])
    counts = np.bincount(off[c] + s - lo[c], minlength=int(off[-1]))
    return lo, nb, off, counts, used


def _encode_categorical(
    s: np.ndarray, c: np.ndarray, n_ctx: int, segment: int | Sequence[int] | None
) -> bytes | None:
    """Per-context histograms; symbols pushed so that the decoder reads segment by segment
    and, inside a segment, context by context (ascending)."""
    hist = _histograms(s, c, n_ctx)
    if hist is None:
        return None
    lo, nb, off, counts, used = hist
    q16 = _hist_counts(counts)
    models = {int(k): _categorical(q16[off[k] : off[k + 1]].astype(np.float64)) for k in np.flatnonzero(used)}
    coder = constriction.stream.stack.AnsCoder()
    for a, b in reversed(_segments(s.size, segment)):
        ss, cc = s[a:b], c[a:b]
        order = np.argsort(cc, kind="stable")
        cs = cc[order]
        keys, starts = np.unique(cs, return_index=True)
        ends = np.append(starts[1:], cs.size)
        for k, i0, i1 in reversed(list(zip(keys, starts, ends, strict=True))):
            vals = (ss[order[i0:i1]] - lo[k]).astype(np.int32)
            coder.encode_reverse(vals, models[int(k)])
    words = coder.get_compressed().astype("<u4")
    meta = np.zeros(n_ctx, dtype=[("lo", "<i4"), ("nb", "<u2")])
    meta["lo"], meta["nb"] = lo, nb
    return b"".join(
        [
            struct.pack("<BI", METHOD_CATEGORICAL, n_ctx),
            meta.tobytes(),
            q16.astype("<u2").tobytes(),
            struct.pack("<I", words.size),
            words.tobytes(),
        ]
    )


def _categorical_estimate(s: np.ndarray, c: np.ndarray, n_ctx: int) -> float | None:
    """Size in bytes the histogram method would take (entropy + tables), without coding."""
    hist = _histograms(s, c, n_ctx)
    if hist is None:
        return None
    _, nb, off, counts, _ = hist
    counts = counts.astype(np.float64)
    totals = np.bincount(c, minlength=n_ctx).astype(np.float64)
    owner = np.repeat(np.arange(n_ctx), nb)
    nz = counts > 0
    bits = -(counts[nz] * np.log2(counts[nz] / totals[owner[nz]])).sum()
    return bits / 8 + 6 * n_ctx + 2 * off[-1] + 9


def encode_ints(
    symbols: np.ndarray,
    ctx: np.ndarray | None = None,
    n_ctx: int = 1,
    methods: tuple[int, ...] = ALL_METHODS,
    segment: int | Sequence[int] | None = None,
) -> bytes:
    """Encode integer ``symbols`` (any shape, flattened C-order) with per-context models.

    Args:
        symbols: integer array; values must fit in int32.
        ctx: context id per symbol (same size), or None for a single context.
        n_ctx: number of contexts; the decoder must pass the same value.
        methods: model families to try; the smallest encoding wins.
        segment: the decoder will read the block in segments of this many symbols, or of
            these lengths (each call may bring its own contexts); needed by the histogram
            method's symbol order.
    """
    s = np.ascontiguousarray(symbols, np.int64).reshape(-1)
    if s.size == 0:
        return bytes([METHOD_EMPTY])
    c = np.zeros(s.size, np.int64) if ctx is None else np.asarray(ctx, np.int64).reshape(-1)
    lo, hi = int(s.min()), int(s.max())
    if lo < -(1 << 31) or hi >= (1 << 31):
        raise ValueError("symbols do not fit in int32")
    if lo == hi:
        # constriction's quantised models need a support of at least two symbols.
        return struct.pack("<Bi", METHOD_CONST, lo)
    best: bytes | None = None
    if hi - lo <= MAX_MODEL_RANGE:
        s32 = s.astype(np.int32)
        loc, spreads = _fit(s, c, n_ctx)
        loc64 = loc.astype(np.float64)[c]
        for method in methods:
            if method == METHOD_CATEGORICAL:
                # Coding histograms segment by segment is the slow part: skip it when its
                # exact size estimate cannot beat what another method already reached.
                est = _categorical_estimate(s, c, n_ctx) if best is not None else 0.0
                if est is None or (best is not None and est > len(best) * 1.002 + 16):
                    continue
                blob = _encode_categorical(s, c, n_ctx, segment)
                if blob is not None and (best is None or len(blob) < len(best)):
                    best = blob
                continue
            # Laplace scale b is the mean absolute deviation; Gaussian takes the std.
            scale = _scale16(spreads[0] if method == METHOD_LAPLACE else spreads[1])
            coder = constriction.stream.stack.AnsCoder()
            coder.encode_reverse(s32, _family(method, lo, hi), loc64, scale.astype(np.float64)[c])
            words = coder.get_compressed().astype("<u4")
            blob = b"".join(
                [
                    struct.pack("<BIii", method, n_ctx, lo, hi),
                    loc.astype("<f2").tobytes(),
                    scale.astype("<f2").tobytes(),
                    struct.pack("<I", words.size),
                    words.tobytes(),
                ]
            )
            if best is None or len(blob) < len(best):
                best = blob
    # zlib is the fallback for ranges the models cannot cover; on small blocks it is cheap
    # enough to try anyway (it can win when the model side information dominates).
    if best is None or s.size <= 4096:
        raw = zlib.compress(s.astype("<i4").tobytes(), 6)
        if best is None or len(raw) + 5 < len(best):
            best = struct.pack("<BI", METHOD_RAW, len(raw)) + raw
    return best


class IntBlockDecoder:
    """Decodes one block written by :func:`encode_ints` in consecutive segments.

    Segments let the caller compute each segment's contexts from symbols already decoded
    (e.g. the previous frame's residual magnitudes), which one-shot decoding cannot.
    """

    def __init__(self, r: ByteReader, n: int, n_ctx: int = 1) -> None:
        self.n, self.done, self.what = n, 0, r.what
        self.method = method = r.u8()
        self._all: np.ndarray | None = None
        if method == METHOD_EMPTY:
            if n != 0:
                raise StreamError(f"{r.what}: empty symbol block where {n} symbols are expected")
            self._all = np.zeros(0, np.int64)
        elif method == METHOD_CONST:
            (value,) = r.unpack("i")
            self._all = np.full(n, value, np.int64)
        elif method == METHOD_RAW:
            (zlen,) = r.unpack("I")
            z = bytes(r.take(zlen))
            try:
                d = zlib.decompressobj()
                raw = d.decompress(z, n * 4)  # max_length: corrupt data cannot expand past n
            except zlib.error as e:
                raise StreamError(f"{r.what}: corrupt raw symbol block ({e})") from None
            if len(raw) != n * 4 or d.unconsumed_tail or not d.eof:
                raise StreamError(f"{r.what}: raw symbol block has the wrong length")
            self._all = np.frombuffer(raw, "<i4").astype(np.int64)
        elif method in (METHOD_LAPLACE, METHOD_GAUSSIAN):
            got_ctx, lo, hi = r.unpack("Iii")
            if got_ctx != n_ctx:
                raise StreamError(f"{r.what}: block has {got_ctx} contexts, expected {n_ctx}")
            if lo >= hi or hi - lo > MAX_MODEL_RANGE:
                raise StreamError(f"{r.what}: invalid symbol range [{lo}, {hi}]")
            self.loc = r.array("<f2", n_ctx).astype(np.float64)
            self.scale = r.array("<f2", n_ctx).astype(np.float64)
            if not (
                np.all(np.isfinite(self.loc)) and np.all(np.isfinite(self.scale)) and np.all(self.scale > 0)
            ):
                raise StreamError(f"{r.what}: invalid entropy-model parameters")
            (n_words,) = r.unpack("I")
            words = r.array("<u4", n_words).astype(np.uint32)
            self.family = _family(method, lo, hi)
            self.coder = self._guard(lambda: constriction.stream.stack.AnsCoder(words))
        elif method == METHOD_CATEGORICAL:
            (got_ctx,) = r.unpack("I")
            if got_ctx != n_ctx:
                raise StreamError(f"{r.what}: block has {got_ctx} contexts, expected {n_ctx}")
            meta = r.array("<i4,<u2", n_ctx)
            self.lo = meta["f0"].astype(np.int64)
            nb = meta["f1"].astype(np.int64)
            if nb.max(initial=0) > MAX_HIST_BINS or np.any(nb == 1):
                raise StreamError(f"{r.what}: histogram too wide (corrupt)")
            off = np.concatenate([[0], np.cumsum(nb)])
            q16 = r.array("<u2", int(off[-1])).astype(np.float64)
            self.models = {}
            for k in np.flatnonzero(nb):
                h = q16[off[k] : off[k + 1]]
                if h.sum() <= 0:
                    raise StreamError(f"{r.what}: empty histogram (corrupt)")
                self.models[int(k)] = self._guard(lambda h=h: _categorical(h))
            (n_words,) = r.unpack("I")
            words = r.array("<u4", n_words).astype(np.uint32)
            self.coder = self._guard(lambda: constriction.stream.stack.AnsCoder(words))
        else:
            raise StreamError(f"{r.what}: unknown entropy-coding method {method}")

    def _guard(self, fn):
        try:
            return fn()
        except (ValueError, RuntimeError, OverflowError, TypeError) as e:
            raise StreamError(f"{self.what}: corrupt entropy-coded data ({e})") from None
        except BaseException as e:
            # A Rust panic arrives as pyo3's PanicException (a BaseException): report it as
            # corruption rather than letting it escape as a crash.
            if type(e).__name__ == "PanicException":
                raise StreamError(f"{self.what}: corrupt entropy-coded data") from None
            raise

    def next(self, m: int, ctx: np.ndarray | None = None) -> np.ndarray:
        """The next ``m`` symbols (int64), modelled with per-symbol contexts ``ctx``."""
        if self.done + m > self.n:
            raise ValueError("decoding past the end of the block")
        a = self.done
        self.done += m
        if self._all is not None:
            return self._all[a : a + m]
        c = np.zeros(m, np.int64) if ctx is None else np.asarray(ctx, np.int64).reshape(-1)
        if c.size != m:
            raise ValueError("context array does not match the symbol count")
        if self.method == METHOD_CATEGORICAL:
            out = np.empty(m, np.int64)
            order = np.argsort(c, kind="stable")
            cs = c[order]
            keys, starts = np.unique(cs, return_index=True)
            ends = np.append(starts[1:], cs.size)
            for k, i0, i1 in zip(keys, starts, ends, strict=True):
                model = self.models.get(int(k))
                if model is None:
                    raise StreamError(f"{self.what}: symbol in a context with no histogram")
                vals = self._guard(lambda model=model, n=int(i1 - i0): self.coder.decode(model, n))
                out[order[i0:i1]] = np.asarray(vals, np.int64) + self.lo[k]
            return out
        out = self._guard(lambda: self.coder.decode(self.family, self.loc[c], self.scale[c]))
        return np.asarray(out, np.int64)

    def finish(self) -> None:
        """Check that the block was consumed exactly (extra data means corruption)."""
        if self._all is None and not self._guard(self.coder.is_empty):
            raise StreamError(f"{self.what}: entropy-coded data does not end where expected")


def decode_ints(r: ByteReader, n: int, ctx: np.ndarray | None = None, n_ctx: int = 1) -> np.ndarray:
    """Decode one block of ``n`` symbols written by :func:`encode_ints` (int64 array).

    ``ctx``/``n_ctx`` must equal the encoder's. Corruption surfaces as :class:`StreamError`.
    """
    d = IntBlockDecoder(r, n, n_ctx)
    out = d.next(n, ctx)
    d.finish()
    return out
