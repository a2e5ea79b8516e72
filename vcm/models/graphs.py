"""Graph utilities of the sampling hierarchy (numpy/scipy, no torch): edge clean-up,
adjacency, k-rings, component linking and padded neighbour tables.

Terminology: the *k-ring* of a vertex is the set of vertices within ``k`` hops, itself included.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = ["adjacency_from_edges", "clean_edges", "hop_rings", "k_ring", "link_components", "padded_table"]


def clean_edges(n_vertices: int, edges: np.ndarray) -> np.ndarray:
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
    e = clean_edges(n_vertices, edges)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    a = sp.csr_matrix((np.ones(rows.size, np.int32), (rows, cols)), shape=(n_vertices, n_vertices))
    a.sum_duplicates()
    a.data[:] = 1
    return a


def hop_rings(adjacency: sp.spmatrix, k: int) -> list[sp.csr_matrix]:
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
    return hop_rings(adjacency_csr, k)[-1]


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
    e = clean_edges(n_vertices, edges)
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
        return clean_edges(n_vertices, np.concatenate([e, extra]))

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
    return clean_edges(n_vertices, np.concatenate([e, *added]))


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


def padded_table(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray, n_rows: int):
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
