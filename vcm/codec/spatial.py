"""Spatio-temporal prediction of integer grid indices on a mesh (the error-bounded layer).

A registered sequence moves smoothly in space as well as in time: a vertex's motion is close
to the motion of its neighbours (Dynapack, Ibarria & Rossignac 2003; MPEG-4 FAMC). This module
predicts an integer field ``y[n, V, 3]`` (grid indices of a frame, or their temporal
differences) at each vertex from the values of neighbours the decoder has *already decoded*,
so prediction is closed-loop and exact in integers: the decoder rebuilds ``y`` bit for bit.

Traversal (a function of the connectivity only, so the decoder rebuilds it from the
topology): breadth-first *levels* from a central seed of every connected component; inside a
level, a greedy colouring in vertex order splits it into *groups* of mutually non-adjacent
vertices. Groups are decoded in (level, colour) order; every vertex sees all its neighbours of
earlier groups — those of lower levels and the earlier-coloured ones of its own level — and
one group is one vectorised step for all frames of a chunk at once.

Predictors (chosen per block, ``weight`` in {0, 1, 2} of 2):

- mean: the rounded mean of the decoded neighbours' values;
- parallelogram: for each triangle ``(v, a, b)`` with ``a, b`` decoded and a decoded vertex
  ``o`` opposite the edge ``(a, b)``, ``y[a] + y[b] - y[o]``, averaged (Draco's and
  Touma–Gotsman's rule, applied to motion instead of positions);
- their average.

All arithmetic is on int64 with an explicit round-half-up division, so encoder and decoder
agree on every machine. Residual symbols are entropy coded with contexts from the mean
magnitude of the decoded neighbours' residuals in the same frame (a moving region is coded
with wider models than a still one). Byte layout: docs/format.md, "Spatial block".
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from vcm.codec import kernels
from vcm.codec.entropy import METHOD_CATEGORICAL, METHOD_LAPLACE, ByteReader, IntBlockDecoder, encode_ints
from vcm.codec.kernels import KernelTables
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology

if TYPE_CHECKING:  # scipy is imported only by the version-2 paths (decoding needs it not)
    import scipy.sparse as sp

#: Predictor weights of the parallelogram term, in halves: 0 mean, 1 average, 2 parallelogram.
WEIGHTS = (0, 1, 2)
#: Context buckets: thresholds on the mean |residual| of the decoded neighbours; vertices with
#: no decoded neighbour get a bucket of their own.
_THRESHOLDS = np.array([0.25, 0.75, 1.25, 2.0, 3.0, 4.5, 7.0, 11.0, 18.0, 30.0, 60.0])
N_BUCKETS = len(_THRESHOLDS) + 2
N_CTX = 3 * N_BUCKETS
# Gaussian models never beat Laplace on prediction residuals: skip the third trial.
_METHODS = (METHOD_LAPLACE, METHOD_CATEGORICAL)
#: Decoded values beyond this are corruption (int64 prediction sums must not overflow).
_MAX_VALUE = 1 << 40


def _round_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``round(num / den)`` with halves rounded up (den > 0), as int64.

    Computed in float64, which is exact here: |num| < 2^50 and den < 2^12, so a quotient
    within 1/(2 den) of a half is never rounded onto it, and IEEE division gives the same
    result on every machine.
    """
    return np.floor(num / den + 0.5).astype(np.int64)


@dataclass
class Traversal:
    """Decoding order and prediction tables of one mesh (built by :func:`build_traversal`).

    ``tables`` holds the compact int32 arrays the kernel of stream version 3 reads (O(V),
    :class:`vcm.codec.kernels.KernelTables`); ``group_sizes`` the number of vertices of each
    decoding group (in ``tables.order``). The sparse ``[V, V]`` matrices of the version-2
    blocks (``mean @ y`` sums the decoded neighbours, ``para @ y`` the parallelogram
    predictions; ``n_mean`` / ``n_para`` count them) are derived on first use only.
    """

    n_vertices: int
    tables: KernelTables
    group_sizes: np.ndarray

    @cached_property
    def groups(self) -> list[np.ndarray]:
        order = self.tables.order.astype(np.int64)
        bounds = np.r_[0, np.cumsum(self.group_sizes)]
        return [order[bounds[i] : bounds[i + 1]] for i in range(len(self.group_sizes))]

    def _rows(self, ptr: np.ndarray) -> np.ndarray:
        return np.repeat(self.tables.order.astype(np.int64), np.diff(ptr))

    @cached_property
    def mean(self) -> sp.csr_matrix:
        import scipy.sparse as sp

        t, n = self.tables, self.n_vertices
        rows = self._rows(t.mptr)
        return sp.csr_matrix((np.ones(len(rows), np.int64), (rows, t.midx.astype(np.int64))), shape=(n, n))

    @cached_property
    def para(self) -> sp.csr_matrix:
        import scipy.sparse as sp

        t, n = self.tables, self.n_vertices
        v = self._rows(t.pptr)
        abo = t.pidx.astype(np.int64).reshape(-1, 3)
        vals = np.r_[np.ones(2 * len(v), np.int64), -np.ones(len(v), np.int64)]
        return sp.csr_matrix((vals, (np.r_[v, v, v], np.r_[abo[:, 0], abo[:, 1], abo[:, 2]])), shape=(n, n))

    @cached_property
    def n_mean(self) -> np.ndarray:
        return np.bincount(self._rows(self.tables.mptr), minlength=self.n_vertices).astype(np.int64)

    @cached_property
    def n_para(self) -> np.ndarray:
        return np.bincount(self._rows(self.tables.pptr), minlength=self.n_vertices).astype(np.int64)

    def group_tables(self) -> list[tuple[np.ndarray, sp.csr_matrix, sp.csr_matrix]]:
        """Per group: (vertices, rows of ``mean``, rows of ``para``), cached."""
        if not hasattr(self, "_rows_cache"):
            self._rows_cache = [(g, self.mean[g], self.para[g]) for g in self.groups]
        return self._rows_cache


class _Graph(NamedTuple):
    """Undirected adjacency in CSR form (int32): the neighbours of v are ``idx[ptr[v]:ptr[v+1]]``."""

    ptr: np.ndarray
    idx: np.ndarray

    @property
    def n(self) -> int:
        return len(self.ptr) - 1


def _adjacency(n: int, edges: np.ndarray) -> _Graph:
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    e = e[e[:, 0] != e[:, 1]]
    rows, cols = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    key = _sorted_unique(rows * max(n, 1) + cols)  # rows sorted, columns sorted inside, no repeats
    rows, cols = key // max(n, 1), key % max(n, 1)
    ptr = np.r_[0, np.cumsum(np.bincount(rows, minlength=n))]
    return _Graph(np.ascontiguousarray(ptr, np.int32), np.ascontiguousarray(cols, np.int32))


def _bfs(g: _Graph, sources: np.ndarray) -> np.ndarray:
    """Hop distance to the nearest source (the multi-source breadth-first search, compiled)."""
    return kernels.bfs(g.ptr, g.idx, np.asarray(sources)).astype(np.int64)


def _seeds(g: _Graph) -> np.ndarray:
    """One central vertex per connected component (smallest index among equals)."""
    label = kernels.components(g.ptr, g.idx).astype(np.int64)
    n_comp = int(label.max(initial=-1)) + 1
    first = np.full(n_comp, g.n)
    np.minimum.at(first, label, np.arange(g.n))
    members = np.split(np.argsort(label, kind="stable"), np.cumsum(np.bincount(label, minlength=n_comp))[:-1])

    def farthest(dist: np.ndarray) -> np.ndarray:
        # argmax: smallest index among the farthest (members are ascending)
        return np.array([idx[np.argmax(dist[idx])] for idx in members], np.int64)

    if n_comp > 64:  # many small parts (particles, debris): their first vertex is central enough
        return first
    d0 = _bfs(g, first)
    f = farthest(d0)
    df = _bfs(g, f)
    gg = farthest(df)
    dg = _bfs(g, gg)
    ecc = np.maximum(df, dg)
    return np.array([idx[np.argmin(ecc[idx])] for idx in members], np.int64)


def _levels(g: _Graph, seeds: np.ndarray) -> np.ndarray:
    """Breadth-first level of every vertex from the seeds (all components at once)."""
    return _bfs(g, seeds)


def _colours(g: _Graph, level: np.ndarray) -> np.ndarray:
    """Greedy colouring, in vertex order, of the graph restricted to each level (compiled)."""
    return kernels.greedy_colours(g.ptr, g.idx, level).astype(np.int64)


def _parallelograms(triangles: np.ndarray, key: np.ndarray, n: int) -> np.ndarray:
    """Parallelogram rules ``[R, 4]`` as (v, a, b, o): prediction of v is y[a] + y[b] - y[o],
    for every pair of triangles sharing the edge (a, b) whose other vertices are all decoded
    (lower ``key``) before v."""
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    none = np.zeros((0, 4), np.int64)
    if len(tri) == 0:
        return none
    fast = kernels.parallelogram_rules(tri, key)
    if fast is not None:
        return fast
    # Corners (v; a, b): every triangle contributes its three vertices with the opposite edge.
    corner = np.concatenate([tri[:, [0, 1, 2]], tri[:, [1, 2, 0]], tri[:, [2, 0, 1]]])
    lo = np.minimum(corner[:, 1], corner[:, 2])
    hi = np.maximum(corner[:, 1], corner[:, 2])
    ekey = lo * n + hi
    order = np.argsort(ekey, kind="stable")
    ekey, corner = ekey[order], corner[order]
    starts = np.flatnonzero(np.r_[True, ekey[1:] != ekey[:-1]])
    sizes = np.diff(np.r_[starts, len(ekey)])
    vs, os_ = [], []
    # Pairs of corners sharing an edge: (v, o) both ways; edges with more than two triangles
    # (non-manifold, tetrahedral faces) give every ordered pair.
    for size in np.unique(sizes):
        if size < 2:
            continue
        grp = starts[sizes == size][:, None] + np.arange(size)[None, :]
        i, j = np.nonzero(~np.eye(size, dtype=bool))
        vs.append(grp[:, i].ravel())
        os_.append(grp[:, j].ravel())
    if not vs:
        return none
    ci, cj = np.concatenate(vs), np.concatenate(os_)
    v, a, b, o = corner[ci, 0], corner[ci, 1], corner[ci, 2], corner[cj, 0]
    ok = (key[a] < key[v]) & (key[b] < key[v]) & (key[o] < key[v]) & (o != v)
    return np.stack([v[ok], a[ok], b[ok], o[ok]], axis=1)


def build_traversal(n_vertices: int, edges: np.ndarray, triangles: np.ndarray | None = None) -> Traversal:
    """Decoding order and prediction tables for a mesh; deterministic in its connectivity.

    Args:
        n_vertices: V.
        edges: unique undirected edges ``[E, 2]`` (``Topology.edges()``).
        triangles: triangles ``[F, 3]`` for parallelogram rules (surface triangles, or the
            faces of tetrahedra), or None.
    """
    n = int(n_vertices)
    adj = _adjacency(n, edges)
    level = _levels(adj, _seeds(adj))
    colour = _colours(adj, level)
    gkey = level * (int(colour.max(initial=0)) + 1) + colour
    uniq, group_of = np.unique(gkey, return_inverse=True)
    group_of = group_of.reshape(-1)
    order = np.argsort(group_of, kind="stable")
    position = np.empty(n, np.int64)
    position[order] = np.arange(n)
    # Mean predictor: the neighbours of earlier groups (a group has no inner edges), listed
    # per decoding position.
    rows = np.repeat(np.arange(n), np.diff(adj.ptr))
    cols = adj.idx.astype(np.int64)
    causal = group_of[cols] < group_of[rows]
    rows, cols = rows[causal], cols[causal]
    by_pos = np.argsort(position[rows], kind="stable")  # the order inside a list does not matter
    mptr = np.r_[0, np.cumsum(np.bincount(position[rows], minlength=n))]
    tri = np.zeros((0, 3), np.int64) if triangles is None else triangles
    rules = _parallelograms(tri, group_of, n)
    rules = rules[np.argsort(position[rules[:, 0]], kind="stable")]
    pptr = np.r_[0, np.cumsum(np.bincount(position[rules[:, 0]], minlength=n))]
    i32 = lambda a: np.ascontiguousarray(a, np.int32)  # noqa: E731
    tables = KernelTables(i32(order), i32(mptr), i32(cols[by_pos]), i32(pptr), i32(rules[:, 1:].reshape(-1)))
    return Traversal(n, tables, np.bincount(group_of, minlength=len(uniq)).astype(np.int64))


def _predict_rows(
    ymat: np.ndarray,
    mean_rows: sp.csr_matrix,
    para_rows: sp.csr_matrix,
    c: np.ndarray,
    q: np.ndarray,
    weight: int,
) -> np.ndarray:
    """Predictions for some vertices from ``ymat`` ``[V, m]`` (columns: frames x axes)."""
    sm = np.asarray(mean_rows @ ymat)
    c1 = np.maximum(c, 1)[:, None]
    pred = np.where(c[:, None] > 0, _round_div(sm, c1), 0)
    if weight == 0 or not para_rows.nnz:
        return pred
    sp_ = np.asarray(para_rows @ ymat)
    q1 = np.maximum(q, 1)[:, None]
    if weight == 2:
        alt = _round_div(sp_, q1)
    else:
        alt = _round_div(sm * q1 + sp_ * c1, 2 * c1 * q1)
    return np.where(q[:, None] > 0, alt, pred)


def _contexts(abs_mean_sum: np.ndarray, c: np.ndarray, n_frames: int) -> np.ndarray:
    """Context ids ``[k, n_frames*3]`` from the decoded neighbours' summed |residual|."""
    m = abs_mean_sum / np.maximum(c, 1)[:, None]
    b = np.searchsorted(_THRESHOLDS, m, side="right")
    b = np.where(c[:, None] > 0, b, N_BUCKETS - 1)
    axis = np.tile(np.arange(3), n_frames)[None, :]
    return axis * N_BUCKETS + b


def residuals(trav: Traversal, y: np.ndarray, weight: int) -> np.ndarray:
    """Prediction residuals of ``y`` ``[n, V, 3]`` (encoder side: all values known)."""
    n = y.shape[0]
    ymat = np.ascontiguousarray(np.asarray(y, np.int64).transpose(1, 0, 2).reshape(trav.n_vertices, n * 3))
    pred = _predict_rows(ymat, trav.mean, trav.para, trav.n_mean, trav.n_para, weight)
    return ymat - pred


def _symbols_and_contexts(trav: Traversal, r: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``[V, n*3]`` reordered group by group, with their contexts."""
    ctx = _contexts(np.asarray(trav.mean @ np.abs(r)), trav.n_mean, n)
    order = np.concatenate(trav.groups)
    return r[order].reshape(-1), ctx[order].reshape(-1)


#: Frames of a block looked at to choose its predictor (a proxy, spread over the block).
_ESTIMATE_FRAMES = 8


def cost_estimate(trav: Traversal, y: np.ndarray, weight: int) -> float:
    """A quick size proxy in bits per value (mean log2(1 + |r|) + 1) on a few frames of
    ``y``: chooses among predictors without entropy coding each."""
    if len(y) > _ESTIMATE_FRAMES:
        y = y[np.linspace(0, len(y) - 1, _ESTIMATE_FRAMES).round().astype(int)]
    r = residuals(trav, y, weight)
    return float(np.log2(1.0 + np.abs(r)).mean()) + 1.0


def decode_block(trav: Traversal, r: ByteReader, n: int, scale: int = 1) -> np.ndarray:
    """Inverse of :func:`encode_residual_block` (``scale`` 1) and of the closed-loop blocks of
    :func:`encode_symbol_blocks` (``scale`` = the fine-grid factor): ``y`` ``[n, V, 3]`` int64,
    each value its prediction plus ``scale`` times its residual symbol."""
    if n == 0:
        return np.zeros((0, trav.n_vertices, 3), np.int64)
    (w,) = r.unpack("B")
    if w not in WEIGHTS:
        raise StreamError(f"{r.what}: unknown spatial predictor {w}")
    V = trav.n_vertices
    m = n * 3
    dec = IntBlockDecoder(r, V * m, N_CTX)
    ymat = np.zeros((V, m), np.int64)
    absr = np.zeros((V, m), np.int64)
    for g, mean_rows, para_rows in trav.group_tables():
        c, q = trav.n_mean[g], trav.n_para[g]
        ctx = _contexts(np.asarray(mean_rows @ absr), c, n)
        res = dec.next(len(g) * m, ctx).reshape(len(g), m)
        pred = _predict_rows(ymat, mean_rows, para_rows, c, q, w)
        ymat[g] = pred + scale * res
        absr[g] = np.abs(res)
        if np.abs(ymat[g]).max(initial=0) > _MAX_VALUE:
            raise StreamError(f"{r.what}: spatial prediction out of range (corrupt)")
    dec.finish()
    return ymat.reshape(V, n, 3).transpose(1, 0, 2).copy()


def encode_residual_block(trav: Traversal, r: np.ndarray, w: int) -> bytes:
    """A spatial block from residual symbols ``r`` ``[V, n*3]`` already computed with weight
    ``w`` by :func:`residuals`."""
    return _encode_symbols(trav, r, r.shape[1] // 3, w) if r.size else b""


def _encode_symbols(trav: Traversal, k: np.ndarray, n: int, w: int) -> bytes:
    sym, ctx = _symbols_and_contexts(trav, k, n)
    seg = [len(g) * n * 3 for g in trav.groups]
    return struct.pack("<B", w) + encode_ints(sym, ctx, N_CTX, methods=_METHODS, segment=seg)


def entropy_estimate(sym: np.ndarray) -> float:
    """Zero-order entropy in bits of residual symbols ``[V, n*3]`` (per axis): compares
    codings without entropy coding each."""
    bits = 0.0
    s = np.asarray(sym, np.int64).reshape(sym.shape[0], -1, 3)
    for a in range(3):
        v = s[:, :, a].ravel()
        if not v.size:
            continue
        counts = np.bincount(v - v.min())
        counts = counts[counts > 0].astype(np.float64)
        bits -= float((counts * np.log2(counts / v.size)).sum())
    return bits


def encode_symbol_blocks(trav: Traversal, k: np.ndarray, weights: tuple[int, int]) -> bytes:
    """The two blocks (frame 0, later frames) of closed-loop symbols ``k`` ``[V, n*3]``."""
    n = k.shape[1] // 3
    blob = _encode_symbols(trav, k[:, :3], 1, weights[0])
    if n > 1:
        blob += _encode_symbols(trav, k[:, 3:], n - 1, weights[1])
    return blob


def closed_loop(
    trav: Traversal, target: np.ndarray, fine: int, weights: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop prediction on a fine grid: frame 0 predicted in space, later frames as the
    previous *decoded* frame plus the decoded neighbours' motion, each residual quantised to
    ``fine`` fine-grid units *inside* the loop (so rounding errors do not add up: every
    decoded value is within fine/2 of ``target``).

    Args:
        target: ``[n, V, 3]`` float64 positions in fine-grid units.
        fine: fine-grid units per coarse step (the residual grid).
        weights: predictor weights for frame 0 and for the motion of later frames.

    Returns:
        The residual symbols ``[V, n*3]`` (coded by :func:`encode_symbol_blocks`, read back
        with :func:`decode_block` and ``scale=fine``) and the decoded fine-grid positions
        ``[n, V, 3]`` int64.
    """
    n, V = target.shape[0], trav.n_vertices
    X = np.ascontiguousarray(target.transpose(1, 0, 2).reshape(V, n * 3))
    xh = np.zeros((V, n * 3), np.int64)
    k = np.zeros((V, n * 3), np.int64)
    dxh = np.zeros((V, (n - 1) * 3), np.int64)
    w0, w1 = weights
    for g, mean_rows, para_rows in trav.group_tables():
        c, q = trav.n_mean[g], trav.n_para[g]
        p0 = _predict_rows(xh[:, :3], mean_rows, para_rows, c, q, w0)
        k0 = np.rint((X[g, :3] - p0) / fine).astype(np.int64)
        prev = p0 + fine * k0
        xh[g, :3], k[g, :3] = prev, k0
        if n == 1:
            continue
        motion = _predict_rows(dxh, mean_rows, para_rows, c, q, w1)
        # The loop x[t] = x[t-1] + m[t] + fine * rint((X[t] - x[t-1] - m[t]) / fine) has a
        # closed form: x[t] - S[t] (S the running sum of m) stays on the lattice x[0] + fine*Z
        # and is its point nearest to X[t] - S[t]. So all frames at once, no loop over t.
        run = np.cumsum(motion.reshape(len(g), n - 1, 3), axis=1).reshape(len(g), -1)
        lattice = prev[:, None, :].repeat(n - 1, axis=1).reshape(len(g), -1)
        cur = run + lattice + fine * np.rint((X[g, 3:] - run - lattice) / fine).astype(np.int64)
        xh[g, 3:] = cur
        full = np.concatenate([prev, cur], axis=1)
        dxh[g] = full[:, 3:] - full[:, :-3]
        k[g, 3:] = (dxh[g] - motion) // fine
    return k, xh.reshape(V, n, 3).transpose(1, 0, 2)


def _unique_edges(topology: Topology) -> np.ndarray:
    """``Topology.edges()`` (unique sorted rows) through int64 keys: one 1-D sort instead of
    a row-wise unique, 30x faster at 677k vertices."""
    e = topology.cell_edges()
    e = e[e[:, 0] != e[:, 1]]
    n = max(int(topology.n_vertices), 1)
    key = _sorted_unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D integer array by one sort (numpy's hash-based unique is slower here)."""
    a = np.sort(a)
    return a[np.r_[True, a[1:] != a[:-1]]] if a.size else a


_CACHE: dict[str, Traversal] = {}


def traversal_for(topology: Topology) -> Traversal:
    """The traversal of a topology (cached per topology hash for the process)."""
    key = topology.hash()
    trav = _CACHE.get(key)
    if trav is None:
        if topology.kind is CellKind.TETRA:
            c = topology.cells
            tri = np.concatenate([c[:, [0, 1, 2]], c[:, [0, 1, 3]], c[:, [0, 2, 3]], c[:, [1, 2, 3]]])
        else:
            tri = topology.triangles()
        trav = build_traversal(topology.n_vertices, _unique_edges(topology), tri)
        if len(_CACHE) >= 8:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = trav
    return trav
