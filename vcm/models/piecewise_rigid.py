"""A start with latent values of its own (issue 18.3): piecewise-rigid regions plus a PCA.

Each latent region gets 6 latent values, the rotation (as a rotation vector) and the shift that
best map the template's region onto the frame (Kabsch); every vertex follows a blend of the
region maps, with weights that fall off with the hop distance from each region; what is left
after undoing the blended map (the *unskinned* offsets) goes through a PCA with the remaining
latent values. At the same total number of latent values as the PCA start it extrapolates
articulated motion far better — a new pose is mostly new rotations of parts — and is worse
where the motion is not articulated (docs/ablation.md, "latent values of its own": samba
-32 %, chicken-crossing -31 % unseen error, dance and elastic-cow worse).

Numpy only and not yet part of a bundle (`vcm train` ships the PCA start): this is the
reference implementation the study in ``benchmarks/bench_ablation.py --study`` measures. All
positions here are *aligned* frames (after :class:`~vcm.models.normalisation.Normalisation`'s
rigid alignment, before its offset scaling), ``[T, V, 3]`` float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vcm.models.normalisation import matrix_from_rotvec, rotvec_from_matrix
from vcm.models.regions import latent_regions

__all__ = ["PiecewiseRigid", "region_maps", "region_weights"]


def region_weights(n_vertices: int, edges: np.ndarray, sources: Sequence[int] | np.ndarray,
                   width: float) -> tuple[np.ndarray, np.ndarray]:
    """``(owner [V] int64, weights [R, V] float64)``: the hop-distance Voronoi regions of
    ``sources`` (:func:`~vcm.models.regions.latent_regions`; unreachable vertices join region
    0) and blend weights ``exp(-hops / (width * mean region radius))`` normalised per vertex
    (1 for the owner at ``width -> 0``)."""
    if width <= 0:
        raise ValueError(f"width must be > 0, got {width}")
    owner, hops, radius = latent_regions(n_vertices, edges, sources)
    owner = np.where(owner < 0, 0, owner)
    h = np.where(np.isfinite(hops), hops, np.inf).astype(np.float64)
    w = np.exp(-h / (width * max(float(radius.mean()), 1.0)))
    cols = np.arange(n_vertices)
    w[owner, cols] = np.maximum(w[owner, cols], 1e-12)  # every vertex follows at least its owner
    return owner, w / w.sum(axis=0, keepdims=True)


def region_maps(aligned: np.ndarray, template: np.ndarray, owner: np.ndarray, n_regions: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and region the rigid map of the template's region onto the frame, in row
    vectors (``frame ~ template @ rot + shift`` on the region): ``rot [T, R, 3, 3]``,
    ``shift [T, R, 3]``. A region without vertices gets the identity."""
    a = np.asarray(aligned, np.float64)
    t = len(a)
    rot = np.repeat(np.eye(3)[None, None], t, 0).repeat(n_regions, 1)
    shift = np.zeros((t, n_regions, 3))
    for r in range(n_regions):
        sel = owner == r
        if not sel.any():
            continue
        tc = template[sel].mean(0)
        q = a[:, sel]
        qc = q.mean(1)
        u, _, vt = np.linalg.svd(np.einsum("vi,tvj->tij", template[sel] - tc, q - qc[:, None]))
        u[:, :, 2] *= np.sign(np.linalg.det(u @ vt))[:, None]  # no reflections
        rot[:, r] = u @ vt
        shift[:, r] = qc - tc @ rot[:, r]
    return rot, shift


@dataclass
class PiecewiseRigid:
    """Blended region maps (6 values per region) + a PCA of the unskinned offsets.

    Codes are ``[T, 6 R + components]``: per region its rotation vector and shift, then the PCA
    coefficients."""

    template: np.ndarray  # [V, 3]
    owner: np.ndarray     # [V] region of each vertex
    weights: np.ndarray   # [R, V], columns sum to 1
    mean: np.ndarray      # [3 V] of the unskinned offsets
    basis: np.ndarray     # [components, 3 V], orthonormal rows

    @property
    def n_regions(self) -> int:
        return int(self.weights.shape[0])

    @property
    def code_size(self) -> int:
        return 6 * self.n_regions + int(self.basis.shape[0])

    @classmethod
    def fit(cls, aligned: np.ndarray, template: np.ndarray, owner: np.ndarray, weights: np.ndarray,
            components: int) -> PiecewiseRigid:
        """Fit on training frames ``aligned [T, V, 3]``: the PCA of their unskinned offsets."""
        template = np.asarray(template, np.float64)
        empty = cls(template, owner, weights, np.zeros(template.size), np.zeros((0, template.size)))
        u = empty._unskin(np.asarray(aligned, np.float64)).reshape(len(aligned), -1)
        mean = u.mean(axis=0)
        basis = np.linalg.svd(u - mean, full_matrices=False)[2][:max(int(components), 0)]
        return cls(template, owner, weights, mean, basis)

    def _blend(self, rot: np.ndarray, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.einsum("rv,trij->tvij", self.weights, rot),
                np.einsum("rv,tri->tvi", self.weights, shift))

    def _unskin(self, aligned: np.ndarray) -> np.ndarray:
        mat, tau = self._blend(*region_maps(aligned, self.template, self.owner, self.n_regions))
        return np.einsum("tvi,tvij->tvj", aligned - tau, np.linalg.inv(mat)) - self.template

    def encode(self, aligned: np.ndarray) -> np.ndarray:
        """Aligned frames ``[T, V, 3]`` -> codes ``[T, code_size]``."""
        a = np.asarray(aligned, np.float64)
        t, r = len(a), self.n_regions
        rot, shift = region_maps(a, self.template, self.owner, r)
        mat, tau = self._blend(rot, shift)
        u = (np.einsum("tvi,tvij->tvj", a - tau, np.linalg.inv(mat)) - self.template).reshape(t, -1)
        # rotvec_from_matrix reads column-vector matrices: ours act on row vectors (transposed).
        rv = rotvec_from_matrix(np.swapaxes(rot, 2, 3).reshape(-1, 3, 3)).reshape(t, r, 3)
        maps = np.concatenate([rv, shift], axis=2).reshape(t, 6 * r)
        return np.concatenate([maps, (u - self.mean) @ self.basis.T], axis=1)

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """Codes ``[T, code_size]`` -> aligned frames ``[T, V, 3]``."""
        c = np.asarray(codes, np.float64)
        if c.ndim != 2 or c.shape[1] != self.code_size:
            raise ValueError(f"codes must be [T, {self.code_size}], got {c.shape}")
        t, r = len(c), self.n_regions
        maps = c[:, :6 * r].reshape(t, r, 6)
        rot = np.swapaxes(matrix_from_rotvec(maps[:, :, :3].reshape(-1, 3)).reshape(t, r, 3, 3), 2, 3)
        mat, tau = self._blend(rot, maps[:, :, 3:])
        u = (c[:, 6 * r:] @ self.basis + self.mean).reshape(t, -1, 3)
        return np.einsum("tvi,tvij->tvj", self.template + u, mat) + tau
