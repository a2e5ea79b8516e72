"""Warp chunks (stream version 7): motion-compensated bases for large motion and poses.

A pose differs from the previous one by large limb rotations that temporal deltas and
neighbour prediction do not capture. A warp chunk cuts the mesh's vertices into K segments
(labels fitted by the encoder over the chunk's frames, sent once per chunk), blends one-hot
labels over the mesh's neighbours into integer weights, and codes each frame ``t`` as the
residual over its *base*: the decoded frame ``t - 1`` moved by the blend of K affine
transforms (quantised, sent per frame). The residual is coded by the residual layer exactly
as a reference chunk's (:func:`vcm.codec.residual.encode_residual` over ``rec``), so the
kernel and the bound are unchanged. Layout: docs/format.md 3.3.7.

The base is bit-reproducible: the weights are integers (sums and floor divisions), and
:func:`apply_blend` uses elementwise float64 operations in a fixed order (no reductions, no
fused multiply-add), so every decoder computes the same floats as the encoder.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vcm.codec import kernels, spatial
from vcm.codec import residual as res
from vcm.codec.entropy import ByteReader, decode_ints, encode_ints
from vcm.errors import StreamError

#: Chunk kind bit (with the reference bit): the chunk is a warp chunk.
KIND_WARP = 1 << 5
#: First stream version whose chunks may be warp chunks.
WARP_VERSION = 7
#: Segments at most, blend passes at most, the largest K x V (the decoder's weights) and the
#: largest P x K x V (the blend's work: a hostile stream at the earlier 2^24 weights and 32
#: passes made the decoder run 93 s and hold 7 GB; the encoder's K = 24, P = 4 stay within both
#: up to 174,762 vertices, and take fewer segments and passes beyond).
MAX_SEGMENTS = 64
MAX_PASSES = 32
MAX_WEIGHT_VALUES = 1 << 22
MAX_BLEND_WORK = 1 << 24
#: Fixed-point scale of the blend weights.
WEIGHT_ONE = 1 << 16
#: How each frame's transform integers are predicted: from the identity, or from the
#: previous frame's (smooth motion).
PRED_IDENTITY, PRED_PREVIOUS = 0, 1
#: Largest |transform integer| a reader accepts.
MAX_TRANSFORM_INT = 1 << 30
#: Parameters per segment and frame (a 3 x 4 affine map).
N_PARAMS = 12
#: The warp field's header: K, passes, prediction, centre, the two grid steps.
HEAD_FORMAT = "<BBB3ddd"


#: Vertices the encoder's fits use at most (evenly spaced), and frame pairs the segmentation
#: looks at at most.
FIT_VERTICES, SEGMENT_PAIRS = 16384, 8


@dataclass(frozen=True)
class WarpParams:
    """What the encoder chooses for a warp chunk."""

    segments: int = 24
    passes: int = 4
    #: The segmentation's fit-and-reassign rounds and the vertices it samples.
    iterations: int = 4
    sample: int = FIT_VERTICES
    #: Bytes the chunk's body must stay under (the plan it competes with, less the rest of
    #: its own plan): :func:`encode_warp` raises :class:`OverBudget` as soon as the bytes
    #: it has coded reach it. None: no limit. Not part of the stream.
    budget: int | None = None


class OverBudget(Exception):
    """:func:`encode_warp` stopped: the body's bytes so far reached ``WarpParams.budget``."""


#: A cheaper segmentation for the encoder's trials (the gate, the first group's window).
QUICK = WarpParams(iterations=1, sample=4096)


class Graph(NamedTuple):
    """The mesh's vertex graph in CSR form (int64): v's neighbours are ``idx[ptr[v]:ptr[v+1]]``."""

    ptr: np.ndarray
    idx: np.ndarray

    @property
    def owner(self) -> np.ndarray:
        """The vertex each ``idx`` entry belongs to."""
        return np.repeat(np.arange(len(self.ptr) - 1), np.diff(self.ptr))


def graph_from_edges(n_vertices: int, edges: np.ndarray) -> Graph:
    """The undirected graph of ``edges`` [E, 2] (loops dropped, duplicates merged)."""
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    e = e[e[:, 0] != e[:, 1]]
    key = np.unique(np.concatenate([e[:, 0] * n_vertices + e[:, 1], e[:, 1] * n_vertices + e[:, 0]]))
    a, b = key // max(n_vertices, 1), key % max(n_vertices, 1)
    ptr = np.concatenate([[0], np.cumsum(np.bincount(a, minlength=n_vertices))]).astype(np.int64)
    return Graph(ptr, b)


_ADJACENCY: list[tuple[spatial.Traversal, Graph]] = []


def adjacency(traversal: spatial.Traversal) -> Graph:
    """The mesh's vertex graph (vertices sharing a cell edge) from its traversal: the mean
    predictor lists every edge once, from the later-decoded end (its groups have no inner
    edges), so those lists both ways are the graph. Cached for the last few traversals."""
    for trav, g in _ADJACENCY:
        if trav is traversal:
            return g
    t = traversal.tables
    rows = np.repeat(t.order.astype(np.int64), np.diff(t.mptr.astype(np.int64)))
    g = graph_from_edges(traversal.n_vertices, np.stack([rows, t.midx.astype(np.int64)], 1))
    if len(_ADJACENCY) >= 4:
        _ADJACENCY.pop(0)
    _ADJACENCY.append((traversal, g))
    return g


def _neighbour_sums(g: Graph, w: np.ndarray) -> np.ndarray:
    """Per vertex, the sum of its neighbours' rows of ``w`` [V, k] (a column at a time: the
    gathered column is the only temporary)."""
    out = np.empty_like(w)
    lo, hi = g.ptr[:-1], g.ptr[1:]
    for j in range(w.shape[1]):
        c = np.concatenate([np.zeros(1, w.dtype), np.cumsum(w[g.idx, j])])
        out[:, j] = c[hi] - c[lo]
    return out


def blend_weights(labels: np.ndarray, k: int, graph: Graph, passes: int) -> np.ndarray:
    """Integer weights ``[V, k]`` (int64): the one-hot labels (scaled to :data:`WEIGHT_ONE`)
    replaced ``passes`` times by the floor of their mean over each vertex and its neighbours.
    Integer sums: exact in any order. While the weights are sparse (the encoder's few passes:
    a vertex has one inside a segment) a pass spreads only the nonzeros: every nonzero of
    vertex u is added to u and to each vertex that lists u as a neighbour, summed by
    ``bincount`` (float64 sums of integers far under 2^53: exact; 4-9x faster than the column
    sums). Once that spread would hold over half as many entries as the weights (many passes,
    as a hostile stream may ask), a pass sums each column over the neighbours instead, whose
    temporaries are one column: memory stays a few times the K x V weights either way."""
    V = len(labels)
    w = np.zeros((V, k), np.int64)
    w[np.arange(V), labels] = WEIGHT_ONE
    if passes == 0 or V == 0:
        return w
    deg = (np.diff(graph.ptr) + 1)[:, None]
    by_neighbour = np.argsort(graph.idx, kind="stable")
    listed_by = graph.owner[by_neighbour]  # the vertices listing u, u's run of by_neighbour
    run_start = np.concatenate([[0], np.cumsum(np.bincount(graph.idx, minlength=V))])
    cap = V * k // 2
    for _ in range(passes):
        if np.count_nonzero(w) > cap // 4:
            w = (w + _neighbour_sums(graph, w)) // deg
            continue
        u, j = np.nonzero(w)
        n_listed = run_start[u + 1] - run_start[u]
        if len(u) + int(n_listed.sum()) > cap:
            del u, j, n_listed
            w = (w + _neighbour_sums(graph, w)) // deg
            continue
        value = w[u, j].astype(np.float64)
        entry = np.repeat(np.arange(len(u)), n_listed)
        within = np.arange(len(entry)) - np.repeat(np.cumsum(n_listed) - n_listed, n_listed)
        target = np.concatenate([u, listed_by[run_start[u][entry] + within]])
        seg = np.concatenate([j, j[entry]])
        total = np.bincount(target * k + seg, np.concatenate([value, value[entry]]), V * k)
        w = total.astype(np.int64).reshape(V, k) // deg
    return w


class Blend:
    """The blend of fixed integer weights ``w`` [V, k] (:func:`blend_weights`), prepared once
    for every frame of a chunk: :meth:`apply` is :func:`apply_blend`, bit for bit, without
    finding each vertex's nonzero weights again per frame."""

    def __init__(self, w: np.ndarray):
        rows, cols = np.nonzero(w)  # row-major: each vertex's segments ascending
        first = np.searchsorted(rows, np.arange(len(w)))
        slot = np.arange(len(rows)) - first[rows]
        self.n_vertices = len(w)
        self.total = np.zeros(len(w), np.int64)
        #: Per slot s: (vertices with an s-th nonzero weight, its segment, the weight as float64).
        self.slots: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for s in range(int(slot.max(initial=-1)) + 1):
            sel = slot == s
            v, j = rows[sel], cols[sel]
            wv = w[v, j]
            self.total[v] += wv
            self.slots.append((v, j, wv.astype(np.float64)))
        self.total_f = self.total[:, None].astype(np.float64)

    def apply(self, src: np.ndarray, centre: np.ndarray, transforms: np.ndarray) -> np.ndarray:
        """:func:`apply_blend` of ``src`` with these weights (the same bits)."""
        x = src.astype(np.float64)
        c = np.asarray(centre, np.float64)
        t = np.asarray(transforms, np.float64)
        acc = np.zeros(src.shape, np.float64)
        for v, j, wf in self.slots:
            rel = x[v] - c
            tj = t[j]
            for i in range(3):
                p = rel[:, 0] * tj[:, i, 0]
                p = p + rel[:, 1] * tj[:, i, 1]
                p = p + rel[:, 2] * tj[:, i, 2]
                p = p + c[i]
                p = p + tj[:, i, 3]
                acc[v, i] = acc[v, i] + wf * p
        return (acc / self.total_f).astype(np.float32)


def apply_blend(src: np.ndarray, w: np.ndarray, centre: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """The base: ``src`` [V, 3] with vertex v at ``sum_j w_vj (A_j (x_v - c) + c + d_j) /
    sum_j w_vj`` (``transforms[j]`` = [A_j | d_j], float64 [k, 3, 4]), as float32.

    The order docs/format.md 3.3.7 fixes: per vertex, its nonzero weights in ascending
    segment order, each term's elementwise float64 operations as written (no reductions, no
    fused multiply-add): the same bits everywhere. Vectorised by *slot*: slot s holds every
    vertex's s-th nonzero weight, so the adds run in that order for all vertices at once
    (:class:`Blend`, which a chunk's frames share)."""
    return Blend(w).apply(src, centre, transforms)


def _sample(n: int, m: int) -> np.ndarray:
    return np.arange(n) if n <= m else np.unique(np.linspace(0, n - 1, m).round().astype(np.int64))


def fit_blend(src: np.ndarray, dst: np.ndarray, w: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Least-squares transforms ``[k, 3, 4]`` of :func:`apply_blend` moving ``src`` onto ``dst``
    (on at most :data:`FIT_VERTICES` vertices; segments without weight keep the identity)."""
    return BlendFit(w, centre).fit(src, dst)


class BlendFit:
    """:func:`fit_blend` for fixed weights ``w`` and ``centre``, prepared once for a chunk's
    frames: the sparse design's structure (each sampled vertex's nonzero weights, the normal
    equations' index pairs) does not depend on the frame. :meth:`fit` gives the same bits."""

    def __init__(self, w: np.ndarray, centre: np.ndarray):
        V, k = w.shape
        self.k, self.centre = k, centre
        self.idx = idx = _sample(V, FIT_VERTICES)
        wi = w[idx]
        self.rows, cols = np.nonzero(wi)  # row-major: each vertex's segments ascending
        self.wn = wi[self.rows, cols] / wi.sum(1)[self.rows]
        self.col4 = 4 * cols[:, None] + np.arange(4)  # [entries, 4]
        self.col4_flat = self.col4.reshape(-1)
        rows = self.rows
        slot = np.arange(len(rows)) - np.searchsorted(rows, np.arange(len(idx)))[rows]
        table = np.full((len(idx), int(slot.max(initial=0)) + 1), -1)
        table[rows, slot] = np.arange(len(rows))
        self.n4 = n4 = 4 * k
        # The design matrix is sparse (a vertex has weight in one segment, or a few near a
        # boundary): its normal equations summed over pairs of a row's entries, slot by slot.
        # Slots (b, a) sum the transposed products of slots (a, b) in the same order, so only
        # a <= b are summed; ``order`` adds them (or their transposes) in the order (a, b) of
        # every pair, the same bits as summing each pair.
        self.pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.order: list[tuple[int, bool]] = []
        upper: dict[tuple[int, int], int] = {}
        # A vertex fills its slots from 0: it has slots a and b where it has over max(a, b)
        # entries (the vertices in order, as a mask over all of them would give).
        filled = (table >= 0).sum(1)
        holding = [np.flatnonzero(filled > m) for m in range(table.shape[1])]
        for sa in range(table.shape[1]):
            for sb in range(sa, table.shape[1]):
                both = holding[sb]
                ea, eb = table[both, sa], table[both, sb]
                flat = self.col4[ea][:, :, None] * n4 + self.col4[eb][:, None, :]
                upper[sa, sb] = len(self.pairs)
                self.pairs.append((ea, eb, flat.reshape(-1)))
        for sa in range(table.shape[1]):
            for sb in range(table.shape[1]):
                self.order.append((upper[min(sa, sb), max(sa, sb)], sa > sb))
        self.empty = ~(wi > 0).any(0)

    def fit(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """The transforms ``[k, 3, 4]`` moving ``src`` onto ``dst`` (:func:`fit_blend`)."""
        idx, rows, n4, centre = self.idx, self.rows, self.n4, self.centre
        s = np.concatenate([src[idx].astype(np.float64) - centre, np.ones((len(idx), 1))], 1)
        vals = self.wn[:, None] * s[rows]  # [entries, 4]
        sums = []
        for ea, eb, flat in self.pairs:
            outer = vals[ea][:, :, None] * vals[eb][:, None, :]
            sums.append(np.bincount(flat, outer.reshape(-1), n4 * n4).reshape(n4, n4))
        h = np.zeros((n4, n4))
        for u, transposed in self.order:
            h += sums[u].T if transposed else sums[u]
        h += (1e-9 * np.trace(h) / len(h) + 1e-300) * np.eye(len(h))
        d = dst[idx].astype(np.float64)
        rhs = np.stack([np.bincount(self.col4_flat, (vals * d[rows, i][:, None]).reshape(-1), n4)
                        for i in range(3)], 1)
        # Unknowns: [A_j | c + d_j] per segment; the target is dst (the centre added back).
        theta = np.linalg.solve(h, rhs)  # [4k, 3]
        t = theta.reshape(self.k, 4, 3).transpose(0, 2, 1).copy()
        t[:, :, 3] -= centre
        t[self.empty] = np.concatenate([np.eye(3), np.zeros((3, 1))], 1)
        return t


def segment(frames: np.ndarray, k: int, adjacency: Graph, iterations: int = 4,
            seed: int = 0, sample: int = FIT_VERTICES) -> np.ndarray:
    """Labels ``[V]`` (uint8) in ``0..k-1``: vertices grouped so that each group's motion
    between frames of ``frames`` [T, V, 3] is close to one affine map per frame pair
    (k-means on trajectories to start, then alternating fits and reassignment, smoothed over
    the mesh's neighbours). Encoder side only: any labels decode."""
    T, V, _ = frames.shape
    pairs = _sample(T - 1, SEGMENT_PAIRS) + 1
    x = frames.astype(np.float64)
    feat = (x[np.concatenate([[0], pairs])] - x[0].mean(0)).transpose(1, 0, 2).reshape(V, -1)
    rng = np.random.default_rng(seed)
    sub = _sample(V, sample)
    k = min(k, len(sub))
    centres = feat[rng.choice(sub, size=k, replace=False)]
    fs = feat[sub]
    for _ in range(6):
        lab = (np.einsum("vd,kd->vk", fs, centres) * -2 + (centres ** 2).sum(1)[None]).argmin(1)
        cnt = np.bincount(lab, minlength=k)
        sums = _sums_by(lab, fs, k)
        filled = cnt > 0
        centres[filled] = sums[filled] / cnt[filled, None]
    # einsum, not BLAS: these products are small, and BLAS threads spin on a busy machine.
    labels = (np.einsum("vd,kd->vk", feat, centres) * -2 + (centres ** 2).sum(1)[None]).argmin(1)
    for _ in range(iterations):
        cost = np.zeros((V, k))
        for t in pairs:
            cost += _fit_cost(x[t - 1], x[t], _fit_hard(x[t - 1], x[t], labels, k, sub))
        labels = _smooth(cost.argmin(1), adjacency, k)
    return labels.astype(np.uint8)


def _sums_by(labels: np.ndarray, rows: np.ndarray, k: int) -> np.ndarray:
    """Per label, the sum of its ``rows`` [n, d] ([k, d]): ``np.add.at``'s sums (both add in
    row order), a bincount per column, 5-10x faster."""
    return np.stack([np.bincount(labels, rows[:, j], k) for j in range(rows.shape[1])], 1)


def _fit_cost(src: np.ndarray, dst: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """Per vertex and segment ([V, k]): the squared distance from ``dst`` to ``src`` moved by
    the segment's map ``tr`` [k, 3, 4]. Elementwise on [V, k] planes, a coordinate at a time
    (was one einsum over [V, k, 3], 3-4x slower); the sums in the order that einsum and the
    reduction over the coordinates used, so the labels are the same."""
    total = None
    for i in range(3):
        a = tr[:, i]
        p = src[:, 0:1] * a[:, 0] + src[:, 2:3] * a[:, 2]
        p = p + src[:, 1:2] * a[:, 1]
        p = p + a[:, 3]
        p = p - dst[:, i : i + 1]
        p = p * p
        total = p if total is None else total + p
    return total


def _fit_hard(src: np.ndarray, dst: np.ndarray, labels: np.ndarray, k: int, sub: np.ndarray) -> np.ndarray:
    """Per-segment least-squares affine maps [k, 3, 4] (identity under 4 vertices), all
    segments' normal equations summed at once and solved as one batch."""
    ls, s, d = labels[sub], src[sub], dst[sub]
    one = np.ones((len(sub), 1))
    # Per row: 1, s (3), d (3), s s^T (9), s d^T (9), summed per segment.
    feats = np.concatenate([one, s, d, (s[:, :, None] * s[:, None, :]).reshape(-1, 9),
                            (s[:, :, None] * d[:, None, :]).reshape(-1, 9)], 1)
    sums = _sums_by(ls, feats, k)
    cnt = sums[:, 0]
    ok = cnt >= 4
    n = np.maximum(cnt, 1)[:, None]
    cs, cd = sums[:, 1:4] / n, sums[:, 4:7] / n
    h = sums[:, 7:16].reshape(k, 3, 3) - n[:, :, None] * cs[:, :, None] * cs[:, None, :]
    g = sums[:, 16:25].reshape(k, 3, 3) - n[:, :, None] * cs[:, :, None] * cd[:, None, :]
    scale = np.maximum(1.0, np.abs(s).max(initial=0.0)) ** 2
    h = h + 1e-12 * scale * np.eye(3)
    h[~ok] = np.eye(3)
    lin = np.linalg.solve(h, g).transpose(0, 2, 1)  # [k, 3, 3]: dst ~ lin @ src + move
    lin[~ok] = np.eye(3)
    out = np.zeros((k, 3, 4))
    out[:, :, :3] = lin
    out[:, :, 3] = np.where(ok[:, None], cd - np.einsum("kij,kj->ki", lin, cs), 0.0)
    return out


def _smooth(labels: np.ndarray, graph: Graph, k: int, passes: int = 2) -> np.ndarray:
    """Each vertex takes the most common label among itself (counted 1.5) and its neighbours."""
    V = len(labels)
    owner = graph.owner
    for _ in range(passes):
        votes = np.bincount(owner * k + labels[graph.idx], minlength=V * k).reshape(V, k).astype(np.float64)
        votes[np.arange(V), labels] += 1.5
        labels = votes.argmax(1)
    return labels


# ------------------------------------------------------------------------- the chunk's bytes
def _encode_labels(labels: np.ndarray) -> bytes:
    """Runs of equal labels in vertex order: count, then the runs' labels and lengths - 1."""
    cut = np.flatnonzero(np.diff(labels.astype(np.int64))) + 1
    starts = np.concatenate([[0], cut])
    lengths = np.diff(np.concatenate([starts, [len(labels)]]))
    return (struct.pack("<I", len(starts)) + encode_ints(labels[starts].astype(np.int64))
            + encode_ints(lengths - 1))


def _decode_labels(r: ByteReader, n_vertices: int, k: int) -> np.ndarray:
    (n_runs,) = r.unpack("I")
    if not 1 <= n_runs <= n_vertices:
        raise StreamError(f"{r.what}: warp labels: {n_runs} runs for {n_vertices} vertices (corrupt)")
    values = decode_ints(r, n_runs)
    lengths = decode_ints(r, n_runs)
    if values.min() < 0 or values.max() >= k:
        raise StreamError(f"{r.what}: warp label out of range 0..{k - 1} (corrupt)")
    if lengths.min() < 0 or int(lengths.sum()) + n_runs != n_vertices:
        raise StreamError(f"{r.what}: warp label runs do not cover the {n_vertices} vertices (corrupt)")
    return np.repeat(values, lengths + 1).astype(np.uint8)


def _encode_transforms(q: np.ndarray) -> tuple[int, bytes]:
    """``q`` [n, k, 12] integers, predicted from the identity or from the previous frame (the
    smaller coding); contexts: the parameter's index."""
    best = None
    ctx = np.broadcast_to(np.arange(N_PARAMS), q.shape)
    for pred in (PRED_IDENTITY, PRED_PREVIOUS):
        s = q.copy()
        if pred == PRED_PREVIOUS:
            s[1:] -= q[:-1]
        blob = encode_ints(s, ctx, N_PARAMS)
        if best is None or len(blob) < len(best[1]):
            best = (pred, blob)
    return best


def _decode_transforms(r: ByteReader, pred: int, n: int, k: int) -> np.ndarray:
    ctx = np.broadcast_to(np.arange(N_PARAMS), (n, k, N_PARAMS))
    s = decode_ints(r, n * k * N_PARAMS, ctx.reshape(-1), N_PARAMS).reshape(n, k, N_PARAMS)
    if np.abs(s).max(initial=0) > MAX_TRANSFORM_INT:
        raise StreamError(f"{r.what}: warp transform out of range (corrupt)")
    if pred == PRED_PREVIOUS:
        s = np.cumsum(s, axis=0)
        if np.abs(s).max(initial=0) > MAX_TRANSFORM_INT:
            raise StreamError(f"{r.what}: warp transform out of range (corrupt)")
    return s


def dequantise(q: np.ndarray, step_lin: float, step_move: float) -> np.ndarray:
    """Float64 transforms ``[k, 3, 4]`` of one frame's integers ``q`` [k, 12] (row-major 3 x 4:
    the linear part as offsets from the identity in ``step_lin``, the move in ``step_move``)."""
    t = q.reshape(-1, 3, 4).astype(np.float64)
    t[:, :, :3] *= step_lin
    t[:, :, :3] += np.eye(3)
    t[:, :, 3] *= step_move
    return t


def _quantise(t: np.ndarray, step_lin: float, step_move: float) -> np.ndarray:
    q = np.empty(t.shape, np.int64)
    q[:, :, :3] = np.rint((t[:, :, :3] - np.eye(3)) / step_lin)
    q[:, :, 3] = np.rint(t[:, :, 3] / step_move)
    return np.clip(q, -MAX_TRANSFORM_INT, MAX_TRANSFORM_INT).reshape(len(t), N_PARAMS)


def segments_for(n_vertices: int, wanted: int) -> int:
    """The segment count the encoder uses for a mesh of ``n_vertices`` (K x V within the cap)."""
    return max(1, min(wanted, MAX_SEGMENTS, MAX_WEIGHT_VALUES // max(1, n_vertices), n_vertices))


def passes_for(n_vertices: int, k: int, wanted: int) -> int:
    """The blend passes the encoder uses for ``k`` segments (P x K x V within the cap)."""
    return max(0, min(wanted, MAX_PASSES, MAX_BLEND_WORK // max(1, k * n_vertices)))


def encode_warp(block: np.ndarray, prev: np.ndarray, max_error: float, traversal: spatial.Traversal,
                adjacency: Graph, params: WarpParams = WarpParams(),
                spatial_coding: str = "auto") -> tuple[bytes, int, np.ndarray]:
    """The warp field and residual blocks of frames ``block`` [n, V, 3] after the decoded frame
    ``prev`` [V, 3]: (bytes after the reference field, first block's residual mode, decoded
    frames [n, V, 3] float32)."""
    n, V, _ = block.shape
    k = segments_for(V, params.segments)
    passes = passes_for(V, k, params.passes)
    labels = segment(np.concatenate([prev[None], block]), k, adjacency, params.iterations,
                     sample=params.sample)
    w = blend_weights(labels, k, adjacency, passes)
    lo, hi = block.min((0, 1)).astype(np.float64), block.max((0, 1)).astype(np.float64)
    centre = (lo + hi) / 2
    reach = float(np.abs(np.concatenate([hi - centre, centre - lo])).max()) or 1.0
    # The linear part's grid moves a point at the block's reach by at most one bound.
    step_lin, step_move = max_error / reach, max_error
    labels_blob = _encode_labels(labels)
    # What the body holds for sure: the header, the labels, the residual blocks so far (the
    # maps' integers come at the end).
    spent = struct.calcsize(HEAD_FORMAT) + len(labels_blob)
    out = np.empty(block.shape, np.float32)
    qs, blobs, first_mode = [], [], -1
    coding = spatial_coding
    blend, fitter = Blend(w), BlendFit(w, centre)
    for t in range(n):
        ref = prev if t == 0 else out[t - 1]
        q = _quantise(fitter.fit(ref, block[t]), step_lin, step_move)
        base = blend.apply(ref, centre, dequantise(q, step_lin, step_move))
        mode, blob, dec = res.encode_residual(block[t : t + 1], base[None], max_error, (), None, traversal,
                                              spatial_coding=coding, stream_version=WARP_VERSION)
        if t == 0:
            first_mode = mode
            if spatial_coding == "auto":  # later frames follow the first frame's choice
                coding = "closed-loop" if mode == res.RES_KLOOP else "grid-first"
        out[t] = dec[0]
        qs.append(q)
        blobs.append(blob)
        spent += len(blob)
        if params.budget is not None and spent >= params.budget:
            raise OverBudget(f"warp chunk: {spent} bytes after {t + 1} of {n} frames")
    pred, tblob = _encode_transforms(np.stack(qs))
    head = struct.pack(HEAD_FORMAT, k, passes, pred, *centre, step_lin, step_move)
    return head + labels_blob + tblob + b"".join(blobs), first_mode, out


def decode_warp(r: ByteReader, prev: np.ndarray, n_frames: int, max_error: float,
                traversal: spatial.Traversal | None, adjacency: Graph | None,
                stream_version: int, first_mode: int | None = None) -> np.ndarray:
    """Frames ``[n_frames, V, 3]`` of a warp chunk read from ``r`` (after its reference field),
    ``prev`` the decoded frame before the chunk; ``first_mode``: the residual mode the kind
    byte announces for its first frame. Checks every field before it is used."""
    V = prev.shape[0]
    k, passes, pred, c0, c1, c2, step_lin, step_move = r.unpack(HEAD_FORMAT[1:])
    what = r.what
    if not 1 <= k <= MAX_SEGMENTS or k * V > MAX_WEIGHT_VALUES:
        raise StreamError(f"{what}: warp chunk with {k} segments (corrupt)")
    if passes > MAX_PASSES or passes * k * V > MAX_BLEND_WORK or pred not in (PRED_IDENTITY, PRED_PREVIOUS):
        raise StreamError(f"{what}: corrupt warp header")
    centre = np.array([c0, c1, c2])
    fields = np.array([c0, c1, c2, step_lin, step_move])
    if not np.all(np.isfinite(fields)) or not (step_lin > 0 and step_move > 0):
        raise StreamError(f"{what}: warp header has a non-finite centre or step (corrupt)")
    if traversal is None or adjacency is None:
        raise StreamError(f"{what}: warp chunk in a stream without a topology")
    labels = _decode_labels(r, V, k)
    q = _decode_transforms(r, pred, n_frames, k)
    blend = Blend(blend_weights(labels, k, adjacency, passes))
    out = np.empty((n_frames, V, 3), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for t in range(n_frames):
            tr = dequantise(q[t], step_lin, step_move)
            base = blend.apply(prev if t == 0 else out[t - 1], centre, tr)
            if not np.all(np.isfinite(base)):
                raise StreamError(f"{what}: warp transform moves vertices out of range (corrupt)")
            mode = r.peek_u8()
            if mode not in (res.RES_KGRID, res.RES_KLOOP) or (t == 0 and first_mode not in (None, mode)):
                raise StreamError(f"{what}: warp frame {t}'s residual block has mode {mode} (corrupt)")
            out[t] = res.decode_residual(r, base[None], max_error, traversal, mode,
                                         stream_version=stream_version)[0]
    return out


#: The warp plan is tried where the gate's warped frame costs under this share of the same
#: frame over the unmoved one (kernel size proxy; docs/bench/rate.md "Warp chunks").
TRY_RATIO = 0.95


def gate_ratio(block: np.ndarray, max_error: float, traversal: spatial.Traversal,
               params: WarpParams = WarpParams()) -> float:
    """The kernel's size proxy of one frame mid-``block`` [n, V, 3] over its warped
    predecessor, divided by the same over the unmoved predecessor (inf for under 2 frames
    or no motion): a cheap look at whether a warp chunk can pay, fitted on that pair only."""
    held, moved = gate_costs(block, max_error, traversal, params)
    return moved / held if held and moved is not None else float("inf")


def gate_costs(block: np.ndarray, max_error: float, traversal: spatial.Traversal,
               params: WarpParams = WarpParams(), min_saving: float = 0.0) -> tuple[int, int | None]:
    """(held, moved): the kernel's size proxy (bits) of one frame mid-``block`` [n, V, 3] over
    its unmoved predecessor and over that predecessor warped, segmented and fitted on that
    pair only ((0, None) for under 2 frames or no motion). ``moved`` is None, and nothing is
    fitted, where ``held`` leaves no room for a saving of ``min_saving`` bits: the proxy
    costs at least a bit per coordinate, whatever the base."""
    n, V, _ = block.shape
    if n < 2:
        return 0, None
    t = n // 2
    a, b = block[t - 1], block[t]
    step = 2.0 * max_error

    def cost(ref: np.ndarray) -> int:  # the residual's grid indices, the best weight's proxy
        q = np.rint((b - ref.astype(np.float64)) / step).astype(np.int64)
        return min(kernels.grid_cost(q[None], traversal.tables))

    held = cost(a)
    if not held or held - 3 * traversal.tables.n_vertices < max(min_saving, 1):
        return held, None
    adj = adjacency(traversal)
    k = segments_for(V, params.segments)
    labels = segment(block[t - 1 : t + 1], k, adj, QUICK.iterations, sample=QUICK.sample)
    w = blend_weights(labels, k, adj, passes_for(V, k, params.passes))
    centre = (a.min(0).astype(np.float64) + a.max(0)) / 2
    base = apply_blend(a, w, centre, fit_blend(a, b, w, centre))
    return held, cost(base)
