"""Rows of float32 numbers as text, byte for byte what ``"%.9g" % value`` gives, without a
Python call per number.

The OBJ and OFF writers print every coordinate with ``%.9g`` (nine significant digits
identify a float32). Python's ``%`` operator spends about 200 ns on each, and writing a
sequence as OBJ frames cost ten times decoding it (docs/bench/cli-speed.md). Here numpy
finds the nine digits and the decimal exponent of every value at once (the digits through
tables of four-digit groups), lays each number out in a grid of character slots (sign,
leading ``0.000``, each digit with a possible point after it, exponent), zero where a
number does not use a slot, drops the slots no number of the batch uses, and packs the
nonzero bytes into the text with one boolean index. That packing is most of the cost, so
:func:`frames_text` formats many frames per call.

Exactness: the digits come from ``rint(|x| * 10**k)`` in float64, which is the correctly
rounded digit string unless the scaled value lies within 1e-5 of a rounding midpoint
(float64 is off by well under 1e-6 there); those few values are formatted by Python's own
``%.8e``, and a table with anything not finite by ``%.9g``. tests/test_formats.py compares
the output with ``%.9g`` on random float32 bit patterns and on the edges of every case.
"""

from __future__ import annotations

import numpy as np

_DIGITS = 9
#: 10**k for k = -45 .. 59, each the float64 nearest it (Python's int and int/int division
#: round correctly): ``|x| * 10**k`` is then within two roundings of exact.
_K0 = 45
_POW10 = np.array([float(10**k) if k >= 0 else 1 / 10**-k for k in range(-_K0, 60)])
_ZERO, _DOT, _MINUS, _PLUS, _E = (ord(c) for c in "0.-+e")
#: Slots of one number: sign, "0", ".", three zeros (fixed notation below 1), then each
#: digit followed by a possible ".", then "e", the exponent's sign and two exponent digits.
_WIDTH = 6 + 2 * _DIGITS + 4
#: Digit g (0 = most significant) of each four-digit group 0000 .. 9999, and the index of
#: its last nonzero digit (-1 for 0000).
_GROUP = np.arange(10_000)
_GROUP_DIGIT = np.stack([(_GROUP // 10 ** (3 - g)) % 10 for g in range(4)]).astype(np.uint8)
_GROUP_LAST = np.where(_GROUP_DIGIT[3] != 0, 3, np.where(_GROUP_DIGIT[2] != 0, 2, np.where(
    _GROUP_DIGIT[1] != 0, 1, np.where(_GROUP_DIGIT[0] != 0, 0, -1)))).astype(np.int8)


#: Rows formatted at once (:func:`frames_text` groups small frames up to it, :func:`rows_text`
#: splits a larger table): enough that numpy's per-call costs vanish, few enough that the
#: character grid and its copies stay under about 100 MB (a million-vertex frame is four).
ROWS_PER_CALL = 1 << 18


def _digits(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For finite ``a > 0`` (float64 of float32 values): the nine significant digits as an
    integer in [10**8, 10**9), the decimal exponent, and where float64 could not decide the
    rounding (the caller formats those with Python).

    ``p = |x| * 10**(8 - exp)`` carries two roundings, a relative error below 2.3e-16, so
    under 2.3e-7 at ``p < 10**9``: ``rint(p)`` is the correctly rounded digit string unless
    ``p`` lies within 1e-5 of a midpoint, and those are flagged."""
    exp = np.floor(np.log10(a)).astype(np.int64)
    p = a * _POW10[_K0 + _DIGITS - 1 - exp]
    r = np.rint(p)
    off = (r >= 10.0**_DIGITS) | (r < 10.0 ** (_DIGITS - 1))
    if off.any():  # log10 one off next to a power of ten, or rounding up to 10**9
        i = np.flatnonzero(off)
        e = exp[i] + (r[i] >= 10.0**_DIGITS) - (r[i] < 10.0 ** (_DIGITS - 1))
        exp[i] = e
        p[i] = a[i] * _POW10[_K0 + _DIGITS - 1 - e]
        r[i] = np.rint(p[i])
    unsure = (np.abs(p - np.floor(p) - 0.5) < 1e-5) | (r < 10.0 ** (_DIGITS - 1)) | \
        (r >= 10.0**_DIGITS)
    return r.astype(np.int64), exp, unsure


def _exact(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Digits and exponent of each value from Python's correctly rounded ``%.8e``."""
    digits, exps = np.empty(values.size, np.int64), np.empty(values.size, np.int64)
    for i, v in enumerate(values.tolist()):
        text = f"{abs(v):.8e}"
        digits[i], exps[i] = int(text[0] + text[2:10]), int(text[11:])
    return digits, exps


def format_g9(values: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``[W, N]`` uint8 character slots (into ``out`` when given), slot-major (each slot one
    contiguous write), zero where unused: value ``i``'s nonzero slots, in order, are
    ``"%.9g" % values[i]`` (finite values; see :func:`rows_text`)."""
    x = np.asarray(values, np.float32).astype(np.float64).ravel()
    n = x.size
    a = np.abs(x)
    nonzero = a > 0
    if nonzero.all():
        digits, exp, unsure = _digits(a)
        if unsure.any():
            digits[unsure], exp[unsure] = _exact(a[unsure])
    else:
        digits = np.zeros(n, np.int64)  # zero: nine zero digits, of which "0" is written
        exp = np.zeros(n, np.int64)
        if nonzero.any():
            d, e, unsure = _digits(a[nonzero])
            if unsure.any():
                d[unsure], e[unsure] = _exact(a[nonzero][unsure])
            digits[nonzero], exp[nonzero] = d, e
    exp8 = exp.astype(np.int8)  # float32: -45 .. 38
    # The nine digits as three groups looked up in tables of 10,000 (a division per group,
    # not per digit): d0 | d1..d4 | d5..d8.
    d = digits.astype(np.uint32)  # < 10**9
    head, low = np.divmod(d, np.uint32(10_000))
    low = low.astype(np.intp)
    first, mid = np.divmod(head, np.uint32(10_000))
    mid = mid.astype(np.intp)
    dig = np.empty((_DIGITS, n), np.uint8)
    dig[0] = first
    for g in range(4):
        np.take(_GROUP_DIGIT[g], mid, out=dig[1 + g])
        np.take(_GROUP_DIGIT[g], low, out=dig[5 + g])
    # The last nonzero digit ends the number (trailing zeros are dropped).
    last = np.where(low != 0, 5 + _GROUP_LAST[low], np.where(mid != 0, 1 + _GROUP_LAST[mid], 0)).astype(np.int8)
    fixed = (exp8 >= -4) & (exp8 < _DIGITS)
    big = fixed & (exp8 >= 0)      # ddd.ddd
    small = fixed & (exp8 < 0)     # 0.000ddd
    sci = ~fixed                   # d.dddde+XX

    if out is None:
        out = np.empty((_WIDTH, n), np.uint8)
    np.multiply(np.signbit(x), np.uint8(_MINUS), out=out[0])
    np.multiply(small, np.uint8(_ZERO), out=out[1])
    np.multiply(small, np.uint8(_DOT), out=out[2])
    for z in range(3):  # the zeros between "0." and the first digit
        np.multiply(small & (exp8 < -1 - z), np.uint8(_ZERO), out=out[3 + z])
    # Digit j is written when it is in the integer part (fixed notation, j <= exp) or not
    # after the last nonzero digit; the first digit always is (a zero is "0").
    int_end = np.where(big, exp8, np.int8(0))
    dotted = (last > int_end) & ~small  # a "." after digit int_end, when a fraction follows
    for j in range(_DIGITS):
        dig[j] += np.uint8(_ZERO)
        np.multiply((last >= j) | (int_end >= j), dig[j], out=out[6 + 2 * j])
        np.multiply(dotted & (int_end == j), np.uint8(_DOT), out=out[7 + 2 * j])
    tail = 6 + 2 * _DIGITS
    aexp = np.abs(exp8).view(np.uint8)
    np.multiply(sci, np.uint8(_E), out=out[tail])
    np.multiply(sci, np.where(exp8 < 0, np.uint8(_MINUS), np.uint8(_PLUS)), out=out[tail + 1])
    np.multiply(sci, aexp // 10 + np.uint8(_ZERO), out=out[tail + 2])
    np.multiply(sci, aexp % 10 + np.uint8(_ZERO), out=out[tail + 3])
    return out


def rows_text(table: np.ndarray, prefix: bytes = b"") -> bytes:
    """``prefix`` + the row's numbers (``%.9g``, space-separated) + ``"\\n"`` for every row of
    the ``[N, K]`` float32 ``table``: what ``((prefix + "%.9g ..." + "\\n") * N) % values``
    gives, byte for byte."""
    t = np.asarray(table, np.float32)
    n, k = t.shape
    if n == 0:
        return b""
    if n > ROWS_PER_CALL:  # rows are independent: slices of the table, the text joined
        return b"".join(rows_text(t[a:a + ROWS_PER_CALL], prefix) for a in range(0, n, ROWS_PER_CALL))
    if not np.isfinite(t).all() or b"\0" in prefix:  # inf / nan: Python's own spelling
        fmt = prefix.decode() + " ".join(["%.9g"] * k) + "\n"
        return "".join(fmt % tuple(row) for row in t.tolist()).encode()
    pre = np.frombuffer(prefix, np.uint8)
    grid = np.empty((len(pre) + k * (_WIDTH + 1), n), np.uint8)
    grid[:len(pre)] = pre[:, None]
    for c in range(k):
        at = len(pre) + c * (_WIDTH + 1)
        format_g9(t[:, c], out=grid[at:at + _WIDTH])
        grid[at + _WIDTH] = ord(" ") if c < k - 1 else ord("\n")
    # Slots no number of this batch uses (the exponent's when every number is in fixed
    # notation, most "." slots) are dropped before the costly part: a transposing copy to
    # row-major order, then the used (nonzero) slots in order.
    used = grid.any(axis=1)
    text = np.ascontiguousarray((grid if used.all() else grid[used]).T).ravel()
    return text[text != 0].tobytes()


def frames_text(block: np.ndarray, prefix: bytes = b"") -> list[bytes]:
    """:func:`rows_text` of each frame of a ``[B, V, K]`` block, formatted a few frames per
    call (one frame of a small mesh is too few numbers to amortise numpy's call costs)."""
    b = np.asarray(block, np.float32)
    n_frames, n, k = b.shape
    if n == 0:
        return [b""] * n_frames
    per = max(1, ROWS_PER_CALL // n)
    out: list[bytes] = []
    for a in range(0, n_frames, per):
        text = rows_text(b[a:a + per].reshape(-1, k), prefix)
        # Every row ends in "\n": frame f's text ends after its V-th.
        ends = (np.flatnonzero(np.frombuffer(text, np.uint8) == 10)[n - 1::n] + 1).tolist()
        out.extend(text[s:e] for s, e in zip([0, *ends[:-1]], ends, strict=True))
    return out
