"""The graph-sampling hierarchy's data: :class:`SamplingLevel` (one down/up step and its
neighbour tables) and :class:`Hierarchy` (the stack of levels), with their flat-array form for
model bundles. Built by :func:`vcm.models.graph_sampling.build_hierarchy`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Hierarchy", "SamplingLevel"]

_PREFIX = "sampling."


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
