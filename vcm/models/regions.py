"""Latent regions: geodesic Voronoi regions of the latent vertices, and a hierarchy whose
decoder (up) tables stay inside them, so that one latent row moves one region (docs/localized.md)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy.sparse.csgraph import dijkstra

from vcm.models.graphs import adjacency_from_edges, padded_table
from vcm.models.hierarchy import Hierarchy

__all__ = ["latent_regions", "restrict_to_regions", "seam_reach"]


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
        index, mask, dtab = padded_table(r_all, c_all, d_all, lv.n_in)
        levels[k] = dataclasses.replace(lv, up_index=index, up_mask=mask, up_dist=dtab)
    return Hierarchy(levels=levels, latent_vertices=hierarchy.latent_vertices.copy(),
                     seam_levels=int(free_levels))
