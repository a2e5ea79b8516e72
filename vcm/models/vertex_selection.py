"""Stride-``s`` vertex selection (Zhou et al. 2020, appendix A.1): the queue-driven greedy
choice of the vertices that survive one down-sampling level."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from vcm.models.graphs import hop_rings

__all__ = ["as_keep", "sample_vertices", "sample_with_rings"]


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


def as_keep(keep: Sequence[int] | np.ndarray | None, n: int) -> np.ndarray:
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
    rings = hop_rings(adjacency, max(int(stride), 1))
    rng = np.random.default_rng([seed, 0])
    return sample_with_rings(rings, int(stride), as_keep(keep, n), rng)


def sample_with_rings(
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
