"""A start with latent values of its own (issue 18.3): piecewise-rigid regions plus a PCA.

Each latent region gets 6 latent values, the rotation (as a rotation vector) and the shift that
best map the template's region onto the frame (Kabsch); every vertex follows a blend of the
region maps, with weights that fall off with the hop distance from each region; what is left
after undoing the blended map (the *unskinned* offsets) goes through a PCA with the remaining
latent values. At the same total number of latent values as the PCA start it extrapolates
articulated motion far better — a new pose is mostly new rotations of parts — and is worse
where the motion is not articulated (docs/ablation.md, "latent values of its own": samba
-32 %, chicken-crossing -31 % unseen error, dance and elastic-cow worse).

Numpy only: this is the reference implementation the study in ``benchmarks/bench_ablation.py
--study`` measures; the shipped kind is :class:`vcm.models.prigid_bundle.PiecewiseRigidBundle`
(the same maps, written for bit-exact decoding), chosen by :func:`choose_start`. All
positions here are *aligned* frames (after :class:`~vcm.models.normalisation.Normalisation`'s
rigid alignment, before its offset scaling), ``[T, V, 3]`` float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vcm.formats.topology import Topology
from vcm.models.normalisation import Normalisation, matrix_from_rotvec, rotvec_from_matrix
from vcm.models.regions import latent_regions

__all__ = ["PiecewiseRigid", "StartChoice", "blend_decay", "choose_start", "region_maps", "region_weights"]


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


# ---------------------------------------------------------------------------- the choice
#: Region counts (of the first latent vertices; ``0``: all of them) and blend widths tried.
REGION_COUNTS = (3, 6, 0)
BLEND_WIDTHS = (0.1, 0.25)
#: Rolling-origin validation blocks (the trainer's block and the ones before it).
ORIGINS = 3
#: The piecewise-rigid start must beat the best linear start by this much (geometric mean of
#: the per-block error ratios), as the convolutional correction must (CORRECTION_MARGIN).
MARGIN = 0.05


@dataclass
class StartChoice:
    """What :func:`choose_start` measured and chose."""

    chosen: str                     # "linear" or "piecewise-rigid"
    regions: int                    # region count of the best piecewise candidate
    width: float                    # its blend width
    decay: float                    # its per-hop weight factor (what the bundle stores)
    components: int                 # its PCA components (total values minus 6 per region)
    log_ratio: float                # mean over blocks of log(piecewise / best linear error)
    block_errors: dict[str, list[float]]  # candidate -> error (data units) on each block
    val_errors: dict[str, float]    # the trainer's own block: best linear and the piecewise one
    max_log_ratio: float = 0.0      # the same for the max error (per vertex) on each block
    block_max: dict[str, list[float]] | None = None  # candidate -> max error on each block

    def to_dict(self) -> dict:
        """JSON-ready record (4 significant digits: the SVDs' last bits depend on BLAS)."""
        sig = lambda v: float(f"{v:.4g}")  # noqa: E731
        return {"chosen": self.chosen, "regions": self.regions, "blend_width": self.width,
                "components": self.components, "log_ratio": sig(self.log_ratio),
                "block_errors": {k: [sig(e) for e in v] for k, v in self.block_errors.items()},
                "val_errors": {k: sig(v) for k, v in self.val_errors.items()},
                "max_log_ratio": sig(self.max_log_ratio),
                "block_max": {k: [sig(e) for e in v] for k, v in (self.block_max or {}).items()}}


def blend_decay(n_vertices: int, edges: np.ndarray, sources: Sequence[int] | np.ndarray,
                width: float) -> float:
    """The per-hop weight factor ``exp(-1 / (width * mean region radius))`` of
    :func:`region_weights` (what a piecewise-rigid bundle stores instead of the weights)."""
    _, _, radius = latent_regions(n_vertices, edges, sources)
    return float(np.exp(-1.0 / (width * max(float(radius.mean()), 1.0))))


def _errors(rec: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """``(mean, max)`` of the per-vertex error."""
    d = np.linalg.norm(np.asarray(rec, np.float64) - gt, axis=-1)
    return float(d.mean()), float(d.max())


def _linear_errors(p: np.ndarray, fit: np.ndarray, test: np.ndarray, values: int
                   ) -> dict[str, tuple[float, float]]:
    """``(mean, max)`` errors on ``test`` of the two linear starts at ``values`` latent values:
    the PCA of rigidly aligned frames (``values - 6`` components; the global row carried
    exactly, as the latent carries it) and the PCA of raw coordinates (``values`` components)."""
    out = {}
    for scheme, comps in (("rigid", values - 6), ("none", values)):
        norm = Normalisation.fit(p[fit], scheme)
        x, g = norm.forward(p, 9)
        flat = x.reshape(len(x), -1).astype(np.float64)
        mu = flat[fit].mean(0)
        basis = principal_rows(flat[fit] - mu, comps)[0]
        rec = ((flat[test] - mu) @ basis.T) @ basis + mu
        out[scheme] = _errors(norm.inverse(rec.reshape(len(test), -1, 3).astype(np.float32),
                                               g[test] if norm.has_global_row else None), p[test])
    return out


def choose_start(positions: np.ndarray, topology: Topology, sources: Sequence[int] | np.ndarray,
                 train_idx: np.ndarray, val_idx: np.ndarray, values: int,
                 max_rule: bool = False) -> StartChoice:
    """The piecewise-rigid start or the linear one, at ``values`` latent values per frame.

    Each candidate (region counts :data:`REGION_COUNTS` of the first ``sources``, blend widths
    :data:`BLEND_WIDTHS`) is fitted on the frames before each of :data:`ORIGINS` contiguous
    blocks as long as the validation block (the trainer's block ``val_idx`` and the blocks just
    before it) and measured on the block: how it extrapolates forward in time, as on a user's
    next frames. With ``max_rule``, candidates whose max error (per vertex) is worse than the
    linear starts' (the lower of raw and aligned PCA's, per block) by the mean log ratio over
    the blocks, or on the trainer's own block, are refused (off by default: measured, it
    refused the softbody and the cloth, whose shipped max was lower than the start's, and kept
    samba, whose shipped max is higher: docs/ablation.md). Of the others (all without it),
    the best by the mean log ratio of its mean error to the best linear start's (raw or
    aligned PCA, whichever is lower on that block) is chosen if that ratio is below ``1 - MARGIN`` and
    it is not worse on the trainer's own block. One block alone
    misjudged the FEM softbody (a tie on its last block, 23 % better unseen); cross-validation
    over every block of the first 80 % broke the cloth (its first block, the fall, dominated):
    forward origins with error ratios avoid both (docs/ablation.md)."""
    p = np.asarray(positions, np.float64)
    src = np.asarray(sources, np.int64).reshape(-1)
    seen = np.concatenate([np.asarray(train_idx), np.asarray(val_idx)])
    b = len(val_idx)
    blocks = []
    last = np.arange(len(seen) - b, len(seen))
    if b and len(seen) == seen.max() + 1 and np.array_equal(np.sort(val_idx), last):
        for j in range(ORIGINS):
            end = len(seen) - j * b
            if end - b >= max(8, 2 * b):
                blocks.append((np.arange(end - b), np.arange(end - b, end)))
    cands = []
    for m in REGION_COUNTS:
        m = len(src) if m == 0 else m
        if m <= len(src) and 6 * m < values and all(c[0] != m for c in cands):
            cands += [(m, w) for w in BLEND_WIDTHS]
    if not blocks or not cands:
        return StartChoice("linear", 0, 0.0, 0.5, values, 0.0, {}, {})
    errs: dict[str, list[float]] = {"linear": []}
    maxes: dict[str, list[float]] = {"linear": []}
    for fit, test in blocks:
        le = _linear_errors(p, fit, test, values)
        errs["linear"].append(min(e[0] for e in le.values()))
        # The max to stay under is the lower of the two linear starts' ("never worse than PCA").
        maxes["linear"].append(min(e[1] for e in le.values()))
    edges = topology.edges()
    decays = {}
    for m, w in cands:
        decays[(m, w)] = blend_decay(topology.n_vertices, edges, src[:m], w)
        key = f"{m}x{w}"
        errs[key], maxes[key] = [], []
        for fit, test in blocks:
            model = _fit_bundle(p[fit], topology, src[:m], decays[(m, w)], values - 6 * m)
            mean, worst = _errors(model.decode(model.encode(p[test])), p[test])
            errs[key].append(mean)
            maxes[key].append(worst)
    lin, lin_max = np.asarray(errs["linear"]), np.asarray(maxes["linear"])

    def ratio(table: dict[str, list[float]], ref: np.ndarray, c: tuple[int, float]) -> float:
        return float(np.mean(np.log(np.asarray(table[f"{c[0]}x{c[1]}"]) / ref)))

    score = {c: ratio(errs, lin, c) for c in cands}
    max_score = {c: ratio(maxes, lin_max, c) for c in cands}
    # With max_rule a lower mean bought with a higher max is refused: the candidate's max may
    # not exceed the linear starts', over the blocks (mean log ratio) nor on the trainer's own
    # block. The max is always recorded: the blocks' max did not predict samba's shipped one.
    fair = [c for c in cands if not max_rule
            or (max_score[c] <= 0 and maxes[f"{c[0]}x{c[1]}"][0] <= lin_max[0])]
    pool = fair or cands
    best = min(pool, key=lambda c: (float(f"{score[c]:.6g}"), cands.index(c)))
    key = f"{best[0]}x{best[1]}"
    val = {"linear": float(lin[0]), "piecewise-rigid": errs[key][0]}
    ok = bool(fair) and score[best] < np.log(1 - MARGIN) and val["piecewise-rigid"] <= val["linear"]
    return StartChoice("piecewise-rigid" if ok else "linear", best[0], best[1], decays[best],
                       values - 6 * best[0], score[best], errs, val, max_score[best], maxes)


def principal_rows(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`vcm.models.prigid_bundle.principal_rows` (imported late: that module imports
    this one's neighbours)."""
    from vcm.models.prigid_bundle import principal_rows as rows

    return rows(x, k)


def _fit_bundle(frames: np.ndarray, topology: Topology, sources: np.ndarray, decay: float, components: int):
    from vcm.models.prigid_bundle import PiecewiseRigidBundle

    return PiecewiseRigidBundle.fit(frames, topology, sources, decay, components)
