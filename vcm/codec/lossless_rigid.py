"""Lossless rigid pose prediction (stream version 8): docs/format.md §3.3.8.

A lossless v2 block (r = 6) whose σ byte has bit 3 (:data:`RIGID`) codes all three axes on the
binary grid (MAP_BINARY: ``k = trunc(x / 2^Q)`` plus each value's raw remainder bits) and predicts
frame t >= 1 of each chunk vertex by vertex: per parallelogram rule (a, b, o) of the traversal,
the reference frame s's parallelogram error ``x_s[v] - (x_s[a] + x_s[b] - x_s[o])`` is expressed
in the orthonormal frame of triangle (a, o, b) in s and placed on the same triangle in frame t
(a limb that turned between two poses turns its local detail with it), added to frame t's
parallelogram, and averaged over the rules. The reference s is chosen per vertex and axis among
the last W frames by the residuals of the vertex's decoded mean neighbours (the decoder knows
them), ties to the smallest s. The kernel codes ``k - trunc(P / 2^Q)`` with weight 3 (no further
prediction: its contexts read residuals only, so the decoder decodes every residual first and
rebuilds the frames afterwards), frame 0 with its own spatial weight.

docs/bench/lossless-study.md is the study (horse / cat / lion poses 0.76 / 0.80 / 0.84 x the best
of fpzip and pcodec). Every prediction is float64 IEEE arithmetic (+ - * / sqrt) in the order
spelled here and in the format, so numpy, the compiled pass (``kernels/_crigid.c``) and the
independent spec reader give the same integers.

Stream version 9 (docs/format.md §3.3.9) makes the same prediction on a grid-first block's
integers (:func:`grid_residuals`, :func:`grid_rebuild`): the frames' k as float64 in place of the
float values, ``k̂ = floor(P + 0.5)``, no remainder bits.

Two paths, the same bytes and values: numpy (:func:`predict_residuals`, :func:`rebuild`, vectorised
per traversal group as the decoder must go) and the compiled ``_crigid`` (used unless missing or
``VCM_KERNELS=python``).
"""

from __future__ import annotations

import os
import struct

import numpy as np

from vcm.codec import kernels, lossless
from vcm.errors import StreamError

try:
    from vcm.codec.kernels import _crigid
except ImportError:  # no compiler when vcm was installed
    _crigid = None

#: Bit of the lossless block's σ byte: the rigid pose predictor (version >= 8).
RIGID = lossless.RIGID
#: Stream version that first carries rigid lossless blocks.
VERSION = lossless.RIGID_VERSION
#: Largest reference window a reader accepts (W; 0 means every earlier frame of the chunk).
MAX_WINDOW = 64
#: The windows the encoder tries (its trial's proxy on the sampled frames of each): the study's
#: pose sets reach their best with every earlier pose (9-10 frames), lion needs W >= 4; 16
#: bounds the decoder's work on long chunks, where an animation's frames mostly follow the last.
WINDOWS = (1, 4, 16)
#: The smallest window whose proxy is within this factor of the best one's is written.
WINDOW_SLACK = 1.01
#: No larger window is tried after one whose trial is this far above the v2 block's.
FAR = 1.25
#: The encoder tries the rigid block only on meshes with at most this many parallelogram rules
#: per vertex on average (a triangle mesh has about 2; warp-softbody-twist's tetrahedra 96, where
#: the trial alone took 20 s of CPU and the rigid map does not pay: lossless-study.md §3).
MAX_MEAN_RULES = 8
#: |k| bound of a binary axis (a float32 significand), as :data:`vcm.codec.lossless.K_LIMIT`.
K_LIMIT = lossless.K_LIMIT
#: The predicted k is clamped to this magnitude, so that k = prediction + residual stays exact.
K_PRED_LIMIT = K_LIMIT - 1
_F32_MAX = float(np.finfo(np.float32).max)


def compiled() -> bool:
    """Whether the compiled pass is used for this call (``VCM_KERNELS=python`` forces numpy)."""
    return _crigid is not None and os.environ.get("VCM_KERNELS", "").lower() != "python"


class Rules:
    """The traversal's parallelogram rules and decoded mean neighbours of one mesh as flat arrays
    in the format's canonical order (docs/format.md §3.3.8: each rule as (a, b, o) with a < b, a
    vertex's rules in ascending (a, b, o), its neighbours ascending; the kernel's tables list them
    in an order of their builder's, which integer sums do not see and float sums do), with each
    rule's and neighbour's *slot* (its place in its vertex's list), so sums run in that order."""

    def __init__(self, tables: kernels.KernelTables, group_sizes: np.ndarray) -> None:
        order, mptr, midx, pptr, pidx = (np.asarray(a, np.int64) for a in tables.astuple())
        V = len(order)
        self.V = V
        self.order = order
        n_rules = np.diff(pptr)
        self.count = np.zeros(V, np.int64)
        self.count[order] = n_rules
        self.r_owner = np.repeat(order, n_rules)
        self.r_slot = np.arange(len(self.r_owner)) - np.repeat(pptr[:-1], n_rules)
        abo = pidx.reshape(-1, 3)
        lo, hi, o = np.minimum(abo[:, 0], abo[:, 1]), np.maximum(abo[:, 0], abo[:, 1]), abo[:, 2]
        perm = np.lexsort((o, hi, lo, np.repeat(np.arange(V), n_rules)))
        self.a, self.b, self.o = lo[perm], hi[perm], o[perm]
        n_mean = np.diff(mptr)
        self.m_count = np.zeros(V, np.int64)
        self.m_count[order] = n_mean
        self.m_owner = np.repeat(order, n_mean)
        self.m_slot = np.arange(len(self.m_owner)) - np.repeat(mptr[:-1], n_mean)
        self.m_nb = midx[np.lexsort((midx, np.repeat(np.arange(V), n_mean)))]
        #: the compiled pass' tables: the kernel's, with the lists in this order (int32)
        i32 = lambda a: np.ascontiguousarray(a, np.int32)  # noqa: E731
        self.ctables = (i32(order), i32(mptr), i32(self.m_nb), i32(pptr),
                        i32(np.stack([self.a, self.b, self.o], axis=1).reshape(-1)))
        bounds = np.r_[0, np.cumsum(np.asarray(group_sizes, np.int64))]
        self.groups = [order[bounds[i]:bounds[i + 1]] for i in range(len(bounds) - 1)]
        self.group_sizes = np.asarray(group_sizes, np.int64)
        self._subs: list[Rules] | None = None

    def subset(self, members: np.ndarray) -> Rules:
        """The rules and neighbours of the vertices ``members`` only (same arrays, filtered)."""
        inside = np.zeros(self.V, bool)
        inside[members] = True
        S = object.__new__(Rules)
        S.V, S.count, S.m_count = self.V, self.count, self.m_count
        keep = inside[self.r_owner]
        S.r_owner, S.r_slot = self.r_owner[keep], self.r_slot[keep]
        S.a, S.b, S.o = self.a[keep], self.b[keep], self.o[keep]
        mk = inside[self.m_owner]
        S.m_owner, S.m_slot, S.m_nb = self.m_owner[mk], self.m_slot[mk], self.m_nb[mk]
        return S

    def group_rules(self) -> list[Rules]:
        if self._subs is None:
            self._subs = [self.subset(g) for g in self.groups]
        return self._subs

    def slot_sum(self, owner: np.ndarray, slot: np.ndarray, per_item: np.ndarray) -> np.ndarray:
        """Per vertex, +0.0 (or 0) plus its items' values added one at a time in slot order
        (``per_item`` [..., I, 3]); the result [..., V, 3]."""
        out = np.zeros(per_item.shape[:-2] + (self.V, 3), per_item.dtype)
        for j in range(int(slot.max(initial=-1)) + 1):
            sel = slot == j  # at most one item per vertex in a slot: no repeated index below
            out[..., owner[sel], :] += per_item[..., sel, :]
        return out


def _dot(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(p0·q0 + p1·q1) + p2·q2 over the last axis."""
    return (p[..., 0] * q[..., 0] + p[..., 1] * q[..., 1]) + p[..., 2] * q[..., 2]


def _cross(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(p1·q2 − p2·q1, p2·q0 − p0·q2, p0·q1 − p1·q0)."""
    return np.stack([p[..., 1] * q[..., 2] - p[..., 2] * q[..., 1],
                     p[..., 2] * q[..., 0] - p[..., 0] * q[..., 2],
                     p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]], axis=-1)


def _frame(u: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal frame (e1, e2, n) of edges u = a − o, w = b − o, and whether it is degenerate
    (u·u = 0 or n·n = 0, where the divisions below are not taken)."""
    uu = _dot(u, u)
    n = _cross(u, w)
    nn = _dot(n, n)
    bad = (uu == 0.0) | (nn == 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        e1 = u / np.sqrt(uu)[..., None]
        nz = n / np.sqrt(nn)[..., None]
    return e1, _cross(nz, e1), nz, bad


def predict(xt: np.ndarray, xs: np.ndarray, R: Rules) -> np.ndarray:
    """Float64 rigid predictions [S, V, 3] of frame t from references ``xs`` [S, V, 3] (float64),
    for the vertices that own rules or neighbours in ``R`` (others: garbage); ``xt`` [V, 3] holds
    frame t's decoded values at the rule and neighbour vertices. docs/format.md §3.3.8."""
    a, b, o, v = R.a, R.b, R.o, R.r_owner
    pt = (xt[a] + xt[b]) - xt[o]
    ps = (xs[:, a] + xs[:, b]) - xs[:, o]
    off = xs[:, v] - ps  # the reference's parallelogram error, in its own orientation
    e1s, e2s, ns, bad_s = _frame(xs[:, a] - xs[:, o], xs[:, b] - xs[:, o])
    e1t, e2t, nt, bad_t = _frame(xt[a] - xt[o], xt[b] - xt[o])
    l0, l1, l2 = _dot(e1s, off), _dot(e2s, off), _dot(ns, off)  # the error in frame s's axes
    rigid = pt + ((e1t * l0[..., None] + e2t * l1[..., None]) + nt * l2[..., None])
    delta = pt + off
    S = xs.shape[0]
    bad = bad_s | bad_t[None]
    n_bad = R.slot_sum(v, R.r_slot, np.broadcast_to(bad[..., None], (S, len(v), 3)).astype(np.int64))
    cnt = np.maximum(R.count, 1).astype(np.float64)[:, None]
    with np.errstate(invalid="ignore"):
        p_rigid = R.slot_sum(v, R.r_slot, rigid) / cnt
    p_delta = R.slot_sum(v, R.r_slot, delta) / cnt
    p = np.where(n_bad > 0, p_delta, p_rigid)
    # vertices without rules: the reference moved by the mean neighbours' motion (or kept)
    none = R.count == 0
    if none.any():
        mv = R.slot_sum(R.m_owner, R.m_slot, xt[R.m_nb][None] - xs[:, R.m_nb])
        moved = xs + mv / np.maximum(R.m_count, 1).astype(np.float64)[:, None]
        moved = np.where((R.m_count > 0)[:, None], moved, xs)
        p[:, none] = moved[:, none]
    return p


def to_k(p: np.ndarray, qs: list[int]) -> np.ndarray:
    """Predicted k of float64 predictions [..., 3]: trunc(P · 2^−Q) per axis, clamped to
    ±(2^24 − 1)."""
    k = np.empty(p.shape, np.int64)
    for d in range(3):
        scaled = p[..., d] * np.ldexp(1.0, -qs[d])
        k[..., d] = np.trunc(np.clip(scaled, -K_PRED_LIMIT, K_PRED_LIMIT)).astype(np.int64)
    return k


def refs(t: int, window: int) -> range:
    """The reference frames of frame t: the last ``window`` (0: every earlier frame)."""
    return range(max(0, t - window) if window else 0, t)


def _pick(kt: np.ndarray, kp: np.ndarray, R: Rules) -> np.ndarray:
    """Per vertex and axis, the index of the reference whose predicted k is nearest the decoded
    mean neighbours' k: least Σ |k_t[u] − k̂_s[u]| (int64), ties to the first (smallest s)."""
    diff = np.abs(kt[None, R.m_nb] - kp[:, R.m_nb])
    cost = R.slot_sum(R.m_owner, R.m_slot, diff)  # integer sums: any order gives the same
    return np.argmin(cost, axis=0)


def predict_residuals(x: np.ndarray, k: np.ndarray, qs: list[int], R: Rules, window: int,
                      frames: np.ndarray | None = None) -> np.ndarray:
    """Encoder side: the kernel's field [n, V, 3]: k[0], then ``k[t] − k̂[t]`` with the selected
    reference's rigid prediction, from the chunk ``x`` (float32) and its binary ``k``; with
    ``frames`` (each >= 1), those rows only."""
    if compiled():
        y = _compiled_encode(x, k, qs, R, window, None if frames is None else np.unique(frames))
        return y if frames is None else y[frames]
    x64 = x.astype(np.float64)
    todo = range(1, len(x)) if frames is None else [int(t) for t in frames]
    y = k.copy() if frames is None else np.empty((len(todo),) + k.shape[1:], np.int64)
    for i, t in enumerate(todo):
        # one reference at a time: a pass over every rule of a large mesh per reference is
        # temporaries of tens of bytes per rule
        kp = np.stack([to_k(predict(x64[t], x64[s:s + 1], R), qs)[0] for s in refs(t, window)])
        pick = _pick(k[t], kp, R)
        y[t if frames is None else i] = k[t] - np.take_along_axis(kp, pick[None], axis=0)[0]
    return y


def traversal_widths(k: np.ndarray, qs: list[int]) -> np.ndarray:
    """Remainder widths [n, V, 3] of binary axes with integers ``k``."""
    return np.stack([lossless._remainder_widths(k[..., d], qs[d]) for d in range(3)], axis=-1)


def pack_remainders(x: np.ndarray, k: np.ndarray, qs: list[int], order: np.ndarray) -> bytes:
    """u32 byte count and the remainder bits of the chunk in traversal order (t, then the
    traversal's vertex order, then axis)."""
    nb = np.empty(k.shape, np.int64)
    r = np.empty(k.shape, np.int64)
    for d in range(3):
        nb[..., d], r[..., d] = lossless.binary_remainders(np.ascontiguousarray(x[..., d]), k[..., d], qs[d])
    data = lossless.pack_bits(nb[:, order], r[:, order])
    return struct.pack("<I", len(data)) + data


def _read_bits(buf: np.ndarray, off: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """Values of widths ``nb`` (<= 32) at bit offsets ``off`` of ``buf`` (uint8, 8 bytes of slack)."""
    word = np.zeros(len(off), np.uint64)
    for i in range(5):  # the 5 bytes from the value's first (<= 7 + 32 bits), big-endian
        word = (word << np.uint64(8)) | buf[(off >> 3) + i].astype(np.uint64)
    word = word << np.uint64(24) << (off & 7).astype(np.uint64)
    return np.where(nb > 0, word >> (64 - np.maximum(nb, 1)).astype(np.uint64), 0).astype(np.int64)


def _values(k: np.ndarray, r: np.ndarray, qs: list[int], what: str) -> np.ndarray:
    """Float32 values [m, 3] of binary integers and remainders; refuses a non-finite one."""
    out = np.stack([lossless.binary_values(k[:, d], r[:, d], qs[d], what) for d in range(3)], axis=1)
    if not np.all(np.isfinite(out)):
        raise StreamError(f"{what}: lossless value not finite (corrupt)")
    return out


def rebuild(y: np.ndarray, rem: bytes, qs: list[int], R: Rules, window: int, what: str) -> np.ndarray:
    """Decoder side: float32 frames [n, V, 3] from the kernel's field ``y`` and the remainder bits
    ``rem`` (traversal order), group by group; refuses |k| >= 2^24, a remainder string of the
    wrong length or with nonzero padding, and a non-finite value."""
    n, V, _ = y.shape
    if compiled():
        return _compiled_decode(y, rem, qs, R, window, what)
    total = 8 * len(rem)
    buf = np.frombuffer(bytes(rem) + bytes(8), np.uint8)
    out = np.empty((n, V, 3), np.float32)
    pos = 0
    subs = R.group_rules()
    for t in range(n):
        kt = np.zeros((V, 3), np.int64)
        xt = np.zeros((V, 3), np.float64)
        rs = refs(t, window)
        ref = out[rs.start:t].astype(np.float64)
        kp = np.zeros((len(rs), V, 3), np.int64)
        for g, S in zip(R.groups, subs, strict=True):
            if t == 0:
                kg = y[0, g]
            else:
                kp[:, g] = to_k(predict(xt, ref, S), qs)[:, g]
                pick = _pick(kt, kp, S)[g]
                kg = np.take_along_axis(kp[:, g], pick[None], axis=0)[0] + y[t, g]
            if kg.size and (kg.min() <= -K_LIMIT or kg.max() >= K_LIMIT):
                raise StreamError(f"{what}: lossless value out of range (corrupt)")
            nb = traversal_widths(kg, qs).reshape(-1)
            end = pos + int(nb.sum())
            if end > total:
                raise StreamError(f"{what}: corrupt lossless remainder bits (length)")
            off = pos + np.cumsum(nb) - nb
            rg = _read_bits(buf, off, nb).reshape(-1, 3)
            pos = end
            kt[g] = kg
            vals = _values(kg, rg, qs, what)
            out[t, g] = vals
            xt[g] = vals
    _check_end(rem, pos, what)
    return out


def _check_end(rem: bytes, pos: int, what: str) -> None:
    if len(rem) != (pos + 7) // 8:
        raise StreamError(f"{what}: corrupt lossless remainder bits (length)")
    pad = -pos % 8
    if pad and rem[-1] & ((1 << pad) - 1):
        raise StreamError(f"{what}: corrupt lossless remainder bits (padding)")


def _compiled_encode(x: np.ndarray, k: np.ndarray, qs: list[int], R: Rules, window: int,
                     frames: np.ndarray | None = None) -> np.ndarray:
    y = np.ascontiguousarray(k, np.int64).copy()
    rows = None if frames is None else np.ascontiguousarray(frames, np.int64)
    _crigid.encode(R.ctables, np.ascontiguousarray(x, np.float32), np.ascontiguousarray(k, np.int64), y,
                   tuple(int(q) for q in qs), int(window), rows)
    return y


def _compiled_decode(y: np.ndarray, rem: bytes, qs: list[int], R: Rules, window: int, what: str) -> np.ndarray:
    out = np.empty(y.shape, np.float32)
    try:
        pos = _crigid.decode(R.ctables, np.ascontiguousarray(y, np.int64), bytes(rem), out,
                             tuple(int(q) for q in qs), int(window))
    except ValueError as e:
        raise StreamError(f"{what}: {e} (corrupt)") from None
    _check_end(rem, pos, what)
    return out


def rules_for(traversal) -> Rules:
    """The :class:`Rules` of a :class:`vcm.codec.spatial.Traversal`, built once and kept on it."""
    held = traversal.__dict__.get("_rigid_rules")
    if held is None:
        held = Rules(traversal.tables, traversal.group_sizes)
        traversal.__dict__["_rigid_rules"] = held
    return held


def binary_plan(x: np.ndarray) -> tuple[list[int], np.ndarray] | None:
    """(Q per axis, k [n, V, 3]) of chunk ``x`` with every axis on the binary grid; None where an
    axis is all zeros (no binade)."""
    qs = [lossless.binary_q(np.ascontiguousarray(x[..., d])) for d in range(3)]
    if any(q is None for q in qs):
        return None
    k = np.stack([lossless.binary_k(np.ascontiguousarray(x[..., d]), qs[d]) for d in range(3)], axis=-1)
    return qs, k


# --- the rigid pose predictor on a grid-first block's grid (stream version 9, docs/format.md §3.3.9)

#: Bit of a grid-first block's τ byte (mode 4): the block's frames t >= 1 are the rigid pose
#: predictor's residuals on the grid (τ is exactly this bit, w1 = 3, a window byte follows).
GRID_RIGID = lossless.GRID_RIGID
#: Stream version that first carries rigid grid-first blocks.
GRID_VERSION = lossless.GRID_RIGID_VERSION
#: |k| bound of a grid-first block's integers (residual.py's ``_KERNEL_MAX_INDEX``, 2^46).
GRID_K_LIMIT = 1 << 46
#: A predicted grid integer is clamped to this magnitude (k = prediction + residual stays exact).
GRID_K_PRED_LIMIT = GRID_K_LIMIT - 1


def grid_to_k(p: np.ndarray) -> np.ndarray:
    """Predicted grid integers of float64 predictions on the grid: floor(clamp(P) + 0.5), the
    clamp to ±(2^46 − 1) (both steps exact in float64, ties upward)."""
    return np.floor(np.clip(p, -GRID_K_PRED_LIMIT, GRID_K_PRED_LIMIT) + 0.5).astype(np.int64)


def grid_residuals(k: np.ndarray, R: Rules, window: int, frames: np.ndarray | None = None) -> np.ndarray:
    """Encoder side of a rigid grid-first block: the kernel's field [n, V, 3] of the chunk's grid
    integers ``k``: k[0], then ``k[t] − k̂[t]`` with the selected reference's rigid prediction
    made on the integers (as float64); with ``frames`` (each >= 1), those rows only."""
    if compiled() and hasattr(_crigid, "grid_encode"):
        y = np.ascontiguousarray(k, np.int64).copy()
        rows = None if frames is None else np.ascontiguousarray(np.unique(frames), np.int64)
        _crigid.grid_encode(R.ctables, np.ascontiguousarray(k, np.int64), y, int(window), rows)
        return y if frames is None else y[frames]
    kf = k.astype(np.float64)
    todo = range(1, len(k)) if frames is None else [int(t) for t in frames]
    y = k.copy() if frames is None else np.empty((len(todo),) + k.shape[1:], np.int64)
    for i, t in enumerate(todo):
        kp = np.stack([grid_to_k(predict(kf[t], kf[s:s + 1], R))[0] for s in refs(t, window)])
        pick = _pick(k[t], kp, R)
        y[t if frames is None else i] = k[t] - np.take_along_axis(kp, pick[None], axis=0)[0]
    return y


def grid_rebuild(y: np.ndarray, R: Rules, window: int, what: str) -> np.ndarray:
    """Decoder side: the grid integers [n, V, 3] of a rigid grid-first block from the kernel's
    field ``y``, frame by frame and traversal group by group; refuses a residual or an integer
    of magnitude >= 2^46."""
    n, V, _ = y.shape
    if compiled() and hasattr(_crigid, "grid_decode"):
        k = np.empty(y.shape, np.int64)
        try:
            _crigid.grid_decode(R.ctables, np.ascontiguousarray(y, np.int64), k, int(window))
        except ValueError as e:
            raise StreamError(f"{what}: {e} (corrupt)") from None
        return k
    if y.size and (y.min() <= -GRID_K_LIMIT or y.max() >= GRID_K_LIMIT):
        raise StreamError(f"{what}: residual out of range (corrupt)")
    k = np.empty((n, V, 3), np.int64)
    subs = R.group_rules()
    for t in range(n):
        if t == 0:
            k[0] = y[0]
            continue
        kt = np.zeros((V, 3), np.int64)
        xt = np.zeros((V, 3), np.float64)
        rs = refs(t, window)
        ref = k[rs.start:t].astype(np.float64)
        kp = np.zeros((len(rs), V, 3), np.int64)
        for g, S in zip(R.groups, subs, strict=True):
            kp[:, g] = grid_to_k(predict(xt, ref, S))[:, g]
            pick = _pick(kt, kp, S)[g]
            kg = np.take_along_axis(kp[:, g], pick[None], axis=0)[0] + y[t, g]
            if kg.size and (kg.min() <= -GRID_K_LIMIT or kg.max() >= GRID_K_LIMIT):
                raise StreamError(f"{what}: residual out of range (corrupt)")
            kt[g] = kg
            xt[g] = kg
        k[t] = kt
    return k
