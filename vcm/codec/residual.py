"""Error-bounded residual layer: every decoded coordinate within E of the input.

After the autoencoder's reconstruction ``rec`` (decode of the *quantised* latents), the
residual ``x - rec`` is quantised per coordinate on a uniform grid of step ``s`` slightly
below 2E: ``q = rint((x - rec) / s)`` and the decoder outputs
``float32(float64(rec) + q * s)``. In exact arithmetic the error is at most s/2; ``s`` leaves
a margin of one float32 ulp (at the chunk's largest magnitude) for the final rounding to
float32, and the encoder evaluates the decoder's exact formula and nudges ``q`` by +-1
wherever a coordinate would still exceed E. The bound therefore holds bit for bit whenever
the decoder's ``rec`` equals the encoder's, which the stream checks with a CRC32 per chunk.

Three codings of ``q`` per chunk, the smallest kept:

- ``RES_INTRA`` / ``RES_DELTA`` (stream version 1): symbols coded directly or as a difference
  from the previous frame's ``q``, with contexts from the previous frame's magnitude;
- ``RES_SPATIAL`` (version 2): ``q`` differenced in time (delta or order 2) and then
  predicted in space from the neighbours already decoded in the same frame
  (:mod:`vcm.codec.spatial`). With ``rec = 0`` this is the model-free codec: ``q`` are the
  positions' own grid indices.
- ``RES_LOOP`` (version 2): the same predictor run closed-loop on a grid 16 times finer
  than the step, the residual quantised to the step inside the loop: the prediction comes
  from decoded values that carry one rounding error, not two (grid-first differencing adds
  the rounding of both frames), which pays where motion is smooth and the bound tight.
"""

from __future__ import annotations

import struct

import numpy as np

from vcm.codec import spatial
from vcm.codec.entropy import ByteReader, IntBlockDecoder, encode_ints
from vcm.codec.quantize import PRED_DELTA, PRED_ORDER2, predict, unpredict
from vcm.errors import InputError, StreamError

RES_INTRA, RES_DELTA, RES_SPATIAL, RES_LOOP = 0, 1, 2, 3
RES_NAMES = {RES_INTRA: "intra", RES_DELTA: "delta", RES_SPATIAL: "spatial", RES_LOOP: "spatial-loop"}
#: Fine-grid units per residual step in ``RES_LOOP`` blocks (log2 stored in the block).
LOOP_FINE_LOG2 = 4
#: Temporal differencing before spatial prediction (``RES_SPATIAL``).
SPATIAL_TEMPORAL = (PRED_DELTA, PRED_ORDER2)
_N_CLASS = 5  # |q_prev| in 0, 1, 2, >=3; 4 = no previous frame
N_CTX = 3 * _N_CLASS


def _classes(q_prev: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    """Context per coordinate of one frame [V, 3] from the previous frame's q."""
    axis = np.broadcast_to(np.arange(3) * _N_CLASS, shape)
    if q_prev is None:
        return axis + (_N_CLASS - 1)
    return axis + np.minimum(np.abs(q_prev), 3)


def residual_step(x: np.ndarray, rec: np.ndarray, max_error: float) -> float:
    """Grid step just under 2E, leaving room for the float32 rounding of the output."""
    m = float(max(np.abs(x).max(initial=0.0), np.abs(rec).max(initial=0.0))) + 2 * max_error
    ulp = float(np.spacing(np.float32(m)))
    if max_error <= 4 * ulp:
        raise InputError(
            f"max_error {max_error:g} is too small for float32 coordinates of magnitude {m:.3g} "
            f"(resolution {ulp:.3g})"
        )
    return 2.0 * (max_error - ulp)


def apply(rec: np.ndarray, q: np.ndarray, s: float) -> np.ndarray:
    """The decoder's formula: ``float32(float64(rec) + q * s)``."""
    return (rec.astype(np.float64) + q.astype(np.float64) * s).astype(np.float32)


def quantise_residual(x: np.ndarray, rec: np.ndarray, max_error: float) -> tuple[np.ndarray, float, np.ndarray]:
    """Indices q, the step, and the decoded output; guarantees ``|out - x| <= E`` everywhere."""
    x64 = x.astype(np.float64)
    s = residual_step(x, rec, max_error)
    q = np.rint((x64 - rec.astype(np.float64)) / s).astype(np.int64)
    out = apply(rec, q, s)
    bad = np.abs(out.astype(np.float64) - x64) > max_error
    for delta in (-1, 1):
        if not bad.any():
            break
        q2 = q[bad] + delta
        o2 = apply(rec[bad], q2, s)
        fixed = np.abs(o2.astype(np.float64) - x64[bad]) <= max_error
        idx = np.flatnonzero(bad)[fixed]
        q.reshape(-1)[idx] = q2[fixed]
        out.reshape(-1)[idx] = o2[fixed]
        bad = np.abs(out.astype(np.float64) - x64) > max_error
    if bad.any():
        raise InputError(f"cannot meet max_error {max_error:g} in float32 (coordinate precision)")
    return q, s, out


def _symbols_and_ctx(q: np.ndarray, mode: int) -> tuple[np.ndarray, np.ndarray]:
    ctx = np.empty(q.shape, np.int64)
    ctx[0] = _classes(None, q.shape[1:])
    if len(q) > 1:
        ctx[1:] = _classes(q[:-1], q.shape[1:])
    s = q.copy()
    if mode == RES_DELTA:
        s[1:] = q[1:] - q[:-1]
    return s, ctx


def _best_weight(trav: spatial.Traversal, y: np.ndarray) -> int:
    return min(spatial.WEIGHTS, key=lambda w: spatial.cost_estimate(trav, y, w)) if len(y) else 0


class _SpatialPlan:
    """``RES_SPATIAL``: temporal differencing and predictor weights chosen by estimate; the
    residual symbols, their estimated size, and the block on demand."""

    def __init__(self, q: np.ndarray, s: float, trav: spatial.Traversal) -> None:
        if len(q) > 2:
            costs = {m: spatial.cost_estimate(trav, predict(q, m)[1:], 1) for m in SPATIAL_TEMPORAL}
            self.tmode = min(costs, key=costs.get)
        else:
            self.tmode = PRED_DELTA
        self.y = predict(q, self.tmode)
        self.s, self.trav = s, trav
        self.w = (_best_weight(trav, self.y[:1]), _best_weight(trav, self.y[1:]))
        self.r = [spatial.residuals(trav, self.y[:1], self.w[0])]
        if len(q) > 1:
            self.r.append(spatial.residuals(trav, self.y[1:], self.w[1]))
        self.bits = sum(spatial.entropy_estimate(r) for r in self.r)

    def blob(self) -> bytes:
        return struct.pack("<BdB", RES_SPATIAL, self.s, self.tmode) + b"".join(
            spatial.encode_residual_block(self.trav, r, w) for r, w in zip(self.r, self.w, strict=False))


class _LoopPlan:
    """``RES_LOOP``: the closed-loop symbols, the decoded output, their estimated size."""

    def __init__(self, x: np.ndarray, rec: np.ndarray, s: float, trav: spatial.Traversal,
                 weights: tuple[int, int]) -> None:
        fine = 1 << LOOP_FINE_LOG2
        unit = s / fine
        target = (x.astype(np.float64) - rec.astype(np.float64)) / unit
        self.k, xh = spatial.closed_loop(trav, target, fine, weights)
        self.out = apply(rec, xh, unit)
        self.s, self.trav, self.w = s, trav, weights
        self.bits = spatial.entropy_estimate(self.k)

    def within(self, x: np.ndarray, max_error: float) -> bool:
        """False where float32 rounding would break the bound (then grid-first is used)."""
        return bool(np.abs(self.out.astype(np.float64) - x).max(initial=0.0) <= max_error)

    def blob(self) -> bytes:
        return struct.pack("<BdB", RES_LOOP, self.s, LOOP_FINE_LOG2) + spatial.encode_symbol_blocks(
            self.trav, self.k, self.w)


def encode_residual(
    x: np.ndarray,
    rec: np.ndarray,
    max_error: float,
    modes: tuple[int, ...] = (0, 1),
    families: tuple[int, ...] | None = None,
    traversal: spatial.Traversal | None = None,
    spatial_coding: str = "auto",
) -> tuple[int, bytes, np.ndarray]:
    """Code the residual of chunk ``x`` [n,V,3] over ``rec``; returns (mode, bytes, output).

    ``modes`` are the temporal modes the caller allows (0 intra, 1 delta); with a
    ``traversal`` the spatial coding is tried too (alone when ``modes`` is empty):
    ``spatial_coding`` ``"auto"`` (grid-first or closed-loop, the smaller by estimate),
    ``"grid-first"`` or ``"closed-loop"`` (forced where it holds the bound).
    """
    q, s, out = quantise_residual(x, rec, max_error)
    best: tuple[int, bytes] | None = None
    if traversal is not None:
        # Both spatial codings are planned, their sizes estimated, and only the smaller is
        # entropy coded (coding is most of the encoder's time).
        grid = _SpatialPlan(q, s, traversal)
        loop = _LoopPlan(x, rec, s, traversal, grid.w) if spatial_coding != "grid-first" else None
        pick_loop = spatial_coding == "closed-loop" or (loop is not None and loop.bits < grid.bits)
        if loop is not None and pick_loop and loop.within(x, max_error):
            best, out = (RES_LOOP, loop.blob()), loop.out
        else:
            best = (RES_SPATIAL, grid.blob())
    kw = {} if families is None else {"methods": families}
    seg = q.shape[1] * 3  # the decoder reads frame by frame (contexts from the previous one)
    for mode in sorted({min(m, RES_DELTA) for m in modes}):
        sym, ctx = _symbols_and_ctx(q, mode)
        blob = struct.pack("<Bd", mode, s) + encode_ints(sym, ctx, N_CTX, segment=seg, **kw)
        if best is None or len(blob) < len(best[1]):
            best = (mode, blob)
    if best is None:
        raise ValueError("no residual coding allowed")
    return best[0], best[1], out


def decode_residual(
    r: ByteReader,
    rec: np.ndarray,
    max_error: float,
    traversal: spatial.Traversal | None = None,
    expect_mode: int | None = None,
) -> np.ndarray:
    """Read a residual block and apply it to the decoder's reconstruction ``rec``.

    ``traversal`` is needed for spatially predicted blocks (version 2 streams);
    ``expect_mode`` is the mode the chunk kind byte announced.
    """
    mode, s = r.unpack("Bd")
    if mode not in RES_NAMES or not (0 < s <= 2 * max_error) or expect_mode not in (None, mode):
        raise StreamError(f"{r.what}: corrupt residual header")
    n, V, _ = rec.shape
    if mode == RES_LOOP:
        if traversal is None:
            raise StreamError(f"{r.what}: spatial residual in a stream without a topology")
        (fine_log2,) = r.unpack("B")
        if fine_log2 > 8:
            raise StreamError(f"{r.what}: corrupt residual header (fine grid 2^{fine_log2})")
        fine = 1 << fine_log2
        first = spatial.decode_block(traversal, r, min(n, 1), fine)
        motion = spatial.decode_block(traversal, r, n - 1, fine)
        xh = np.concatenate([first, first + np.cumsum(motion, axis=0)]) if n > 1 else first
        if np.abs(xh).max(initial=0) >= 1 << 44:
            raise StreamError(f"{r.what}: residual out of range (corrupt)")
        return apply(rec, xh, s / fine)
    if mode == RES_SPATIAL:
        if traversal is None:
            raise StreamError(f"{r.what}: spatial residual in a stream without a topology")
        (tmode,) = r.unpack("B")
        if tmode not in SPATIAL_TEMPORAL:
            raise StreamError(f"{r.what}: corrupt residual header (temporal mode {tmode})")
        first = spatial.decode_block(traversal, r, min(n, 1))
        y = np.concatenate([first, spatial.decode_block(traversal, r, n - 1)])
        q = unpredict(y, tmode)
        if np.abs(q).max(initial=0) >= 1 << 40:
            raise StreamError(f"{r.what}: residual out of range (corrupt)")
        return apply(rec, q, s)
    dec = IntBlockDecoder(r, n * V * 3, N_CTX)
    q = np.empty((n, V, 3), np.int64)
    prev = None
    for t in range(n):
        sym = dec.next(V * 3, _classes(prev, (V, 3))).reshape(V, 3)
        q[t] = sym + prev if (mode == RES_DELTA and prev is not None) else sym
        prev = q[t]
    dec.finish()
    if np.abs(q).max(initial=0) >= 1 << 40:
        raise StreamError(f"{r.what}: residual out of range (corrupt)")
    return apply(rec, q, s)
