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

from vcm.codec import kernels, lossless, lossless_rigid, spatial
from vcm.codec.entropy import ByteReader, IntBlockDecoder, encode_ints
from vcm.codec.lossless import float_to_ordered, ordered_to_float
from vcm.codec.quantize import PRED_DELTA, PRED_NONE, PRED_ORDER2, PRED_ORDER3, predict, unpredict
from vcm.errors import InputError, StreamError

RES_INTRA, RES_DELTA, RES_SPATIAL, RES_LOOP = 0, 1, 2, 3
#: Stream version 3: the compiled kernel's grid-first, closed-loop and lossless blocks.
RES_KGRID, RES_KLOOP, RES_LOSSLESS = 4, 5, 6
RES_NAMES = {RES_INTRA: "intra", RES_DELTA: "delta", RES_SPATIAL: "spatial", RES_LOOP: "spatial-loop",
             RES_KGRID: "kernel-grid", RES_KLOOP: "kernel-loop", RES_LOSSLESS: "lossless"}
#: Modes written by stream version 3 (a reader of versions 1-2 does not know them).
KERNEL_MODES = (RES_KGRID, RES_KLOOP, RES_LOSSLESS)
#: From this stream version on, the kernel modes' coded data is three axis substreams
#: (docs/format.md 3.3.4), which a chunk can code and decode on three threads.
SPLIT_VERSION = 4
#: The stream version :func:`encode_residual` writes for by default.
WRITE_VERSION = 4
#: Fine-grid units per residual step in ``RES_LOOP`` blocks (log2 stored in the block).
LOOP_FINE_LOG2 = 4
#: Temporal differencing before spatial prediction (``RES_SPATIAL``).
SPATIAL_TEMPORAL = (PRED_DELTA, PRED_ORDER2)
#: Temporal differencing of the kernel's grid-first and lossless blocks (version 3).
KERNEL_TEMPORAL = (PRED_DELTA, PRED_ORDER2, PRED_ORDER3)
_N_CLASS = 5  # |q_prev| in 0, 1, 2, >=3; 4 = no previous frame
N_CTX = 3 * _N_CLASS


def _classes(q_prev: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    """Context per coordinate of one frame [V, 3] from the previous frame's q."""
    axis = np.broadcast_to(np.arange(3) * _N_CLASS, shape)
    if q_prev is None:
        return axis + (_N_CLASS - 1)
    return axis + np.minimum(np.abs(q_prev), 3)


def residual_step(x: np.ndarray, rec: np.ndarray | None, max_error: float) -> float:
    """Grid step just under 2E, leaving room for the float32 rounding of the output
    (``rec`` None: a zero reconstruction)."""
    m = max(_abs_max(x), 0.0 if rec is None else _abs_max(rec)) + 2 * max_error
    ulp = float(np.spacing(np.float32(m)))
    if max_error <= 4 * ulp:
        raise InputError(
            f"max_error {max_error:g} is too small for float32 coordinates of magnitude {m:.3g} "
            f"(resolution {ulp:.3g})"
        )
    return 2.0 * (max_error - ulp)


def _abs_max(a: np.ndarray) -> float:
    """max |a| without an |a| temporary (0 for an empty array)."""
    return float(max(a.max(), -a.min())) if a.size else 0.0


def apply(rec: np.ndarray | None, q: np.ndarray, s: float) -> np.ndarray:
    """The decoder's formula: ``float32(float64(rec) + q * s)``.

    ``rec`` None is a zero reconstruction: ``0.0 + q * s`` is ``q * s`` exactly (an integer
    times a positive step is never -0.0), so that path skips the zero array's passes.
    """
    d = q.astype(np.float64)
    d *= s
    if rec is not None:
        d += rec
    return d.astype(np.float32)


def is_zero_reconstruction(rec: np.ndarray) -> bool:
    """True for the model-free path's reconstruction: a zero-stride view of a 0.0
    (``np.broadcast_to(np.float32(0), shape)``), recognised without reading an array."""
    return rec.size > 0 and not any(rec.strides) and float(rec.flat[0]) == 0.0


def quantise_residual(x: np.ndarray, rec: np.ndarray, max_error: float) -> tuple[np.ndarray, float, np.ndarray]:
    """Indices q, the step, and the decoded output; guarantees ``|out - x| <= E`` everywhere."""
    s = residual_step(x, rec, max_error)
    q, out = _quantise_at(x, rec, s, max_error)
    return q, s, out


class _GridRows:
    """The grid indices and output of :func:`quantise_residual` for a chunk, made frame by frame
    as they are asked for: a chunk that the trial sends to the closed loop needs only the frames
    of the plan and of the trial window (37 of 64), not the whole grid. The step is the whole
    chunk's, and each frame's values are those of the whole chunk's quantisation (an elementwise
    operation), so the bytes are the same; with the step just under 2E no frame can be refused
    (``|q| < 2^22``, the rounding within E), so neither are the inputs refused."""

    def __init__(self, x: np.ndarray, rec: np.ndarray | None, max_error: float) -> None:
        self.x, self.rec, self.max_error = x, rec, max_error
        self.s = residual_step(x, rec, max_error)
        self.q = np.empty(x.shape, np.int64)
        self.out = np.empty(x.shape, np.float32)
        self.done = np.zeros(len(x), bool)

    def need(self, frames: np.ndarray | range) -> None:
        """Quantise the frames of ``frames`` not done yet, contiguous runs at a time."""
        todo = np.zeros(len(self.x), bool)
        todo[np.asarray(frames, np.int64)] = True
        todo &= ~self.done
        idx = np.flatnonzero(todo)
        if not len(idx):
            return
        cuts = np.flatnonzero(np.diff(idx) > 1) + 1
        for run in np.split(idx, cuts):
            a, b = int(run[0]), int(run[-1]) + 1
            rec = None if self.rec is None else self.rec[a:b]
            q_rows, out_rows = self.q[a:b], self.out[a:b]
            q, out = _quantise_at(self.x[a:b], rec, self.s, self.max_error, q_rows, out_rows)
            if q is not q_rows:  # the numpy path makes its own arrays (the compiled one writes in place)
                q_rows[...], out_rows[...] = q, out
        self.done |= todo

    def full(self) -> tuple[np.ndarray, np.ndarray]:
        self.need(range(len(self.x)))
        return self.q, self.out

    def release(self) -> None:
        """Drop the rows made so far (their pages go back: 12 bytes per value); rows asked for
        later are made again, the same values."""
        self.q = np.empty(self.x.shape, np.int64)
        self.out = np.empty(self.x.shape, np.float32)
        self.done[:] = False


def _quantise_at(x: np.ndarray, rec: np.ndarray, s: float, max_error: float, q_into: np.ndarray | None = None,
                 out_into: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`quantise_residual`'s indices and output at a given step ``s``; the compiled pass
    writes them into ``q_into`` / ``out_into`` where given (the numpy one returns new arrays)."""
    fused = kernels.quantise_f32(x, s, max_error, q_into, out_into, rec) if x.dtype == np.float32 else None
    if fused is not None:  # the compiled pass: the same operations as the numpy code below
        q, out, n_bad = fused
        if n_bad < 0:
            raise InputError("residual indices out of range (the bound is too small for these coordinates)")
        if n_bad:
            raise InputError(f"cannot meet max_error {max_error:g} in float32 (coordinate precision)")
        return q, out
    x64 = x.astype(np.float64)
    # In place, the same IEEE operations as rint((x64 - rec64) / s) and apply(): fewer passes.
    # rec None (zero): x64 - 0.0 is x64; adding 0.0 still turns a -0.0 into the decoder's +0.0.
    rec64 = None if rec is None else rec.astype(np.float64)
    d = x64 / s if rec64 is None else np.subtract(x64, rec64)
    if rec64 is not None:
        d /= s
    np.rint(d, out=d)
    q = d.astype(np.int64)
    d *= s
    d += 0.0 if rec64 is None else rec64
    out = d.astype(np.float32)
    d[...] = out
    d -= x64
    np.abs(d, out=d)
    bad = d > max_error
    for delta in (-1, 1):
        if not bad.any():
            break
        q2 = q[bad] + delta
        o2 = apply(None if rec is None else rec[bad], q2, s)
        fixed = np.abs(o2.astype(np.float64) - x64[bad]) <= max_error
        idx = np.flatnonzero(bad)[fixed]
        q.reshape(-1)[idx] = q2[fixed]
        out.reshape(-1)[idx] = o2[fixed]
        bad = np.abs(out.astype(np.float64) - x64) > max_error
    if bad.any():
        raise InputError(f"cannot meet max_error {max_error:g} in float32 (coordinate precision)")
    return q, out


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


# ---------------------------------------------------------------- stream version 3 (kernel)
#: Frames of a chunk looked at to choose temporal mode and predictor weights.
_CHOICE_FRAMES = 8
#: Chunks longer than 1.5 times this choose grid-first or closed loop by coding both on a
#: window of this many frames mid-chunk. 4 rather than 8 (2026-12-16): the same bytes on dance,
#: samba, horse, cow, softbody and the 42k elephant, 0.03 % fewer on the cloth, 2-12 % less
#: encode CPU.
_TRIAL_FRAMES = 4
#: |temporal-differenced value| beyond this is refused (the kernel caps decoded values at 2^50).
_KERNEL_MAX_INDEX = 1 << 46
_MAX_LOSSLESS = 1 << 31


def needs_traversal(mode: int) -> bool:
    """Whether a residual block of ``mode`` is decoded with the mesh's traversal."""
    return mode in (RES_SPATIAL, RES_LOOP, RES_KGRID, RES_KLOOP, RES_LOSSLESS)


def _sample_frames(n: int) -> np.ndarray:
    """Up to :data:`_CHOICE_FRAMES` frame indices spread over ``range(n)``."""
    if n > _CHOICE_FRAMES:
        return np.linspace(0, n - 1, _CHOICE_FRAMES).round().astype(int)
    return np.arange(n)


def _later_frames(n: int) -> np.ndarray:
    """:func:`_sample_frames` of frames 1 .. n-1 of a chunk of ``n`` (the rows a proxy differences
    against the frame before each); none for a one-frame chunk."""
    return _sample_frames(n - 1) + 1 if n > 1 else np.zeros(0, np.int64)


_TEMPORAL_COEF = {1: (1, -1), 2: (1, -2, 1), 3: (1, -3, 3, -1)}


def _temporal_rows(q: np.ndarray, tmode: int, frames: np.ndarray) -> np.ndarray:
    """``predict(q, tmode)[frames]`` for frames >= 1, computed for those frames only.

    Each row is summed in place in its output (int64 wraps as the sum of the coefficients'
    products would: the same values), one pass per unit of |coefficient| and no temporaries:
    at 677k vertices the copies and temporaries of a product per term cost 0.1 s per chunk. The
    compiled pass (the same modular sums) makes each row in one pass."""
    fused = kernels.temporal_rows(q, tmode, frames)
    if fused is not None:
        return fused
    q = q if q.dtype == np.int64 else q.astype(np.int64)
    rows = np.empty((len(frames),) + q.shape[1:], np.int64)
    for i, t in enumerate(frames):
        coef = _TEMPORAL_COEF[min(tmode, int(t))]
        row = rows[i]
        np.subtract(q[t], q[t - 1], out=row)
        for k in range(1, len(coef)):
            c = coef[k] + (1 if k == 1 else 0)  # frame t - 1's coefficient less the -1 already in
            for _ in range(abs(c)):
                (np.add if c > 0 else np.subtract)(row, q[t - k], out=row)
    return rows


def _best(costs: tuple[int, ...]) -> int:
    return min(range(len(costs)), key=lambda w: (costs[w], w))


def _plan_rows(n: int) -> np.ndarray:
    """The frames of a chunk of ``n`` that :func:`_plan_grid` reads: frame 0, the sample frames
    and the three before each (order-3 differencing)."""
    frames = _later_frames(n)
    rows = (frames[:, None] - np.arange(4)[None, :]).ravel()
    return np.unique(np.concatenate([[0], rows[rows >= 0]]))


#: Vertex-rows (traversal positions x sampled frames) one call of the plan's size proxy sums at
#: most: beyond, it sums a stride of the traversal's blocks (kernels.grid_cost's ``stride``), so
#: at least half this many. The shared sets (V < 10k: at most 80k) stay whole; the 42k elephant's
#: 8 sample frames (339k) sum every other block, a 4-frame chunk of 677,106 vertices (3 frames,
#: 2.0M) every eighth, and their bytes are those of the whole proxy at Draco-11's bound, 0.1 %
#: and 1 % (2026-12-25). Half this (2^17) kept them too; 2^15 made the 42k's
#: stream 4.1 % larger at Draco-11's bound and samba's 22 % at 1 % (where the split trial decides).
_PLAN_VERTEX_ROWS = 1 << 18


def _plan_stride(rows: int, n_vertices: int) -> int:
    """The block stride of a plan call over ``rows`` frames of ``n_vertices`` (1: every vertex)."""
    return max(1, -(-rows * n_vertices // _PLAN_VERTEX_ROWS))


def _plan_grid(q: np.ndarray, tables: kernels.KernelTables,
               field: bool = True) -> tuple[int, int, int, np.ndarray | None]:
    """Temporal mode and predictor weights (frame 0, later frames) by the kernel's size proxy;
    returns them with the temporally differenced field (None unless ``field``:
    :func:`_grid_field` makes it when a grid-first coding is wanted). On a large chunk the proxy
    sums a sample of the traversal (:data:`_PLAN_VERTEX_ROWS`): the choice is a comparison of
    sums over the same positions, and the sample holds 2^17 vertex-rows or more."""
    n, V = len(q), q.shape[1]
    options = KERNEL_TEMPORAL if n > 3 else (PRED_DELTA, PRED_ORDER2) if n > 2 else (PRED_DELTA,)
    best = (None, PRED_DELTA, 0)
    if n > 1:
        frames = _later_frames(n)
        stride = _plan_stride(len(frames), V)
        for tmode in options:
            c = kernels.grid_cost(_temporal_rows(q, tmode, frames), tables, stride)
            key = (min(c), tmode)
            if best[0] is None or key < best[0]:
                best = (key, tmode, _best(c))
    _, tmode, w1 = best
    # frame 0 is never differenced in time
    w0 = _best(kernels.grid_cost(q[:1], tables, _plan_stride(1, V)))
    return tmode, w0, w1, _grid_field(q, tmode) if field else None


def _grid_field(q: np.ndarray, tmode: int) -> np.ndarray:
    """``q`` differenced in time, refused beyond the kernel's range (the compiled pass where it
    applies: predict's copy and its order-3 temporaries were 10 % of horse-gallop's encode)."""
    y = kernels.temporal_field(q, tmode)
    if y is None:
        y = predict(q, tmode)
    if _abs_max(y) >= _KERNEL_MAX_INDEX:
        raise InputError("residual indices out of range (the bound is too small for these coordinates)")
    return y


def _no_spatial_tables(n_vertices: int) -> kernels.KernelTables:
    z = np.zeros(n_vertices + 1, np.int32)
    return kernels.KernelTables(np.arange(n_vertices, dtype=np.int32), z, z[:0], z, z[:0])


def _kernel_call(fn, *args, encoder: bool, what: str = "chunk", split: bool = False, **kw):
    try:
        return fn(*args, split=split, **kw)
    except OverflowError as e:
        if encoder:
            raise InputError(f"cannot code this chunk: {e}") from None
        raise StreamError(f"{what}: {e}") from None
    except ValueError as e:
        if encoder:
            raise
        raise StreamError(f"{what}: {e}" + ("" if "corrupt" in str(e) else " (corrupt)")) from None


def _loop_target(x: np.ndarray, rec: np.ndarray | None, unit: float) -> np.ndarray:
    """The closed loop's target ``(x - rec) / unit`` in float64 (``rec`` None: zero)."""
    target = x.astype(np.float64) if rec is None else np.subtract(x, rec, dtype=np.float64)
    target /= unit
    return target


def _f32_ends(x: np.ndarray, rec: np.ndarray | None) -> bool:
    """Whether the kernel's float32 ends take ``x`` over ``rec`` (float32, one shape; None: zero)."""
    return x.dtype == np.float32 and (rec is None or (rec.dtype == np.float32 and rec.shape == x.shape))


def _loop_code(x: np.ndarray, rec: np.ndarray | None, s: float, tables: kernels.KernelTables,
               w0: int, w1: int, split: bool) -> tuple[bytes, np.ndarray, float]:
    """Closed-loop block of ``x`` over ``rec`` (None: zero): bytes, decoded output, max error."""
    fine = 1 << LOOP_FINE_LOG2
    unit = s / fine
    if _f32_ends(x, rec):  # the kernel subtracts, divides, scales and measures as it codes
        data, out, _, err = _kernel_call(kernels.encode_loop_f32, x, unit, tables, fine, w0, w1, encoder=True,
                                         split=split, rec=rec)
        return struct.pack("<BdBBBI", RES_KLOOP, s, LOOP_FINE_LOG2, w0, w1, len(data)) + data, out, err
    data, xh = _kernel_call(kernels.encode_loop, _loop_target(x, rec, unit), tables, fine, w0, w1, encoder=True,
                            split=split)
    blob = struct.pack("<BdBBBI", RES_KLOOP, s, LOOP_FINE_LOG2, w0, w1, len(data)) + data
    out = apply(rec, xh, unit)
    return blob, out, _abs_max(np.subtract(out, x, dtype=np.float64))


def _loop_trial(x: np.ndarray, rec: np.ndarray | None, s: float, tables: kernels.KernelTables, w0: int, w1: int,
                split: bool, a: int, b: int, max_error: float) -> int | None:
    """Closed-loop bytes of frames ``a+1:b`` in the window ``a:b`` (the window's coding less
    that of frame ``a`` alone); None where the window's output breaks the bound."""
    fine = 1 << LOOP_FINE_LOG2
    unit = s / fine
    xw, rw = x[a:b], None if rec is None else rec[a:b]
    if _f32_ends(xw, rw):
        data, _, first, err = _kernel_call(kernels.encode_loop_f32, xw, unit, tables, fine, w0, w1,
                                           encoder=True, split=split, rec=rw)
    else:
        data, xh, first = _kernel_call(kernels.encode_loop_first_len, _loop_target(xw, rw, unit), tables, fine,
                                       w0, w1, encoder=True, split=split)
        err = _abs_max(np.subtract(apply(rw, xh, unit), xw, dtype=np.float64))
    return len(data) - first if err <= max_error else None


def _grid_trial(q: np.ndarray, tmode: int, tables: kernels.KernelTables, w0: int, w1: int, split: bool,
                a: int, b: int) -> int:
    """Grid-first bytes of frames ``a+1:b`` in the window ``a:b``, as :func:`_loop_trial`."""
    data, first = _kernel_call(kernels.encode_grid_first_len, _grid_field(q[a:b], tmode), tables, w0, w1,
                               encoder=True, split=split)
    return len(data) - first


def _encode_kernel(x: np.ndarray, rec: np.ndarray | None, max_error: float, traversal: spatial.Traversal,
                   spatial_coding: str, split: bool, trial: dict | None = None,
                   grid_rows: _GridRows | None = None) -> tuple[int, bytes, np.ndarray]:
    """Modes 4 / 5: grid-first or closed-loop (``"auto"``: the smaller; a long chunk decides on
    its first frames, coding both only there). ``trial``: where both were coded, gets
    ``"sizes"``, the (closed-loop or None where it broke the bound, grid-first) bytes compared.
    ``grid_rows``: the chunk's :class:`_GridRows` (shared with a later use), else made here."""
    tables = traversal.tables
    g = _GridRows(x, rec, max_error) if grid_rows is None else grid_rows
    s = g.s
    # The whole differenced field (and grid) only where a grid-first coding of the chunk may be
    # kept (a chunk that the trial sends to the closed loop skips their passes).
    g.need(_plan_rows(len(x)))
    tmode, w0, w1, _ = _plan_grid(g.q, tables, field=False)
    if spatial_coding == "closed-loop":  # the grid is made again only if the loop breaks the bound
        g.release()
    q = g.q  # rows filled as g.need() / g.full() are called

    def grid(a: int = 0, b: int | None = None) -> tuple[int, bytes, np.ndarray]:
        q_all, out = g.full()
        ya = _grid_field(q_all[a:b], tmode)
        data = _kernel_call(kernels.encode_grid, ya, tables, w0, w1, encoder=True, split=split)
        return RES_KGRID, struct.pack("<BdBBBI", RES_KGRID, s, tmode, w0, w1, len(data)) + data, out

    def loop(a: int = 0, b: int | None = None) -> tuple[int, bytes, np.ndarray] | None:
        blob, lout, err = _loop_code(x[a:b], None if rec is None else rec[a:b], s, tables, w0, w1, split)
        # None where float32 rounding would break the bound (then grid-first is used).
        return (RES_KLOOP, blob, lout) if err <= max_error else None

    if spatial_coding == "grid-first":
        return grid()
    if spatial_coding == "auto" and len(q) > _TRIAL_FRAMES + _TRIAL_FRAMES // 2:
        # Both codings on a window of frames mid-chunk; its motion frames decide (the window's
        # size less that of its first frame). The first frame's size comes from the window's
        # own coding (the coder's state after it, flushed in a count: the bytes of coding it
        # alone), and its closed-loop output is within E where the window's is.
        a = (len(q) - _TRIAL_FRAMES) // 2
        b = a + _TRIAL_FRAMES
        motion = _loop_trial(x, rec, s, tables, w0, w1, split, a, b, max_error)
        g.need(range(a, b))
        by_grid_motion = _grid_trial(q, tmode, tables, w0, w1, split, a, b)
        if trial is not None:
            trial["sizes"] = (motion, by_grid_motion)
        if motion is None or motion >= by_grid_motion:
            return grid()
        spatial_coding = "closed-loop"
    chosen = loop()
    if spatial_coding == "closed-loop":
        return chosen or grid()
    by_grid = grid()
    if trial is not None:
        trial["sizes"] = (None if chosen is None else len(chosen[1]), len(by_grid[1]))
    return chosen if chosen is not None and len(chosen[1]) < len(by_grid[1]) else by_grid


#: A chunk tries the rigid grid-first block only where the temporal delta's size proxy is at
#: least this share of the frames' own (intra) proxy, on the sampled frames,
RIGID_GRID_MIN_DELTA_SHARE = 0.7
#: and codes it only where the rigid residuals' proxy is at most this share of the delta's
#: (horse / cat / lion-poses 0.63-0.73; elephant-poses 0.84, whose block saved 4.8 % for 8.6x
#: the decode CPU, and face-poses 0.96 are not coded);
RIGID_GRID_MAX_PROXY_SHARE = 0.8
#: larger windows gained at most this share of the smallest's proxy on the sets measured
#: (horse 10.3 %, cat 9.6 %, lion 9.5 %, elephant 5.9 %, face 3.5 %): a window above the keep
#: bar by more ends the trial;
RIGID_GRID_WINDOW_GAIN = 0.9
#: never on a chunk of more values than this: the trial holds three more copies of the chunk's
#: grid (8 bytes a value each) and at 677k vertices cost 3.4-4.3 s of CPU per 4-frame key chunk
#: and 370 MiB of peak memory for nothing kept (the pose sets' chunks: 0.15-1.3 M values).
RIGID_GRID_MAX_VALUES = 1 << 22


def _encode_grid_rigid(g: _GridRows, traversal: spatial.Traversal, split: bool,
                       today: int) -> tuple[int, bytes, np.ndarray] | None:
    """The rigid grid-first block of a chunk over a zero reconstruction (docs/format.md §3.3.9:
    mode 4, τ = :data:`~vcm.codec.lossless_rigid.GRID_RIGID`), or None where it is not smaller
    than ``today`` bytes (the block the encoder chose without it), where the mesh has too many
    rules per vertex, or where the trial on the sampled frames says it does not pay: the kernel's
    size proxy of the rigid residuals (per window, as the lossless rigid block chooses) against
    that of the grid's temporal deltas."""
    tables = traversal.tables
    # the rule count from the kernel's tables: a tetrahedral mesh is turned away before its
    # canonical rule lists are built
    if (len(g.x) < 2 or g.x.size > RIGID_GRID_MAX_VALUES
            or len(tables.astuple()[4]) > 3 * lossless_rigid.MAX_MEAN_RULES * tables.n_vertices):
        return None
    frames = _later_frames(len(g.x))
    g.need(np.concatenate([frames - 1, frames]))
    delta_est = min(kernels.grid_cost(_temporal_rows(g.q, PRED_DELTA, frames), tables))
    # The rigid map pays where frames differ by articulation, which the frame before predicts
    # badly: on the pose sets the delta keeps 0.78-0.95 of a frame's own (intra) proxy, on
    # smooth motion (captures, a gallop, simulations) 0.35-0.62. Tried everywhere, the trial
    # cost samba 2x its encode for nothing kept, and kept for 1-4 % (dance, horse-gallop,
    # elastic-cow: a rigid proxy 0.91-0.97 of the delta's) 2.8x the decode; with this gate at
    # 0.5 the windows' trial alone still cost those three 28-82 % of their encode.
    if delta_est < RIGID_GRID_MIN_DELTA_SHARE * min(kernels.grid_cost(g.q[frames], tables)):
        return None
    rules = lossless_rigid.rules_for(traversal)
    # A first look on three of the sampled frames with the frame before as the only reference,
    # each made from its two rows alone (no whole grid yet): where even the larger windows' most
    # gain would leave it above the keep bar (the cloth: 1.01-1.13 of the delta on all eight,
    # face-poses 1.0), no trial (it cost the cloth a third of its encode, face-poses 6x).
    probe = np.unique(frames[np.linspace(0, len(frames) - 1, min(3, len(frames))).round().astype(int)])
    one = np.ones(1, np.int64)
    first_look = np.concatenate([lossless_rigid.grid_residuals(g.q[t - 1:t + 1], rules, 1, one) for t in probe])
    first = kernels.grid_cost(first_look, tables)[3]
    if first * RIGID_GRID_WINDOW_GAIN > RIGID_GRID_MAX_PROXY_SHARE * min(
            kernels.grid_cost(_temporal_rows(g.q, PRED_DELTA, probe), tables)):
        return None
    q, out = g.full()
    ests: list[tuple[int, int]] = []
    for w in lossless_rigid.WINDOWS:
        est = kernels.grid_cost(lossless_rigid.grid_residuals(q, rules, w, frames), tables)[3]
        if ests and est * lossless_rigid.WINDOW_SLACK >= ests[-1][0]:
            break
        ests.append((est, w))
        # no larger window where the last one is no better than the delta (the cloth: 1.01-1.13
        # at W = 1; the pose sets 0.6-0.9, whose larger windows gain), or where even the most
        # larger windows gained would not bring it under the keep bar
        if est >= delta_est or est * RIGID_GRID_WINDOW_GAIN > RIGID_GRID_MAX_PROXY_SHARE * delta_est:
            break
    least = min(e for e, _ in ests)
    if least > RIGID_GRID_MAX_PROXY_SHARE * delta_est:
        return None
    window = min(w for e, w in ests if e <= lossless_rigid.WINDOW_SLACK * least)
    field = lossless_rigid.grid_residuals(q, rules, window)
    w0 = _best(kernels.grid_cost(field[:1], tables))
    data = _kernel_call(kernels.encode_grid, field, tables, w0, 3, encoder=True, split=split)
    blob = struct.pack("<BdBBBBI", RES_KGRID, g.s, lossless_rigid.GRID_RIGID,
                       w0, 3, window, len(data)) + data
    return (RES_KGRID, blob, out) if len(blob) < today else None


def _encode_lossless(x: np.ndarray, rec: np.ndarray, traversal: spatial.Traversal | None,
                     split: bool, v2: bool = False, rigid: bool = False) -> tuple[int, bytes, np.ndarray]:
    """Mode 6: the float32 bit patterns (ordered integers) minus the reconstruction's, coded
    grid-first by the kernel; decodes to ``x`` bit for bit. ``v2`` (stream version 6, a zero
    reconstruction only): axes whose values sit on a decimal grid are coded as the grid's
    integers instead, and the others may be predicted in time in float arithmetic
    (:mod:`vcm.codec.lossless`), each where the kernel's size proxy says it pays. ``rigid``
    (stream version 8, with ``v2`` and a traversal): the rigid pose predictor's block
    (:mod:`vcm.codec.lossless_rigid`) is coded too where a trial on the sampled frames says it may
    pay, and the smaller block kept."""
    x32 = np.ascontiguousarray(x, np.float32)
    if not np.all(np.isfinite(x32)):
        raise InputError("lossless coding needs finite coordinates (NaN or infinity found)")
    use_spatial = traversal is not None
    tables = traversal.tables if use_spatial else _no_spatial_tables(x.shape[1])
    v2 = v2 and _plus_zero(rec)
    plan = lossless.choose(x32, lambda u: _axis_cost(u, tables), lambda f: _trial(f, tables)) if v2 else None
    maps = plan[0] if plan is not None else [(lossless.MAP_BITS, 0, 0)] * 3
    if plan is not None:
        q = plan[1]
    else:
        q = float_to_ordered(x32)
        if not is_zero_reconstruction(rec):
            q -= float_to_ordered(rec)
    tmode, w0, w1, y = _plan_grid(q, tables)
    sigma = int(use_spatial) | (lossless.MAPPED if plan is not None else 0)
    if v2 and len(q) > 2:
        frames = _later_frames(len(q))
        flt = lossless.choose_temporal(x32, q, maps, frames, lambda tm: _temporal_rows(q, tm, frames),
                                       min(kernels.grid_cost(y[frames], tables)),
                                       lambda rows: min(kernels.grid_cost(rows, tables)))
        if flt is not None:
            tmode, y = flt
            w1 = _best(kernels.grid_cost(y[frames], tables))
            sigma |= lossless.FLOAT_TEMPORAL
    data = _kernel_call(kernels.encode_grid, y, tables, w0, w1, encoder=True, split=split)
    head = struct.pack("<BBBBB", RES_LOSSLESS, tmode, w0, w1, sigma)
    if plan is None:
        blob = head + struct.pack("<I", len(data)) + data
    else:
        blob = (head + lossless.pack_maps(maps) + struct.pack("<I", len(data)) + data
                + lossless.pack_exceptions(x32, plan[2]) + lossless.pack_remainders(x32, q, maps))
    if rigid and v2 and use_spatial and len(x32) > 1:
        other = _encode_rigid(x32, traversal, split, y, tmode, maps)
        if other is not None and len(other) < len(blob):
            blob = other
    return RES_LOSSLESS, blob, x32.copy()


def _encode_rigid(x32: np.ndarray, traversal: spatial.Traversal, split: bool, y: np.ndarray, tmode: int,
                  maps: list[tuple[int, int, int]]) -> bytes | None:
    """The rigid pose predictor's lossless block of chunk ``x32`` (docs/format.md §3.3.8), or None
    where an axis has no binade or its trial does not beat the lossless v2 block's on the
    sampled frames (``y`` that block's kernel field, ``maps`` its axis mappings): the kernel's
    size proxy plus the raw remainder bits of those frames, each way."""
    plan = lossless_rigid.binary_plan(x32)
    if plan is None:
        return None
    qs, k = plan
    rules = lossless_rigid.rules_for(traversal)
    if len(rules.a) > lossless_rigid.MAX_MEAN_RULES * rules.V:
        return None  # a tetrahedral mesh's ~100 rules per vertex: each prediction 50x a surface's
    tables = traversal.tables
    frames = _later_frames(len(x32))
    widths = lossless_rigid.traversal_widths(k[frames], qs)
    v2_est = min(kernels.grid_cost(y[frames], tables))
    for d, m in enumerate(maps):
        if m[0] == lossless.MAP_BINARY:
            v2_est += int(widths[..., d].sum())
    # per window (ascending), the proxy of the sampled rows; the smallest window within the slack
    # of the best (the decoder's work grows with W: an animation's frames mostly follow the last
    # one). A larger window is tried only while the last one gained more than the slack, and none
    # after a first far above the v2 block's.
    ests: list[tuple[int, int]] = []
    for w in lossless_rigid.WINDOWS:
        rows = lossless_rigid.predict_residuals(x32, k, qs, rules, w, frames)
        est = kernels.grid_cost(rows, tables)[3]
        if ests and est * lossless_rigid.WINDOW_SLACK >= ests[-1][0]:
            break
        ests.append((est, w))
        if est + int(widths.sum()) >= lossless_rigid.FAR * v2_est:
            break
    least = min(e for e, _ in ests)
    window = min(w for e, w in ests if e <= lossless_rigid.WINDOW_SLACK * least)
    if least + int(widths.sum()) >= v2_est:
        return None
    field = lossless_rigid.predict_residuals(x32, k, qs, rules, window)
    w0 = _best(kernels.grid_cost(field[:1], tables))
    data = _kernel_call(kernels.encode_grid, field, tables, w0, 3, encoder=True, split=split)
    sigma = 1 | lossless.MAPPED | lossless_rigid.RIGID
    binary = [(lossless.MAP_BINARY, q + lossless.Q_BIAS, 0) for q in qs]
    return (struct.pack("<BBBBB", RES_LOSSLESS, 1, w0, 3, sigma) + lossless.pack_maps(binary)
            + struct.pack("<BI", window, len(data)) + data
            + lossless_rigid.pack_remainders(x32, k, qs, tables.order.astype(np.int64)))


def _trial(field: np.ndarray, tables: kernels.KernelTables) -> tuple[list[int], np.ndarray]:
    """Per-axis coded bits of an integer field [n, V, 3] on its sampled frames (frame 0, then the
    delta rows of up to 8 frames, coded as one small chunk), and those frames."""
    frames = _later_frames(len(field))
    rows = np.concatenate([field[:1], field[frames] - field[frames - 1]])
    w0 = _best(kernels.grid_cost(rows[:1], tables))
    w1 = _best(kernels.grid_cost(rows[1:], tables)) if len(frames) else 0
    data = _kernel_call(kernels.encode_grid, rows, tables, w0, w1, encoder=True, split=True)
    lx, ly = struct.unpack_from("<II", data)
    return [8 * lx, 8 * ly, 8 * (len(data) - 8 - lx - ly)], np.concatenate([[0], frames]).astype(int)


def _plus_zero(rec: np.ndarray) -> bool:
    """Whether every value of a base is +0.0 (u(rec) = 0: lossless v2 codes x itself)."""
    return is_zero_reconstruction(rec) or not np.ascontiguousarray(rec, np.float32).view(np.uint32).any()


def _axis_cost(u: np.ndarray, tables: kernels.KernelTables) -> int:
    """Size proxy (bits) of one axis' integers ``u`` [n, V]: frame 0 and delta-differenced
    sampled frames through the kernel's proxy, the best weight of each."""
    frames = _later_frames(len(u))
    field = np.zeros((1 + len(frames), u.shape[1], 3), np.int64)
    field[0, :, 0] = u[0]
    field[1:, :, 0] = u[frames] - u[frames - 1]
    cost = min(kernels.grid_cost(field[:1], tables))
    return cost + (min(kernels.grid_cost(field[1:], tables)) if len(frames) else 0)


def _unpredict_kernel(y: np.ndarray, tmode: int, what: str) -> np.ndarray:
    q = unpredict(y, tmode, limit=None)
    # min and max, not |q|: numpy's abs leaves -2^63 negative (the compiled pass agrees)
    if q.size and (q.min() <= -_KERNEL_MAX_INDEX or q.max() >= _KERNEL_MAX_INDEX):
        raise StreamError(f"{what}: residual out of range (corrupt)")
    return q


def _decode_kernel(r: ByteReader, mode: int, rec: np.ndarray, max_error: float,
                   traversal: spatial.Traversal | None, split: bool, version: int | None = None) -> np.ndarray:
    n, V, _ = rec.shape
    what = r.what
    maps, v2, rigid, grid_rigid = None, 0, 0, 0
    if mode == RES_LOSSLESS:
        tmode, w0, w1, sigma = r.unpack("BBBB")
        use_spatial = sigma & 1
        v2 = sigma & (lossless.MAPPED | lossless.FLOAT_TEMPORAL | lossless.RIGID)
        if max_error != 0.0 or sigma & ~(1 | lossless.MAPPED | lossless.FLOAT_TEMPORAL | lossless.RIGID):
            raise StreamError(f"{what}: corrupt residual header (lossless block)")
        if v2 and ((version is not None and version < lossless.VERSION) or not _plus_zero(rec)):
            # lossless v2: version 6, over a base of +0.0 only
            raise StreamError(f"{what}: corrupt residual header (lossless v2 block)")
        rigid = sigma & lossless.RIGID
        if rigid and ((version is not None and version < lossless.RIGID_VERSION)
                      or sigma != 1 | lossless.MAPPED | lossless.RIGID or tmode != 1 or w1 != 3):
            # the rigid pose predictor: version 8, spatial, every axis binary, τ = 1, w1 = 3
            raise StreamError(f"{what}: corrupt residual header (rigid lossless block)")
        if sigma & lossless.MAPPED:  # per-axis decimal grids
            maps = [r.unpack("BBb") for _ in range(3)]
            for m in maps:
                lossless.check_map(*m, what)
        if rigid:
            if any(m[0] != lossless.MAP_BINARY for m in maps):
                raise StreamError(f"{what}: corrupt residual header (rigid block with a non-binary axis)")
            (window,) = r.unpack("B")
            if window > lossless_rigid.MAX_WINDOW:
                raise StreamError(f"{what}: corrupt residual header (rigid window {window} > "
                                  f"{lossless_rigid.MAX_WINDOW})")
        (size,) = r.unpack("I")
    else:
        s, extra, w0, w1 = r.unpack("dBBB")
        if not (0 < s <= 2 * max_error):
            raise StreamError(f"{what}: corrupt residual header")
        use_spatial = 1
        tmode = extra if mode == RES_KGRID else PRED_DELTA
        grid_rigid = mode == RES_KGRID and extra & lossless_rigid.GRID_RIGID
        if grid_rigid:
            # the rigid pose predictor on the grid: version 9, over a zero reconstruction, w1 = 3
            if ((version is not None and version < lossless_rigid.GRID_VERSION)
                    or extra != lossless_rigid.GRID_RIGID or w1 != 3 or not is_zero_reconstruction(rec)):
                raise StreamError(f"{what}: corrupt residual header (rigid grid-first block)")
            (window,) = r.unpack("B")
            if window > lossless_rigid.MAX_WINDOW:
                raise StreamError(f"{what}: corrupt residual header (rigid window {window} > "
                                  f"{lossless_rigid.MAX_WINDOW})")
            tmode = PRED_DELTA  # not used: the frames are rebuilt from the predictor below
        (size,) = r.unpack("I")
        if mode == RES_KLOOP and extra > 8:
            raise StreamError(f"{what}: corrupt residual header (fine grid 2^{extra})")
    if tmode not in KERNEL_TEMPORAL or w0 not in kernels.WEIGHTS or w1 not in kernels.WEIGHTS:
        raise StreamError(f"{what}: corrupt residual header (temporal mode or predictor)")
    data = bytes(r.take(size))
    if use_spatial:
        if traversal is None:
            raise StreamError(f"{what}: spatial residual in a stream without a topology")
        tables = traversal.tables
        if tables.n_vertices != V:
            raise StreamError(f"{what}: traversal does not match the stream's vertex count")
    else:
        tables = _no_spatial_tables(V)
    base = None if is_zero_reconstruction(rec) else rec  # None: skip the zero array's passes
    if mode == RES_KLOOP:
        fine = 1 << extra
        if base is None or (base.dtype == np.float32 and base.shape == rec.shape):
            # the kernel writes float32(value * unit [+ base]) as it decodes
            return _kernel_call(kernels.decode_loop_f32, data, n, tables, fine, w0, w1, s / fine, encoder=False,
                                what=what, split=split, rec=base)
        xh = _kernel_call(kernels.decode_loop, data, n, tables, fine, w0, w1, encoder=False, what=what,
                          split=split)
        fused = kernels.unpredict_f32(xh, PRED_NONE, s / fine, base)  # apply() in one pass
        return apply(base, xh, s / fine) if fused is None else fused[0]
    y = _kernel_call(kernels.decode_grid, data, n, tables, w0, w1, encoder=False, what=what, split=split)
    if mode == RES_LOSSLESS and rigid:
        (rsize,) = r.unpack("I")
        rem = bytes(r.take(rsize))
        return lossless_rigid.rebuild(y, rem, [m[1] - lossless.Q_BIAS for m in maps],
                                      lossless_rigid.rules_for(traversal), window, what)
    if mode == RES_KGRID and grid_rigid:
        k = lossless_rigid.grid_rebuild(y, lossless_rigid.rules_for(traversal), window, what)
        return kernels.scale_f32(k, s)[0]
    if mode == RES_LOSSLESS and v2:
        return lossless.decode_v2(y, tmode, maps, bool(sigma & lossless.FLOAT_TEMPORAL), r, what)
    if mode == RES_KGRID:  # unpredict, range check and apply in one compiled pass (y is scratch)
        fused = kernels.unpredict_f32(y, tmode, s, base, _KERNEL_MAX_INDEX)
        if fused is not None:
            if not fused[1]:
                raise StreamError(f"{what}: residual out of range (corrupt)")
            return fused[0]
    q = _unpredict_kernel(y, tmode, what)
    if mode == RES_KGRID:
        return kernels.scale_f32(q, s)[0] if base is None else apply(base, q, s)
    u = q if base is None else q + float_to_ordered(base)
    if u.size and (u.min() < -_MAX_LOSSLESS or u.max() >= _MAX_LOSSLESS):
        raise StreamError(f"{what}: lossless value out of range (corrupt)")
    return ordered_to_float(u)



def encode_residual(
    x: np.ndarray,
    rec: np.ndarray,
    max_error: float,
    modes: tuple[int, ...] = (0, 1),
    families: tuple[int, ...] | None = None,
    traversal: spatial.Traversal | None = None,
    spatial_coding: str = "auto",
    *,
    coder: str = "kernel",
    stream_version: int | None = None,
    trial: dict | None = None,
) -> tuple[int, bytes, np.ndarray]:
    """Code the residual of chunk ``x`` [n,V,3] over ``rec``; returns (mode, bytes, output).

    ``max_error == 0.0`` codes losslessly (mode 6, bit-exact float32; ``modes`` and
    ``spatial_coding`` do not apply); with ``stream_version`` None or >= 6 and a base of +0.0 the
    block may be lossless v2, which a stream of version 6 must carry
    (:func:`vcm.codec.lossless.block_version` says which). Otherwise ``modes`` are the temporal modes the caller
    allows (0 intra, 1 delta); with a ``traversal`` the spatial coding is tried too (alone when
    ``modes`` is empty): ``spatial_coding`` ``"auto"`` (grid-first or closed-loop, the
    smaller), ``"grid-first"`` or ``"closed-loop"`` (forced where it holds the bound).
    ``coder``: ``"kernel"`` (stream version 3's modes 4-5, the default) or ``"legacy"``
    (version 2's modes 2-3, entropy coded per block by constriction). ``stream_version``: the
    version of the stream the block goes into (None: :data:`WRITE_VERSION`); from
    :data:`SPLIT_VERSION` on, the kernel modes code three axis substreams. ``trial``: a dict
    that gets ``"sizes"`` where the kernel coded both spatial codings to choose (``"auto"``):
    the closed-loop bytes (None where it broke the bound) and the grid-first bytes it compared.
    """
    split = (WRITE_VERSION if stream_version is None else stream_version) >= SPLIT_VERSION
    if max_error == 0.0:
        # None: the writer's newest layout, where lossless v2 may appear (the encoder then raises
        # the stream to version 6); an older writer (WRITE_VERSION 3) or version < 6 never has it.
        newest = stream_version is None and WRITE_VERSION >= SPLIT_VERSION
        v2 = newest or (stream_version or 0) >= lossless.VERSION
        rigid = newest or (stream_version or 0) >= lossless.RIGID_VERSION
        return _encode_lossless(x, rec, traversal, split, v2, rigid)
    if coder not in ("kernel", "legacy"):
        raise ValueError(f"unknown residual coder {coder!r}")
    best: tuple[int, bytes] | None = None
    if traversal is not None and coder == "kernel" and not modes and is_zero_reconstruction(rec):
        g = _GridRows(x, None, max_error)
        chosen = _encode_kernel(x, None, max_error, traversal, spatial_coding, split, trial, g)
        if (spatial_coding == "auto" and split
                and (stream_version or lossless_rigid.GRID_VERSION) >= lossless_rigid.GRID_VERSION):
            other = _encode_grid_rigid(g, traversal, split, len(chosen[1]))
            if other is not None:
                chosen = other
        return chosen
    if is_zero_reconstruction(rec):  # the other paths index and write it: a real array
        rec = np.zeros(x.shape, np.float32)
    if traversal is not None and coder == "kernel":
        mode, blob, out = _encode_kernel(x, rec, max_error, traversal, spatial_coding, split)
        best = (mode, blob)
        if not modes:
            return mode, blob, out
    q, s, qout = quantise_residual(x, rec, max_error)
    if best is None:
        out = qout
    if traversal is not None and coder == "legacy":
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
            best, out = (mode, blob), qout
    if best is None:
        raise ValueError("no residual coding allowed")
    return best[0], best[1], out


def decode_residual(
    r: ByteReader,
    rec: np.ndarray,
    max_error: float,
    traversal: spatial.Traversal | None = None,
    expect_mode: int | None = None,
    *,
    stream_version: int | None = None,
) -> np.ndarray:
    """Read a residual block and apply it to the decoder's reconstruction ``rec``.

    ``traversal`` is needed for spatially predicted blocks (:func:`needs_traversal`);
    ``expect_mode`` is the mode the chunk kind byte announced; ``max_error`` 0 (a lossless
    stream) admits only lossless blocks; ``stream_version`` the version of the stream it comes
    from (None: :data:`WRITE_VERSION`), which decides the layout of the kernel modes' data.
    """
    (mode,) = r.unpack("B")
    lossless = max_error == 0.0
    if mode not in RES_NAMES or expect_mode not in (None, mode) or lossless != (mode == RES_LOSSLESS):
        raise StreamError(f"{r.what}: corrupt residual header")
    if mode in KERNEL_MODES:
        split = (WRITE_VERSION if stream_version is None else stream_version) >= SPLIT_VERSION
        return _decode_kernel(r, mode, rec, max_error, traversal, split, stream_version)
    (s,) = r.unpack("d")
    if not (0 < s <= 2 * max_error):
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
