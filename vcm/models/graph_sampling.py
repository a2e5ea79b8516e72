"""Topology-only graph down/up-sampling hierarchy (Zhou et al. 2020, appendix A.1/A.2).

The autoencoder's vcConv/vcTransConv layers need, per level, which vertices survive a stride-``s``
down-sampling and fixed-width neighbour tables for the down and up (transpose) convolutions. All of
that depends on connectivity only, so it is computed once per topology here, with numpy/scipy
(no torch: the tables are stored in the model bundle and used by the torch-free runner too).

Terminology: the *k-ring* of a vertex is the set of vertices within ``k`` hops, itself included.

See ``docs/graph_sampling.md`` for the algorithm and the reasons behind its choices.

The pieces live in their own modules and are re-exported here, so ``vcm.models.graph_sampling``
stays the one place to import from: :mod:`~vcm.models.hierarchy` (the data types),
:mod:`~vcm.models.graphs` (adjacency, rings, component linking), :mod:`~vcm.models.vertex_selection`,
:mod:`~vcm.models.regions` (latent regions) and :mod:`~vcm.models.neighbor_cap`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from vcm.models.graphs import (
    adjacency_from_edges,
    clean_edges,
    hop_rings,
    k_ring,
    link_components,
    padded_table,
)
from vcm.models.hierarchy import Hierarchy, SamplingLevel
from vcm.models.neighbor_cap import CAP_ORDERS, TIE_TOLERANCE, cap_table
from vcm.models.regions import latent_regions, restrict_to_regions, seam_reach
from vcm.models.vertex_selection import as_keep, sample_vertices, sample_with_rings

__all__ = [
    "CAP_ORDERS",
    "TIE_TOLERANCE",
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


# --------------------------------------------------------------------------- tables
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
        return padded_table(acc.col.astype(np.int64), acc.row.astype(np.int64), dist, n_rows)
    return padded_table(acc.row.astype(np.int64), acc.col.astype(np.int64), dist, n_rows)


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
    return clean_edges(selected.size, np.stack([m.row[upper], m.col[upper]], axis=1))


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

    e = clean_edges(n_vertices, edges)
    if connect_components:
        e = link_components(n_vertices, e, positions)
    keep_l = as_keep(keep, n_vertices)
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
        rings = hop_rings(adj, max(s, r))
        rng = np.random.default_rng([seed, level])
        selected = sample_with_rings(rings, s, keep_l, rng)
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
