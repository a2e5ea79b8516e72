"""Topology-only graph down/up-sampling hierarchy (Zhou et al. 2020, appendix A.1/A.2).

The autoencoder's vcConv/vcTransConv layers need, per level, which vertices survive a stride-``s``
down-sampling and fixed-width neighbour tables for the down and up (transpose) convolutions. All of
that depends on connectivity only, so it is computed once per topology here, with numpy/scipy
(no torch: the tables are stored in the model bundle and used by the torch-free runner too).

Terminology: the *k-ring* of a vertex is the set of vertices within ``k`` hops, itself included.

See ``docs/graph_sampling.md`` for the algorithm and the reasons behind its choices.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

__all__ = [
    "Hierarchy",
    "SamplingLevel",
    "adjacency_from_edges",
    "build_hierarchy",
    "cap_table",
    "k_ring",
    "latent_regions",
    "link_components",
    "restrict_to_regions",
    "seam_reach",
    "sample_vertices",
    "suggest_levels",
]

#: Cap on the number of levels when the depth is chosen from ``target_latent``.
MAX_LEVELS = 12

_PREFIX = "sampling."


# --------------------------------------------------------------------------- data types
@dataclass
class SamplingLevel:
    """One stride-``s`` down-sampling step and its dual up-sampling step.

    Attributes:
        n_in: vertices of this level's input (fine) graph.
        n_out: vertices of the output (coarse) graph.
        selected: int64 ``[n_out]``, ascending; output vertex ``i`` is input vertex ``selected[i]``.
        down_index: int64 ``[n_out, K]``; row ``i`` is the r-ring of ``selected[i]`` in the input
            graph, nearest first (column 0 is ``selected[i]`` itself), padded with 0.
        down_mask: bool ``[n_out, K]``, True exactly on the valid entries of ``down_index``.
        up_index: int64 ``[n_in, K']``; row ``j`` holds the coarse indices (``0..n_out-1``) of the
            selected vertices within r hops of fine vertex ``j``, nearest first, padded with 0.
        up_mask: bool ``[n_in, K']``, True exactly on the valid entries of ``up_index``.
        coarse_edges: int64 ``[E', 2]`` edges of the output graph (coarse indices, ``a < b``,
            rows sorted): selected vertices whose hop distance in the input graph is ``<= 2s-1``.
        fine_edges: int64 ``[E, 2]`` edges of the input graph (after component linking at level
            0), ``a < b``, rows sorted.
        stride: the stride ``s`` of this level.
        radius: the kernel radius ``r`` of this level.
        down_dist: int8 ``[n_out, K]`` hop distance of each ``down_index`` entry (0 on padding).
        up_dist: int8 ``[n_in, K']`` hop distance of each ``up_index`` entry (0 on padding).
    """

    n_in: int
    n_out: int
    selected: np.ndarray
    down_index: np.ndarray
    down_mask: np.ndarray
    up_index: np.ndarray
    up_mask: np.ndarray
    coarse_edges: np.ndarray
    fine_edges: np.ndarray
    stride: int = 2
    radius: int = 2
    down_dist: np.ndarray | None = field(default=None, repr=False)
    up_dist: np.ndarray | None = field(default=None, repr=False)

    _ARRAYS = (
        "selected", "down_index", "down_mask", "up_index", "up_mask",
        "coarse_edges", "fine_edges", "down_dist", "up_dist",
    )
    _SCALARS = ("n_in", "n_out", "stride", "radius")

    def __repr__(self) -> str:
        return (
            f"SamplingLevel(n_in={self.n_in}, n_out={self.n_out}, stride={self.stride}, "
            f"radius={self.radius}, K={self.down_index.shape[1]}, K'={self.up_index.shape[1]})"
        )


@dataclass
class Hierarchy:
    """A stack of :class:`SamplingLevel` from the mesh (level 0 input) to the latent graph.

    Attributes:
        levels: level ``l`` maps graph ``l`` (``levels[l].n_in`` vertices) to graph ``l+1``.
        latent_vertices: int64, original-mesh indices of the coarsest graph's vertices, in
            coarse-index order.
        seam_levels: ``None``, or the number of finest levels whose up tables were left as
            built when :func:`restrict_to_regions` kept the others inside latent regions.
    """

    levels: list[SamplingLevel]
    latent_vertices: np.ndarray
    seam_levels: int | None = None

    @property
    def n_levels(self) -> int:
        return len(self.levels)

    @property
    def vertex_counts(self) -> list[int]:
        """Vertex count of every graph, finest first (``n_levels + 1`` entries)."""
        if not self.levels:
            return [int(self.latent_vertices.size)]
        return [lv.n_in for lv in self.levels] + [self.levels[-1].n_out]

    def prefix(self, n_levels: int) -> Hierarchy:
        """The first ``n_levels`` levels as a hierarchy of their own.

        Identical to ``build_hierarchy(..., n_levels)`` with the same arguments (each level draws
        its start vertices from ``(seed, level)``), so a cascade built with ``target_latent`` can
        be cut at a depth picked from :attr:`vertex_counts` without rebuilding.
        """
        if not 0 <= n_levels <= len(self.levels):
            raise ValueError(f"n_levels must be in 0..{len(self.levels)}")
        if not self.levels:
            return Hierarchy(levels=[], latent_vertices=self.latent_vertices.copy())
        orig = np.arange(self.levels[0].n_in, dtype=np.int64)
        for lv in self.levels[:n_levels]:
            orig = orig[lv.selected]
        return Hierarchy(levels=list(self.levels[:n_levels]), latent_vertices=orig)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat ``{name: array}`` dict (keys start with ``"sampling."``) for a model bundle/npz."""
        out: dict[str, np.ndarray] = {
            _PREFIX + "n_levels": np.asarray(len(self.levels), np.int64),
            _PREFIX + "latent_vertices": np.asarray(self.latent_vertices, np.int64),
        }
        if self.seam_levels is not None:
            out[_PREFIX + "seam_levels"] = np.asarray(self.seam_levels, np.int64)
        for i, lv in enumerate(self.levels):
            p = f"{_PREFIX}level{i}."
            for name in SamplingLevel._SCALARS:
                out[p + name] = np.asarray(getattr(lv, name), np.int64)
            for name in SamplingLevel._ARRAYS:
                a = getattr(lv, name)
                if a is not None:
                    out[p + name] = np.asarray(a)
        return out

    @classmethod
    def from_arrays(cls, d: Mapping[str, np.ndarray]) -> Hierarchy:
        """Inverse of :meth:`to_arrays`; other keys in ``d`` (e.g. network weights) are ignored."""
        n = int(np.asarray(d[_PREFIX + "n_levels"]))
        levels = []
        for i in range(n):
            p = f"{_PREFIX}level{i}."
            kw: dict = {name: int(np.asarray(d[p + name])) for name in SamplingLevel._SCALARS}
            for name in SamplingLevel._ARRAYS:
                kw[name] = np.asarray(d[p + name]) if (p + name) in d else None
            levels.append(SamplingLevel(**kw))
        seam = int(np.asarray(d[_PREFIX + "seam_levels"])) if _PREFIX + "seam_levels" in d else None
        return cls(levels=levels, latent_vertices=np.asarray(d[_PREFIX + "latent_vertices"],
                                                             np.int64), seam_levels=seam)


# --------------------------------------------------------------------------- graph helpers
def _clean_edges(n_vertices: int, edges: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``a < b`` without self-loops, rows sorted."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if e.size and (e.min() < 0 or e.max() >= n_vertices):
        raise ValueError(f"edge index out of range 0..{n_vertices - 1}")
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    if not e.size:
        return np.zeros((0, 2), np.int64)
    # A scalar key per edge, sorted then deduplicated: np.unique(axis=0) (structured rows) and
    # numpy 2's hash-based np.unique were both several times slower at 150k vertices.
    key = np.sort(e[:, 0] * np.int64(n_vertices) + e[:, 1])
    key = key[np.concatenate([[True], key[1:] != key[:-1]])]
    return np.stack([key // n_vertices, key % n_vertices], axis=1)


def adjacency_from_edges(n_vertices: int, edges: np.ndarray) -> sp.csr_matrix:
    """Symmetric 0/1 CSR adjacency (int32 data, no diagonal) from undirected edges ``[E, 2]``."""
    e = _clean_edges(n_vertices, edges)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    a = sp.csr_matrix((np.ones(rows.size, np.int32), (rows, cols)), shape=(n_vertices, n_vertices))
    a.sum_duplicates()
    a.data[:] = 1
    return a


def _rings(adjacency: sp.spmatrix, k: int) -> list[sp.csr_matrix]:
    """``[ring_0, ..., ring_k]``: CSR 0/1 matrices, ``ring_j[a, b] = 1`` iff ``hops(a, b) <= j``.

    Built by repeated sparse products with ``I + A``; the data are reset to 1 after each product so
    path counts never accumulate (int32 cannot overflow, and memory is just the ring structure).
    """
    n = adjacency.shape[0]
    if adjacency.shape != (n, n):
        raise ValueError(f"adjacency must be square, got {adjacency.shape}")
    # Symmetrised and binarised: a one-directional or weighted entry is still an undirected edge;
    # the diagonal is irrelevant because I is added anyway.
    a = abs(sp.csr_matrix(adjacency)).astype(np.int32)
    eye = sp.identity(n, dtype=np.int32, format="csr")
    step = (a + a.T + eye).tocsr()
    step.eliminate_zeros()
    step.data[:] = 1
    rings = [eye]
    cur = eye
    for j in range(1, k + 1):
        cur = step if j == 1 else (cur @ step).tocsr()
        cur.data[:] = 1
        cur.sort_indices()
        rings.append(cur)
    return rings


def k_ring(adjacency_csr: sp.spmatrix, k: int) -> sp.csr_matrix:
    """k-ring reachability: CSR 0/1 (int32) matrix, entry ``[a, b]`` set iff ``hops(a, b) <= k``.

    The diagonal is always set (a vertex is in its own 0-ring). Any nonzero entry of
    ``adjacency_csr`` (either direction) is an undirected edge; the input is not modified.
    """
    if k < 0:
        raise ValueError("k must be >= 0")
    return _rings(adjacency_csr, k)[-1]


def latent_regions(n_vertices: int, edges: np.ndarray, sources: Sequence[int] | np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodesic (hop-count) Voronoi regions of ``sources`` on a graph.

    Returns ``owner`` int64 ``[V]`` (the index into ``sources`` of the nearest source; ties go
    to the lower index; ``-1`` where no source is reachable), ``hops`` float32
    ``[len(sources), V]``: the hop distance from each vertex to the nearest vertex of each
    region (0 inside the region, ``inf`` where unreachable), and ``radius`` float64
    ``[len(sources)]``: the hop distance from each source to the farthest vertex it owns. Used
    to tell "inside" from "outside" a latent vertex's region when training localized codes.
    """
    src = np.asarray(sources, np.int64).reshape(-1)
    if src.size == 0:
        raise ValueError("latent_regions needs at least one source vertex")
    adj = adjacency_from_edges(n_vertices, edges)
    dist = dijkstra(adj, unweighted=True, indices=src)  # [L, V]
    owner = np.argmin(dist, axis=0).astype(np.int64)
    owner[~np.isfinite(dist.min(axis=0))] = -1
    hops = np.full((src.size, n_vertices), np.inf, np.float32)
    radius = np.zeros(src.size)
    for k in range(src.size):
        members = np.nonzero(owner == k)[0]
        if members.size:
            hops[k] = dijkstra(adj, unweighted=True, indices=members, min_only=True)
            radius[k] = dist[k, members].max()
    return owner, hops, radius


def seam_reach(hierarchy: Hierarchy, free_levels: int) -> int:
    """Mesh hops a latent row's influence can spread beyond its region through the
    ``free_levels`` finest (unrestricted) up blocks: ``sum_k r_k (2 s_k - 1)^k``, since an edge of
    graph ``k`` spans at most ``(2s-1)^k`` mesh hops (bound for uniform strides)."""
    reach, span = 0, 1
    for lv in hierarchy.levels[:free_levels]:
        reach += lv.radius * span
        span *= 2 * lv.stride - 1
    return int(reach)


def restrict_to_regions(hierarchy: Hierarchy, owner: np.ndarray, free_levels: int) -> Hierarchy:
    """A copy of ``hierarchy`` whose up (transpose-convolution) tables stay inside regions.

    ``owner [V]`` assigns every original-mesh vertex a region (e.g. :func:`latent_regions` of
    the latent vertices). At every level ``k >= free_levels`` a fine vertex keeps only the
    coarse neighbours of its own region; one that has none within the kernel radius gets the
    nearest coarse vertex of its region instead (so no row is empty). Levels below
    ``free_levels`` (the finest ones) are unchanged. A decoder built on the result cannot carry
    a latent row's influence across a region border before its ``free_levels`` finest blocks,
    so a latent row moves its region plus a seam of at most ``sum_k r_k * s_k**k`` hops
    (``k < free_levels``), which is what makes per-region editing of the latent code local.
    The down tables (encoder) are unchanged.
    """
    owner = np.asarray(owner, np.int64)
    levels = list(hierarchy.levels)
    if not levels:
        return Hierarchy(levels=[], latent_vertices=hierarchy.latent_vertices.copy())
    if owner.shape != (levels[0].n_in,):
        raise ValueError(f"owner must have {levels[0].n_in} entries, got {owner.shape}")
    orig = np.arange(levels[0].n_in, dtype=np.int64)
    for k, lv in enumerate(levels):
        fine_owner = owner[orig]
        orig = orig[lv.selected]
        if k < free_levels:
            continue
        coarse_owner = fine_owner[lv.selected]
        up_dist = lv.up_dist if lv.up_dist is not None else np.zeros_like(lv.up_index, np.int8)
        keep = lv.up_mask & (coarse_owner[lv.up_index] == fine_owner[:, None])
        missing = np.nonzero(~keep.any(axis=1))[0]
        nearest = []  # (fine rows, coarse index, hops): rows that read their region's nearest
        if missing.size:
            adj = adjacency_from_edges(lv.n_in, lv.fine_edges)
            coarse_of = np.full(lv.n_in, -1, np.int64)
            coarse_of[lv.selected] = np.arange(lv.n_out)
            for region in np.unique(fine_owner[missing]):
                rows_r = missing[fine_owner[missing] == region]
                sources = lv.selected[coarse_owner == region]
                ok = np.zeros(rows_r.size, bool)
                if sources.size:
                    d, _, src = dijkstra(adj, unweighted=True, indices=sources, min_only=True,
                                         return_predecessors=True)
                    ok = src[rows_r] >= 0
                    r = rows_r[ok]
                    nearest.append((r, coarse_of[src[r]], np.minimum(d[r], 127).astype(np.int64)))
                # No coarse vertex in the region, or none reachable: keep the full row.
                keep[rows_r[~ok]] = lv.up_mask[rows_r[~ok]]
        rows, pos = np.nonzero(keep)
        parts = [(rows, lv.up_index[rows, pos], up_dist[rows, pos].astype(np.int64)), *nearest]
        r_all, c_all, d_all = (np.concatenate(x) for x in zip(*parts, strict=True))
        index, mask, dtab = _padded(r_all, c_all, d_all, lv.n_in)
        levels[k] = dataclasses.replace(lv, up_index=index, up_mask=mask, up_dist=dtab)
    return Hierarchy(levels=levels, latent_vertices=hierarchy.latent_vertices.copy(),
                     seam_levels=int(free_levels))


# --------------------------------------------------------------------------- components
def link_components(
    n_vertices: int, edges: np.ndarray, positions: np.ndarray | None = None
) -> np.ndarray:
    """Return ``edges`` plus linking edges so that the graph is connected.

    Each round links every connected component to its nearest other component (closest vertex
    pair, by KD-tree on ``positions``), then merges; this is Boruvka's algorithm on the component
    graph, so the added edges form a Euclidean minimum spanning tree between components and at
    most ``log2(C)`` rounds are needed. One edge per component per round as in the paper's tree
    experiment, repeated because nearest-neighbour links alone can leave several clusters.
    Without ``positions`` the components are chained through their lowest-index vertices.

    Returns int64 ``[E + C - 1, 2]`` unique edges ``a < b``, rows sorted.
    """
    e = _clean_edges(n_vertices, edges)
    if n_vertices <= 1:
        return e
    adj = adjacency_from_edges(n_vertices, e)
    n_comp, labels = connected_components(adj, directed=False)
    if n_comp == 1:
        return e
    if positions is None:
        # Lowest vertex of each component (labels are numbered in order of first appearance).
        first = np.full(n_comp, n_vertices, np.int64)
        np.minimum.at(first, labels, np.arange(n_vertices))
        extra = np.stack([first[:-1], first[1:]], axis=1)
        return _clean_edges(n_vertices, np.concatenate([e, extra]))

    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim == 3:  # a [T, V, 3] sequence: link by the first frame
        pos = pos[0]
    if pos.shape[0] != n_vertices:
        raise ValueError(f"positions has {pos.shape[0]} rows, expected {n_vertices}")
    from scipy.spatial import cKDTree

    tree = cKDTree(pos)
    # The k nearest neighbours of every point, queried once: for a point with a foreign
    # (other-component) vertex among them, the first such one is its exact nearest foreign vertex.
    k = min(9, n_vertices)
    dist, nbr = tree.query(pos, k=k)
    dist = dist.reshape(n_vertices, k)
    nbr = nbr.reshape(n_vertices, k).astype(np.int64)
    rows = np.arange(n_vertices)
    added: list[np.ndarray] = []
    comp = labels.astype(np.int64)
    n_c = n_comp
    while n_c > 1:
        foreign = comp[nbr] != comp[:, None]
        has = foreign.any(axis=1)
        col = np.argmax(foreign, axis=1)
        cand_d = dist[rows, col][has]
        cand_a, cand_b = rows[has], nbr[rows, col][has]
        # Every component also gets a (possibly loose) candidate from its lowest vertex to the
        # nearest other component's lowest vertex, so the exact search below always has a finite
        # bound, even for a dense component none of whose points sees a foreign neighbour.
        rep = np.full(n_c, n_vertices, np.int64)
        np.minimum.at(rep, comp, rows)
        rd, rj = cKDTree(pos[rep]).query(pos[rep], k=2)
        other = np.where(rj[:, 0] != np.arange(n_c), rj[:, 0], rj[:, 1])
        rd = np.where(rj[:, 0] != np.arange(n_c), rd[:, 0], rd[:, 1])
        cand_d = np.concatenate([cand_d, rd])
        cand_a = np.concatenate([cand_a, rep])
        cand_b = np.concatenate([cand_b, rep[other]])
        best = _best_per_group(comp[cand_a], cand_d, cand_a, cand_b, n_c)
        # A point with no foreign vertex among its k neighbours may still hide a closer link than
        # its component's best candidate if its k-th neighbour is nearer than that candidate:
        # only those components get an exact search. Foreign points farther than the best from
        # the component's bounding sphere cannot improve it and are skipped; the rest query a
        # KD-tree of the component with the best as upper bound.
        doubt = ~has & (dist[:, -1] < best[0][comp])
        for c in np.unique(comp[doubt]).tolist():
            inside = np.nonzero(comp == c)[0]
            bound = best[0][c]
            centre = pos[inside].mean(axis=0)
            reach = np.sqrt(((pos[inside] - centre) ** 2).sum(axis=1).max()) + bound
            near = np.asarray(tree.query_ball_point(centre, reach * (1 + 1e-9) + 1e-12),
                              np.int64)
            outside = near[comp[near] != c]
            if not outside.size:
                continue
            dd, ii = cKDTree(pos[inside]).query(pos[outside], k=1, distance_upper_bound=bound)
            ok = np.isfinite(dd)
            if ok.any():
                d_all = np.concatenate([[bound], dd[ok]])
                a_all = np.concatenate([[best[1][c]], inside[ii[ok]]])
                b_all = np.concatenate([[best[2][c]], outside[ok]])
                sub = _best_per_group(np.zeros(d_all.size, np.int64), d_all, a_all, b_all, 1)
                best[0][c], best[1][c], best[2][c] = sub[0][0], sub[1][0], sub[2][0]
        # Kruskal over this round's candidates (one per component, in a total order) keeps the
        # links a forest even when equal distances make two components pick different pairs.
        order = np.lexsort((best[2], best[1], best[0]))
        parent = list(range(n_c))
        chosen = []
        for c in order.tolist():
            a, b = int(best[1][c]), int(best[2][c])
            ra, rb = _root(parent, int(comp[a])), _root(parent, int(comp[b]))
            if ra != rb:
                parent[ra] = rb
                chosen.append((a, b))
        links = np.asarray(chosen, np.int64).reshape(-1, 2)
        added.append(links)
        cg = sp.csr_matrix((np.ones(len(links)), (comp[links[:, 0]], comp[links[:, 1]])),
                           shape=(n_c, n_c))
        n_c, merged = connected_components(cg, directed=False)
        comp = merged[comp].astype(np.int64)
    return _clean_edges(n_vertices, np.concatenate([e, *added]))


def _root(parent: list[int], x: int) -> int:
    """Union-find root with path halving."""
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


def _best_per_group(group: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray, n_groups: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group, the candidate pair minimising ``(d, min(a, b), max(a, b))``.

    The undirected pair key makes the order total and the same from both ends of a link, which is
    what keeps Boruvka from closing cycles on ties. Groups without candidates get ``d = inf``.
    """
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((hi, lo, d, group))
    g = group[order]
    first = order[np.concatenate([[True], g[1:] != g[:-1]])] if g.size else order
    best_d = np.full(n_groups, np.inf)
    best_a = np.zeros(n_groups, np.int64)
    best_b = np.zeros(n_groups, np.int64)
    best_d[group[first]] = d[first]
    best_a[group[first]] = a[first]
    best_b[group[first]] = b[first]
    return best_d, best_a, best_b


# --------------------------------------------------------------------------- selection
def _select(
    ring_lo: sp.csr_matrix,
    ring_s: sp.csr_matrix,
    labels: np.ndarray,
    n_comp: int,
    keep: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """The appendix's queue-driven greedy selection. Returns a bool mask of selected vertices.

    ``ring_lo`` is the (s-1)-ring, ``ring_s`` the s-ring. A vertex is *marked* once it is selected
    or within s-1 hops of a selected vertex, so "unmarked" already means "no selected vertex
    within s-1 rings" and the appendix's second test needs no separate check.
    """
    n = ring_s.shape[0]
    marked = np.zeros(n, bool)
    chosen = np.zeros(n, bool)
    lo_ptr, lo_idx = ring_lo.indptr, ring_lo.indices
    s_ptr, s_idx = ring_s.indptr, ring_s.indices

    def run(queue: deque) -> None:
        # Plain Python over the queue: each popped vertex costs a few numpy calls on its s-ring
        # (tens of entries); 0.2 s for all 6 levels of a 169k-vertex mesh (docs/graph_sampling.md).
        while queue:
            v = queue.popleft()
            cand = s_idx[s_ptr[v]:s_ptr[v + 1]]
            cand = cand[~marked[cand]]
            for u in cand.tolist():
                if marked[u]:  # removed by a vertex selected earlier in this loop
                    continue
                chosen[u] = True
                marked[lo_idx[lo_ptr[u]:lo_ptr[u + 1]]] = True
                queue.append(u)

    # User-named vertices first: all of them selected even when closer than s to each other.
    if keep.size:
        chosen[keep] = True
        for u in keep.tolist():
            marked[lo_idx[lo_ptr[u]:lo_ptr[u + 1]]] = True
        run(deque(keep.tolist()))

    # One random start per component (vectorised pick: component-sorted order + random offset).
    order = np.argsort(labels, kind="stable")
    sizes = np.bincount(labels, minlength=n_comp)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    starts = order[offsets + np.floor(rng.random(n_comp) * sizes).astype(np.int64)]
    # Isolated vertices are their own component and trivially selected; doing them in bulk keeps
    # the Python loop below proportional to the number of real components.
    single = starts[(sizes == 1) & ~marked[starts]]
    chosen[single] = True
    marked[single] = True
    for v in starts[sizes > 1].tolist():
        if marked[v]:  # component already covered (it contains a keep vertex)
            continue
        chosen[v] = True
        marked[lo_idx[lo_ptr[v]:lo_ptr[v + 1]]] = True
        run(deque([v]))
    return chosen


def _as_keep(keep: Sequence[int] | np.ndarray | None, n: int) -> np.ndarray:
    if keep is None:
        return np.zeros(0, np.int64)
    k = np.asarray(keep, dtype=np.int64).reshape(-1)
    if k.size and (k.min() < 0 or k.max() >= n):
        raise ValueError(f"keep index out of range 0..{n - 1}")
    return np.unique(k)


def sample_vertices(
    adjacency: sp.spmatrix,
    stride: int,
    keep: Sequence[int] | np.ndarray | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Select a stride-``s`` vertex subset (appendix A.1); int64 indices, ascending.

    Guarantees: every vertex is within ``s-1`` hops of a selected vertex; selected vertices are
    pairwise ``>= s`` hops apart, except among ``keep`` vertices (always selected, even when they
    are closer than ``s`` to each other); ``s == 1`` selects every vertex. Each connected component
    is sampled from a start vertex drawn with ``seed`` (deterministic for a given seed; the same
    draw as level 0 of :func:`build_hierarchy`, so on the same graph the results agree).
    """
    n = adjacency.shape[0]
    rings = _rings(adjacency, max(int(stride), 1))
    rng = np.random.default_rng([seed, 0])
    return _sample_with_rings(rings, int(stride), _as_keep(keep, n), rng)


def _sample_with_rings(
    rings: list[sp.csr_matrix], stride: int, keep: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    if stride < 1:
        raise ValueError("stride must be >= 1")
    n = rings[0].shape[0]
    if stride == 1:
        return np.arange(n, dtype=np.int64)
    n_comp, labels = connected_components(rings[1], directed=False)
    chosen = _select(rings[stride - 1], rings[stride], labels, n_comp, keep, rng)
    return np.nonzero(chosen)[0].astype(np.int64)


# --------------------------------------------------------------------------- tables
def _padded(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray, n_rows: int):
    """Rows of (col, dist) pairs -> padded ``index``/``mask``/``dist`` tables.

    Entries are ordered by (row, dist, col): nearest first, so column 0 of a down row is the
    vertex itself, and ties in a fixed index order.
    """
    n_cols = int(cols.max()) + 1 if cols.size else 1
    # One int64 key instead of lexsort over three arrays (about 3x faster at 150k vertices).
    key = (rows * (int(dist.max(initial=0)) + 1) + dist) * n_cols + cols
    order = np.argsort(key)
    rows, cols, dist = rows[order], cols[order], dist[order]
    counts = np.bincount(rows, minlength=n_rows)
    width = int(counts.max()) if counts.size else 0
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(rows.size) - np.repeat(starts, counts)
    index = np.zeros((n_rows, width), np.int64)
    mask = np.zeros((n_rows, width), bool)
    dtab = np.zeros((n_rows, width), np.int8)
    index[rows, pos] = cols
    mask[rows, pos] = True
    dtab[rows, pos] = dist
    return index, mask, dtab


def _ring_table(rings: list[sp.csr_matrix], radius: int, sub: np.ndarray, n_rows: int,
                transpose: bool):
    """Table over the rows (or, with ``transpose``, the columns) ``sub`` of the r-ring.

    The hop distance falls out of the nested rings: an entry inside ring_r at distance ``d`` is
    stored in ring_d..ring_r, so summing the sliced rings gives ``r + 1 - d``.
    """
    acc = None
    for j in range(radius + 1):
        part = rings[j][sub]
        acc = part if acc is None else acc + part
    acc = acc.tocoo()
    dist = (radius + 1 - acc.data).astype(np.int8)
    if transpose:
        return _padded(acc.col.astype(np.int64), acc.row.astype(np.int64), dist, n_rows)
    return _padded(acc.row.astype(np.int64), acc.col.astype(np.int64), dist, n_rows)


def _coarse_edges(rings: list[sp.csr_matrix], stride: int, selected: np.ndarray) -> np.ndarray:
    """Pairs of selected vertices within ``2s-1`` hops, as coarse indices ``a < b``.

    ``hops(a, b) <= 2s-1`` iff some ``w`` has ``hops(a, w) <= s`` and ``hops(w, b) <= s-1``, so the
    product of the row-sliced s-ring with the (symmetric) column-sliced (s-1)-ring gives the
    relation without ever forming the full (2s-1)-ring of the fine graph.
    """
    left = rings[stride][selected]
    right = rings[stride - 1][selected].T.tocsr()
    m = (left @ right).tocoo()
    upper = m.row < m.col
    return _clean_edges(selected.size, np.stack([m.row[upper], m.col[upper]], axis=1))


def _check_per_level(value: int | Sequence[int], n_levels: int, name: str) -> None:
    if isinstance(value, (int, np.integer)):
        return
    n = len(list(value))
    if n != n_levels:
        raise ValueError(f"{name} has {n} entries but n_levels is {n_levels}")


def _level_param(value: int | Sequence[int], level: int) -> int:
    if isinstance(value, (int, np.integer)):
        return int(value)
    vals = list(value)
    if not vals:
        raise ValueError("empty stride/radius sequence")
    return int(vals[level] if level < len(vals) else vals[-1])


# --------------------------------------------------------------------------- neighbour cap
#: Relative distance difference under which two neighbours count as tied (regular grids).
TIE_TOLERANCE = 1e-5
CAP_ORDERS = ("distance", "hops", "index")


def cap_table(index: np.ndarray, mask: np.ndarray, cap: int | None,
              centers: np.ndarray | None = None, points: np.ndarray | None = None,
              order: str = "distance", hops: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Keep at most ``cap`` valid entries of each row of a neighbour table.

    ``order="distance"`` (needs ``centers [N_rows, 3]``, the position of each row's vertex, and
    ``points [N_cols, 3]``, the positions the table indexes, e.g. the template): the ``cap``
    entries nearest in Euclidean distance. Among neighbours tied at the cut (equal distance
    within :data:`TIE_TOLERANCE`, as on a regular grid), each pick is the one that keeps the
    kept offsets' sum smallest, so every side of the ring is represented; a centrally symmetric
    neighbourhood stays symmetric whenever the cap allows it.

    ``order="hops"`` (also needs ``hops``, the table's hop distances, e.g.
    ``SamplingLevel.down_dist``): nearer rings first, and within the ring that the cap cuts,
    the nearest in distance with the same balanced tie-break.

    ``order="index"``: the first ``cap`` entries in table order (hops, then vertex index; the
    pre-2026-12-15 behaviour, one-sided on regular grids). Also used when no positions are
    given.

    Returns ``(index [N_rows, min(K, cap)], mask)`` with valid entries left-packed, nearest
    first. ``cap=None`` returns the table unchanged.
    """
    index = np.asarray(index, np.int64)
    mask = np.asarray(mask, bool)
    if order not in CAP_ORDERS:
        raise ValueError(f"unknown neighbour order {order!r}; expected one of {CAP_ORDERS}")
    if cap is None or index.shape[1] <= cap:
        return index, mask
    if cap < 1:
        raise ValueError("cap must be >= 1")
    if order == "index" or centers is None or points is None:
        return index[:, :cap], mask[:, :cap]
    pts = np.asarray(points, np.float64)
    off = pts[index] - np.asarray(centers, np.float64)[:, None, :]
    geo = np.where(mask, np.linalg.norm(off, axis=2), np.inf)
    dist = geo
    if order == "hops":
        if hops is None:
            raise ValueError("order 'hops' needs the table's hop distances")
        # Rank by ring first: each ring starts past the largest distance of the table.
        span = 2.0 * float(np.max(np.where(mask, geo, 0.0), initial=0.0)) + 1.0
        dist = geo + np.asarray(hops, np.float64) * span
    # Stable sort by distance: ties keep table order, which the tie-break below replaces.
    srt = np.argsort(dist, axis=1, kind="stable")
    dsort = np.take_along_axis(dist, srt, 1)
    keep = srt[:, :cap].copy()
    nxt = dsort[:, cap]
    finite = np.isfinite(nxt)  # rows with more valid entries than the cap
    cut = np.where(finite, dsort[:, cap - 1], 0.0)
    geo_cut = np.take_along_axis(geo, srt[:, cap - 1:cap], 1)[:, 0]
    tol = TIE_TOLERANCE * np.maximum(np.where(finite, geo_cut, 0.0), 1e-30)
    tied = finite & (np.where(finite, nxt, 0.0) - cut <= tol)
    for r in np.nonzero(tied)[0]:
        d = dist[r]
        sure = np.nonzero(d < cut[r] - tol[r])[0]
        sure = sure[np.argsort(d[sure], kind="stable")]
        group = list(np.nonzero(np.abs(d - cut[r]) <= tol[r])[0])
        total = off[r, sure].sum(0)
        picked = []
        while len(sure) + len(picked) < cap:
            # Smallest resulting imbalance; exact ties fall back to table order.
            cost = [np.linalg.norm(total + off[r, j]) for j in group]
            best = int(np.argmin(np.round(np.asarray(cost) / max(geo_cut[r], 1e-30), 9)))
            j = group.pop(best)
            picked.append(j)
            total = total + off[r, j]
        keep[r] = np.concatenate([sure, np.asarray(picked, np.int64)])
    new_index = np.take_along_axis(index, keep, 1)
    new_mask = np.take_along_axis(mask, keep, 1)
    return np.where(new_mask, new_index, 0), new_mask


# --------------------------------------------------------------------------- hierarchy
def _cascade(
    n_vertices: int,
    edges: np.ndarray,
    n_levels: int | None,
    stride: int | Sequence[int],
    radius: int | Sequence[int] | None,
    keep: Sequence[int] | np.ndarray | None,
    connect_components: bool,
    positions: np.ndarray | None,
    seed: int,
    target_latent: int | None,
) -> tuple[list[SamplingLevel], np.ndarray]:
    """Shared driver of :func:`build_hierarchy` (tables) and :func:`suggest_levels` (no tables)."""
    if n_vertices < 1:
        raise ValueError("n_vertices must be >= 1")
    with_tables = radius is not None
    if n_levels is None or n_levels == 0:
        if target_latent is not None:
            n_levels = None  # chosen on the fly; sequences repeat their last entry
        elif not isinstance(stride, (int, np.integer)):
            n_levels = len(list(stride))
        else:
            n_levels = 0
    if n_levels is not None and n_levels < 0:
        raise ValueError("n_levels must be >= 0")
    if n_levels is not None:
        _check_per_level(stride, n_levels, "stride")
        if with_tables:
            _check_per_level(radius, n_levels, "radius")

    e = _clean_edges(n_vertices, edges)
    if connect_components:
        e = link_components(n_vertices, e, positions)
    keep_l = _as_keep(keep, n_vertices)
    orig = np.arange(n_vertices, dtype=np.int64)
    n = n_vertices
    levels: list[SamplingLevel] = []
    level = 0
    while True:
        if n_levels is not None and level >= n_levels:
            break
        if n_levels is None and (n <= target_latent or level >= MAX_LEVELS):
            break
        s = _level_param(stride, level)
        r = _level_param(radius, level) if with_tables else 0
        if s < 1:
            raise ValueError("stride must be >= 1")
        if with_tables and r < s - 1:
            # Otherwise some fine vertices would have no coarse vertex in their up-sampling row.
            raise ValueError(f"radius ({r}) must be >= stride - 1 ({s - 1})")
        adj = adjacency_from_edges(n, e)
        rings = _rings(adj, max(s, r))
        rng = np.random.default_rng([seed, level])
        selected = _sample_with_rings(rings, s, keep_l, rng)
        coarse = _coarse_edges(rings, s, selected)
        n_out = int(selected.size)
        if with_tables:
            down = _ring_table(rings, r, selected, n_out, transpose=False)
            up = _ring_table(rings, r, selected, n, transpose=True)
        else:
            empty = (np.zeros((0, 0), np.int64), np.zeros((0, 0), bool), np.zeros((0, 0), np.int8))
            down = up = empty
        levels.append(SamplingLevel(
            n_in=n, n_out=n_out, selected=selected,
            down_index=down[0], down_mask=down[1], up_index=up[0], up_mask=up[1],
            coarse_edges=coarse, fine_edges=e, stride=s, radius=r,
            down_dist=down[2], up_dist=up[2],
        ))
        # Carry the user-named vertices to the next level's numbering.
        inv = np.full(n, -1, np.int64)
        inv[selected] = np.arange(n_out)
        keep_l = inv[keep_l]
        orig = orig[selected]
        if n_levels is None and n_out == n:  # stride 1 or nothing left to merge: no progress
            break
        e, n = coarse, n_out
        level += 1
    return levels, orig


def build_hierarchy(
    n_vertices: int,
    edges: np.ndarray,
    n_levels: int | None,
    stride: int | Sequence[int] = 2,
    radius: int | Sequence[int] = 2,
    keep: Sequence[int] | None = None,
    connect_components: bool = True,
    positions: np.ndarray | None = None,
    seed: int = 0,
    target_latent: int | None = None,
) -> Hierarchy:
    """Build the down/up-sampling hierarchy of a mesh graph.

    Args:
        n_vertices: vertex count of the mesh (unreferenced vertices become isolated components).
        edges: int ``[E, 2]`` undirected edges (e.g. ``Topology.edges()``); duplicates, either
            orientation and self-loops are accepted.
        n_levels: number of down-sampling levels. ``None``/``0`` with ``target_latent`` set: add
            levels until the coarsest graph has ``<= target_latent`` vertices (at most
            :data:`MAX_LEVELS`, stopping early when a level no longer shrinks the graph);
            ``None``/``0`` with a ``stride`` sequence: one level per entry; otherwise 0 levels.
        stride: ``s`` per level (int, or one per level; in ``target_latent`` mode the last entry
            repeats). ``s = 1`` keeps every vertex (a same-resolution convolution).
        radius: kernel radius ``r`` per level (same conventions); must be ``>= s - 1``.
        keep: original-mesh vertex indices selected at every level, so they are latent vertices.
        connect_components: link components to their nearest neighbours first (see
            :func:`link_components`), so the latent graph is not forced to keep one vertex per
            component.
        positions: ``[V, 3]`` (or ``[T, V, 3]``, first frame used) rest positions for linking.
        seed: start-vertex seed; the result is deterministic for a seed.
        target_latent: see ``n_levels``.

    Returns:
        A :class:`Hierarchy`; ``levels[l].n_out == levels[l+1].n_in``.
    """
    levels, orig = _cascade(n_vertices, edges, n_levels, stride, radius, keep,
                            connect_components, positions, seed, target_latent)
    return Hierarchy(levels=levels, latent_vertices=orig)


def suggest_levels(
    n_vertices: int,
    edges: np.ndarray,
    target_latent: int,
    stride: int | Sequence[int] = 2,
    keep: Sequence[int] | None = None,
    connect_components: bool = True,
    positions: np.ndarray | None = None,
    seed: int = 0,
) -> int:
    """Smallest level count whose coarsest graph has ``<= target_latent`` vertices.

    Runs the same selection as :func:`build_hierarchy` (same seed, same result) without building
    the neighbour tables. Capped at :data:`MAX_LEVELS`; if the graph stops shrinking first (too
    many components with ``connect_components=False``, or ``stride=1``) the depth reached is
    returned and the target is not met.
    """
    levels, _ = _cascade(n_vertices, edges, None, stride, None, keep, connect_components,
                         positions, seed, int(target_latent))
    return len(levels)
