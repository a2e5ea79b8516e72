"""The piecewise-rigid model as a ``.vcmm`` kind (issue 18.3): per-region rotations and shifts
as latent values of its own, a PCA of what they leave, decoded in numpy.

Each frame's code is ``6 R + K`` latent values: per region a rotation (modified Rodrigues
parameters, 3 values) and the shift of the region's centroid (3 values), then ``K`` PCA
coefficients of the *unskinned* offsets (what is left after undoing the blended region maps).
A vertex follows the blend ``sum_r w[r, v] ((x_v - c_r) R_r + c_r + s_r)`` of the region maps
applied to ``x = template + mean + sum_k z_k basis_k``. The blend weights are rebuilt from the
topology the bundle holds (hop distances to the regions' source vertices, ``decay ** hops``,
normalised per vertex), so they cost no bytes.

Decoding uses only IEEE-exact elementwise operations in a fixed order (rational rotation
matrices from the Rodrigues parameters, powers by repeated multiplication, no BLAS, no
transcendental function): its float32 output is the same on every machine, like
:class:`~vcm.models.pca_bundle.PCABundle`'s. Byte layout: docs/format-bundle.md §4 (container
format version 2; readers of version 1 refuse these bundles, as they should).
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from typing import Any

import numpy as np

from vcm.errors import StreamError, VcmError
from vcm.formats.topology import CellKind, Topology
from vcm.models.container import (
    BASIS_MESH,
    FLAG_PACKED,
    MAX_META_BYTES,
    MeshOrder,
    pack_basis,
    pack_cells,
    pack_grid,
    pack_ints,
    pack_sections,
    unpack_basis,
    unpack_cells,
    unpack_grid,
    unpack_ints,
)
from vcm.models.normalisation import matrix_from_rotvec
from vcm.models.self_contained import SelfContainedModel

KIND = "piecewise-rigid"
#: The container format version these bundles are written with (docs/format-bundle.md §4).
CONTAINER_VERSION = 2
#: ``meta.format_version`` of a bundle whose sections are packed (docs/format-bundle.md §5; the
#: container is still version 2, with flag ``FLAG_PACKED``); 2: the zlib sections of §4.
PACKED_FORMAT_VERSION = 3
#: Sections every piecewise-rigid bundle has (``sizes`` too for polygon meshes).
REQUIRED = ("meta", "template", "mean", "regions", "basis", "cells")
#: Coarser basis roundings (step factors) ``compact`` weighs when a decoder budget cuts components.
COARSER_ROUNDINGS = (1, 2, 4, 8, 16, 32, 64)
#: Caps a reader checks before allocating anything from a count.
MAX_REGIONS = 256
MAX_COMPONENTS = 1024
#: The writer's basis rounding: row ``k``'s step is ``BASIS_STEP * error / (sqrt(K) * rms_k)``.
BASIS_STEP = 0.04
_QMAX = 32767
#: Vertex-frames handled at once (bounds the float64 temporaries, the largest ``[chunk, V, 3, 3]``:
#: ~150 MB; 210 frames of samba, 3 of the 677k-vertex elephant).
_CHUNK_VERTEX_FRAMES = 1 << 21


#: Gauss-Newton steps the encoder takes on each frame's whole code after the per-region Kabsch
#: maps (0: the Kabsch maps and the projection alone, the encoder before 2026-12-25).
REFINE_STEPS = 1
#: Vertices (an even stride through the mesh) whose residuals form the normal equations of a
#: step: bounds its cost on large meshes; every vertex judges whether the step is taken.
_REFINE_VERTICES = 16384
#: Smallest distance a vertex is weighted by in a step, as a share of the frame's mean distance.
_REFINE_FLOOR = 0.05
#: Levenberg damping of a step, as a share of the mean diagonal of the normal matrix.
_REFINE_DAMPING = 1e-6


def _chunk(n_vertices: int) -> int:
    return max(1, _CHUNK_VERTEX_FRAMES // max(int(n_vertices), 1))
#: ``meta`` keys a reader keeps (informative; the others it ignores).
_KEPT_META = ("frames_fitted", "training", "linear_components_kept")
#: zlib's largest inflation ratio (about 1032:1), with room to spare.
_ZLIB_MAX_RATIO = 1040


# ---------------------------------------------------------------------------- geometry
def mrp_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Modified Rodrigues parameters ``[N, 3]`` (axis * tan(angle / 4)) of column-vector
    rotation matrices ``[N, 3, 3]`` (through the quaternion, its scalar part kept >= 0, so
    ``|sigma| <= 1``)."""
    r = np.asarray(rot, np.float64)
    tr = np.trace(r, axis1=1, axis2=2)
    # Shepperd's method: take the largest of the four squared quaternion parts for stability.
    cand = np.stack([1 + tr, 1 + 2 * r[:, 0, 0] - tr, 1 + 2 * r[:, 1, 1] - tr,
                     1 + 2 * r[:, 2, 2] - tr], 1)
    k = np.argmax(cand, 1)
    q = np.empty((len(r), 4))
    for i in range(4):
        m = k == i
        if not m.any():
            continue
        a = r[m]
        s = 2 * np.sqrt(np.maximum(cand[m, i], 1e-300))
        if i == 0:
            q[m] = np.stack([s / 4, (a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                             (a[:, 1, 0] - a[:, 0, 1]) / s], 1)
        elif i == 1:
            q[m] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, s / 4, (a[:, 0, 1] + a[:, 1, 0]) / s,
                             (a[:, 0, 2] + a[:, 2, 0]) / s], 1)
        elif i == 2:
            q[m] = np.stack([(a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 0, 1] + a[:, 1, 0]) / s, s / 4,
                             (a[:, 1, 2] + a[:, 2, 1]) / s], 1)
        else:
            q[m] = np.stack([(a[:, 1, 0] - a[:, 0, 1]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                             (a[:, 1, 2] + a[:, 2, 1]) / s, s / 4], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q[:, 1:] / (1 + q[:, :1])


def matrix_from_mrp(sigma: np.ndarray) -> np.ndarray:
    """Column-vector rotation matrices ``[N, 3, 3]`` of modified Rodrigues parameters ``[N, 3]``:
    ``I + (8 S^2 + 4 (1 - |s|^2) S) / (1 + |s|^2)^2`` with ``S = [s]x``, written out term by term
    (elementwise float64 operations only, so every machine computes the same bits)."""
    s = np.asarray(sigma, np.float64)
    x, y, z = s[:, 0], s[:, 1], s[:, 2]
    n2 = x * x + y * y + z * z
    a = 4 * (1 - n2)
    d = (1 + n2) * (1 + n2)
    out = np.empty((len(s), 3, 3))
    # S^2 = s s^T - |s|^2 I
    out[:, 0, 0] = 1 + (8 * (x * x - n2)) / d
    out[:, 1, 1] = 1 + (8 * (y * y - n2)) / d
    out[:, 2, 2] = 1 + (8 * (z * z - n2)) / d
    out[:, 0, 1] = (8 * (x * y) - a * z) / d
    out[:, 1, 0] = (8 * (x * y) + a * z) / d
    out[:, 0, 2] = (8 * (x * z) + a * y) / d
    out[:, 2, 0] = (8 * (x * z) - a * y) / d
    out[:, 1, 2] = (8 * (y * z) - a * x) / d
    out[:, 2, 1] = (8 * (y * z) + a * x) / d
    return out


def blend_weights(topology: Topology, sources: np.ndarray, decay: float) -> tuple[np.ndarray, np.ndarray]:
    """``(owner [V], weights [R, V] float64)``: hop-distance regions of ``sources`` and the
    weights ``decay ** hops`` (the owner at least 1e-12, unreachable regions 0) normalised per
    vertex. Powers come from a table built by repeated multiplication and the per-vertex sum
    runs region by region: the same bits on every machine."""
    from vcm.models.regions import latent_regions

    if not 0 < decay < 1:
        raise ValueError(f"decay must be in (0, 1), got {decay}")
    owner, hops, _ = latent_regions(topology.n_vertices, topology.edges(), sources)
    owner = np.where(owner < 0, 0, owner)
    finite = np.isfinite(hops)
    h = np.where(finite, hops, 0).astype(np.int64)
    table = np.empty(int(h.max()) + 1 if h.size else 1)
    table[0] = 1.0
    for i in range(1, len(table)):
        table[i] = table[i - 1] * decay
    w = np.where(finite, table[h], 0.0)
    cols = np.arange(topology.n_vertices)
    w[owner, cols] = np.maximum(w[owner, cols], 1e-12)
    total = np.zeros(topology.n_vertices)
    for r in range(len(w)):
        total += w[r]
    return owner, w / total


def principal_rows(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``k`` right singular vectors ``[k, D]`` and singular values of centred rows
    ``x [T, D]``, through the ``T x T`` Gram matrix (T << D here: ~20x faster than the SVD on
    samba); rows of near-zero singular value are dropped."""
    g = x @ x.T
    val, vec = np.linalg.eigh(g)
    order = np.argsort(val)[::-1][:max(int(k), 0)]
    val = np.maximum(val[order], 0.0)
    keep = val > max(float(val[0]) if len(val) else 0.0, 1e-300) * 1e-20
    sv = np.sqrt(val[keep])
    return (vec[:, order[keep]].T @ x) / sv[:, None], sv


def _kabsch_rows(template: np.ndarray, frames: np.ndarray, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-vector rotations ``[T, 3, 3]`` and frame centroids ``[T, 3]`` of the best rigid map
    of ``template[sel]`` (centred on its centroid) onto ``frames[:, sel]``."""
    tc = template[sel].mean(0)
    q = frames[:, sel]
    qc = q.mean(1)
    u, _, vt = np.linalg.svd(np.einsum("vi,tvj->tij", template[sel] - tc, q - qc[:, None]))
    u[:, :, 2] *= np.sign(np.linalg.det(u @ vt))[:, None]  # no reflections
    return u @ vt, qc


# ---------------------------------------------------------------------------- the model
class PiecewiseRigidBundle(SelfContainedModel):
    """A piecewise-rigid model for one topology (``vcm train`` writes it where validation
    prefers it to the linear start; see :func:`vcm.models.piecewise_rigid.choose_start`).

    Latents are ``[T, 1, 6 R + K]`` float32, each value scaled by ``scales`` so that one unit
    moves the mesh by about as much as one unit of a PCA coefficient (the codec quantises every
    latent value with one step)."""

    kind = KIND

    def __init__(self, topology: Topology, template: np.ndarray, sources: np.ndarray, decay: float,
                 centres: np.ndarray, scales: np.ndarray, mean_q: np.ndarray, mean_step: float,
                 basis_q: np.ndarray, steps: np.ndarray, metadata: dict[str, Any] | None = None,
                 path: str | None = None, template_step: float | None = None) -> None:
        self.topology = topology
        self.template = np.ascontiguousarray(template, np.float32)
        #: The grid the template lies on (float32 of ``q * template_step``, ``q`` int32), which
        #: the packed layout stores (docs/format-bundle.md §5); None: an unrounded template, a
        #: bundle of the zlib layout (§4), written back in that layout (same bytes, same hash).
        self.template_step = None if template_step is None else float(template_step)
        self.sources = np.ascontiguousarray(sources, np.int64)
        self.decay = float(decay)
        self.centres = np.ascontiguousarray(centres, np.float64)
        self.scales = np.ascontiguousarray(scales, np.float64)
        self._mean_q = np.ascontiguousarray(mean_q, np.int32)
        self.mean_step = float(mean_step)
        self._basis_q = np.ascontiguousarray(basis_q, np.int16)
        self.steps = np.ascontiguousarray(steps, np.float32)
        self.metadata = metadata or {}
        self.path = path
        self.mean = self._mean_q.astype(np.float64) * self.mean_step
        self.basis = self._basis_q.astype(np.float64) * self.steps[:, None].astype(np.float64)
        self.owner, self.weights = blend_weights(topology, self.sources, self.decay)
        self._proj: np.ndarray | None = None
        #: RMS of each PCA coefficient on the frames fitted (set by ``fit``; what compact weighs).
        self._rms: np.ndarray | None = None
        self._bytes: bytes | None = None

    # ------------------------------------------------------------------ fit
    @classmethod
    def fit(cls, positions: np.ndarray, topology: Topology, sources: np.ndarray, decay: float,
            components: int, *, template: np.ndarray | None = None, error: float | None = None,
            metadata: dict[str, Any] | None = None) -> PiecewiseRigidBundle:
        """Fit on ``positions [T, V, 3]``: region maps of every frame onto ``template`` (default
        the frames' generalised-Procrustes mean), then the ``components``-component PCA of the
        unskinned offsets (capped by ``T - 1``). ``error`` (data units; default 1 % of the RMS
        unskinned offset) sets the basis rounding step (:data:`BASIS_STEP`)."""
        from vcm.models.normalisation import Normalisation

        p = np.asarray(positions, np.float64)
        if template is None:
            template = Normalisation.fit(p, "rigid").template
        # The template goes on a grid before anything is fitted to it: the mean and the basis
        # are then fitted to the rounded template, so rounding it adds no error, and the
        # packed layout stores it as small integer differences (docs/format-bundle.md §5).
        template_step = _template_grid(np.asarray(template, np.float64), error, components)
        tmpl = _on_grid(np.asarray(template, np.float64), template_step).astype(np.float64)
        src = np.asarray(sources, np.int64)
        owner, w = blend_weights(topology, src, decay)
        r = len(src)
        centres = np.stack([tmpl[owner == i].mean(0) if (owner == i).any() else tmpl.mean(0)
                            for i in range(r)])
        # Rotation values are in MRP units (about angle / 4): one unit turns the region's
        # vertices by ~4 radians about its centre; shifts move every vertex by their weight.
        w2 = w * w
        arm = np.array([np.sqrt((2 / 3) * (w2[i] * ((tmpl - centres[i]) ** 2).sum(1)).sum()) * 4
                        for i in range(r)])
        shift = np.sqrt(w2.sum(1))
        scales6 = np.concatenate([np.repeat(arm[:, None], 3, 1), np.repeat(shift[:, None], 3, 1)], 1)
        probe = cls._bare(topology, tmpl, src, decay, centres, owner, w)
        step = _chunk(p.shape[1])
        u = np.concatenate([probe._unskin(p[i:i + step]) for i in range(0, len(p), step)]).reshape(len(p), -1)
        mean = u.mean(0)
        k = max(0, min(int(components), len(p) - 1, MAX_COMPONENTS))
        basis, sv = principal_rows(u - mean, k)
        k = len(sv)  # rows of near-zero singular value were dropped (a low-rank motion)
        rms = sv / np.sqrt(len(p))
        e = float(error) if error is not None else 0.01 * float(np.sqrt(np.mean((u - mean) ** 2)) + 1e-30)
        e = max(e, 1e-12)
        kk = max(k, 1)
        # The mean's rounding adds 1/K of the basis rows' rounding noise (each row adds
        # (BASIS_STEP e)^2 / (12 K) per value): negligible, and 1/sqrt(V) as many bits as a grid
        # 1/sqrt(V) finer (what it was before 2026-12-25, session 9: 79 KB on samba, now ~25).
        mean_step = BASIS_STEP * e / np.sqrt(kk)
        mean_step = max(mean_step, float(np.abs(mean).max()) / (2**31 - 2) if mean.size else 0.0, 1e-30)
        mean_q = np.rint(mean / mean_step).astype(np.int32)
        steps = np.empty(k, np.float32)
        q = np.empty((k, basis.shape[1]), np.int16)
        for j in range(k):
            s = BASIS_STEP * e / (np.sqrt(kk) * max(rms[j], 1e-30))
            s = max(s, float(np.abs(basis[j]).max()) / _QMAX)
            steps[j] = np.float32(s)
            while np.abs(np.rint(basis[j] / float(steps[j]))).max() > _QMAX:
                steps[j] = np.float32(float(steps[j]) * (1 + 2**-20))
            q[j] = np.rint(basis[j] / float(steps[j])).astype(np.int16)
        scales = np.concatenate([scales6.reshape(-1), np.ones(k)])
        scales = np.where(scales > 0, scales, 1.0)
        meta = {"frames_fitted": int(len(p)), **(metadata or {})}
        if isinstance(meta.get("training"), dict):  # what compact() cuts by (4 digits: BLAS)
            meta["training"] = {**meta["training"], "latent_rms": [float(f"{x:.4g}") for x in rms]}
        out = cls(topology, tmpl, src, decay, centres, scales, mean_q, float(mean_step), q, steps, meta,
                  template_step=template_step)
        out._rms = rms
        return out

    @classmethod
    def _bare(cls, topology, template, sources, decay, centres, owner, weights) -> PiecewiseRigidBundle:
        """A model with no PCA part (fit's first pass: to unskin the training frames)."""
        out = cls.__new__(cls)
        out.topology, out.template = topology, np.asarray(template, np.float32)
        out.sources, out.decay, out.centres = np.asarray(sources, np.int64), float(decay), centres
        out.owner, out.weights = owner, weights
        out.mean = np.zeros(template.size)
        out.basis = np.zeros((0, template.size))
        return out

    # ------------------------------------------------------------------ io
    def to_bytes(self) -> bytes:
        """The bundle (container format version 2, docs/format-bundle.md §4)."""
        if self._bytes is None:
            t = self.topology
            packed = self.template_step is not None
            meta = {
                "format": "vcmm", "format_version": PACKED_FORMAT_VERSION if packed else CONTAINER_VERSION,
                "kind": KIND,
                "topology": {"kind": t.kind.value, "n_vertices": t.n_vertices, "n_cells": t.n_cells,
                             "hash": t.hash()},
                "latent": {"regions": self.n_regions, "components": self.k, "L": 1,
                           "channels": self.code_size},
                **{k: v for k, v in self.metadata.items() if k not in ("format", "kind", "topology",
                                                                       "latent", "format_version")},
            }
            regions = struct.pack("<IId", self.n_regions, self.code_size, self.decay)
            regions += self.sources.astype("<u4").tobytes() + self.centres.astype("<f8").tobytes()
            regions += self.scales.astype("<f8").tobytes()
            if packed:
                self._bytes = pack_sections({"meta": json.dumps(meta, sort_keys=True).encode(),
                                             **self._packed_sections(regions)},
                                            FLAG_PACKED, version=CONTAINER_VERSION)
                return self._bytes
            mean = struct.pack("<Id", self._mean_q.size, self.mean_step)
            mean += zlib.compress(self._mean_q.astype("<i4").tobytes(), 9)
            basis = struct.pack("<II", self.k, 3 * t.n_vertices) + self.steps.astype("<f4").tobytes()
            basis += zlib.compress(self._basis_q.astype("<i2").tobytes(), 9)
            sections = {"meta": json.dumps(meta, sort_keys=True).encode(),
                        "template": zlib.compress(self.template.astype("<f4").tobytes(), 9),
                        "mean": mean, "regions": regions, "basis": basis,
                        "cells": zlib.compress(t.cells.astype("<i4").tobytes(), 9)}
            if t.sizes is not None:
                sections["sizes"] = zlib.compress(t.sizes.astype("<i4").tobytes(), 9)
            self._bytes = pack_sections(sections, version=CONTAINER_VERSION)
        return self._bytes

    def _packed_sections(self, regions: bytes) -> dict[str, bytes]:
        """The sections of the packed layout (docs/format-bundle.md §5) but ``meta``."""
        t = self.topology
        step = float(self.template_step)
        grid = np.rint(self.template.astype(np.float64) / step).astype(np.int64)
        if not np.array_equal((grid * step).astype(np.float32), self.template):
            raise ValueError("the template is not on its grid")
        per_cell = _CORNERS.get(t.kind)
        out = {"template": struct.pack("<d", step) + pack_grid(grid),
               "mean": struct.pack("<Id", self._mean_q.size, self.mean_step)
               + pack_grid(self._mean_q.reshape(-1, 3)),
               "regions": regions,
               "basis": struct.pack("<II", self.k, 3 * t.n_vertices) + self.steps.astype("<f4").tobytes()
               + pack_basis(self._basis_q, MeshOrder(t.cells, per_cell, t.n_vertices, t.sizes)),
               "cells": pack_cells(t.cells, per_cell)}
        if t.sizes is not None:
            out["sizes"] = pack_ints(t.sizes, 4)
        return out

    def leading(self, k: int) -> PiecewiseRigidBundle:
        """The model of the region maps and this one's first ``k`` PCA components (rows are
        rounded one by one, so the kept rows are unchanged)."""
        k = max(0, min(int(k), self.k))
        if k == self.k:
            return self
        meta = {**self.metadata, "linear_components_kept": k}
        return PiecewiseRigidBundle(self.topology, self.template, self.sources, self.decay, self.centres,
                                    self.scales[:6 * self.n_regions + k], self._mean_q, self.mean_step,
                                    self._basis_q[:k], self.steps[:k], meta, self.path, self.template_step)

    def compact(self, bits: int = 8, basis_step: float | None = None,
                max_decoder_bytes: int | None = None, components: int | None = None
                ) -> PiecewiseRigidBundle:
        """What ``vcm train`` writes (the signature of ``ModelBundle.compact``): the basis is
        already rounded by row energy at :meth:`fit`, so ``bits`` and ``basis_step`` change
        nothing; ``max_decoder_bytes`` keeps the most PCA components whose bundle fits (the
        region maps cost no bytes), ``components`` exactly that many."""
        del bits, basis_step  # the rounding was fixed at fit time
        if components is not None:
            return self.leading(components)
        if max_decoder_bytes is None or len(self.to_bytes()) <= max_decoder_bytes:
            return self
        rms = self._component_rms()
        if rms is None:
            return self._fit_leading(max_decoder_bytes)
        # Each bisection serialises the bundle about log2(K) times: the factor-1 one is done once,
        # in the loop (a NaN cost everywhere falls back to it below).
        best, best_cost = None, math.inf
        # Fewer bits per basis value buy more components under the same budget: each coarser
        # rounding (steps x2, x4, ...) keeps the most components that fit, and the one of least
        # expected squared error per frame is kept: the energy of the components dropped plus
        # each kept component's energy times its row's extra rounding error (docs/models.md:
        # samba at 512 KiB, 6 -> 18 components, unseen mean 0.27 -> 0.22 %).
        for factor in COARSER_ROUNDINGS:
            cand = self if factor == 1 else self._coarser(factor)
            small = cand._fit_leading(max_decoder_bytes)
            extra = ((cand.basis[:small.k] - self.basis[:small.k]) ** 2).sum(1)
            cost = float((rms[small.k:] ** 2).sum() + (rms[:small.k] ** 2 * extra).sum())
            if cost < best_cost:
                best, best_cost = small, cost
        return best if best is not None else self._fit_leading(max_decoder_bytes)

    def _fit_leading(self, max_decoder_bytes: int) -> PiecewiseRigidBundle:
        """The most leading components whose bundle fits: bisection on the (monotone) size."""
        lo, hi = 0, self.k
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if len(self.leading(mid).to_bytes()) <= max_decoder_bytes:
                lo = mid
            else:
                hi = mid - 1
        return self.leading(lo)

    def _component_rms(self) -> np.ndarray | None:
        """RMS of each PCA coefficient over the frames fitted (``fit`` keeps it; a loaded
        bundle has it in its training record, to 4 digits), or None."""
        rms = self._rms
        if rms is None:
            rec = self.metadata.get("training")
            rms = rec.get("latent_rms") if isinstance(rec, dict) else None
        if rms is None or len(rms) < self.k:
            return None
        out = np.asarray(rms, np.float64)[:self.k]
        return out if np.all(np.isfinite(out)) else None

    def _coarser(self, factor: int) -> PiecewiseRigidBundle:
        """This model with every basis row rounded ``factor`` times coarser (steps times
        ``factor``, a power of two: the float32 steps stay exact)."""
        q = np.rint(self._basis_q.astype(np.float64) / factor).astype(np.int16)
        out = PiecewiseRigidBundle(self.topology, self.template, self.sources, self.decay, self.centres,
                                   self.scales, self._mean_q, self.mean_step, q,
                                   self.steps * np.float32(factor), self.metadata, self.path,
                                   self.template_step)
        out._rms = self._rms
        return out

    def without_timings(self) -> PiecewiseRigidBundle:
        """This bundle (its record holds no wall-clock figures)."""
        return self

    @classmethod
    def from_sections(cls, sections: dict[str, bytes], where: str,
                      flags: int | None = None) -> PiecewiseRigidBundle:
        """Parse checked sections: every count against the section sizes and the caps before
        anything is allocated from it; zlib and LZMA2 sections inflated to exactly the size
        expected. ``meta.format_version`` 2 is the zlib layout (§4), 3 the packed one (§5);
        ``flags`` (the container's, where known) must say the same: flag bit 3 on a packed
        layout only."""
        try:
            if len(sections["meta"]) > MAX_META_BYTES:
                raise ValueError("meta section too large")
            meta = json.loads(sections["meta"].decode("utf-8"))
            if not isinstance(meta, dict) or meta.get("kind") != KIND:
                raise ValueError("meta is not a piecewise-rigid model's")
            version = meta.get("format_version")
            if version not in (CONTAINER_VERSION, PACKED_FORMAT_VERSION) or isinstance(version, bool):
                raise ValueError(f"unknown piecewise-rigid format_version {version!r}")
            packed = version == PACKED_FORMAT_VERSION
            if flags is not None and bool(flags & FLAG_PACKED) != packed:
                raise ValueError(f"container flags {flags:#x} disagree with format_version {version}")
            top = meta["topology"]
            kind = CellKind(top["kind"])
            nv, n_cells = top["n_vertices"], top["n_cells"]
            for name, val in (("n_vertices", nv), ("n_cells", n_cells)):
                if not isinstance(val, int) or isinstance(val, bool) or val < 1:
                    raise ValueError(f"topology.{name} must be a positive integer")
            template_step = None
            if packed:
                (template_step,) = struct.unpack_from("<d", sections["template"], 0)
                if not (np.isfinite(template_step) and template_step > 0):
                    raise ValueError("invalid template step")
                grid = unpack_grid(sections["template"][8:], nv, "template", where)
                template = (grid * template_step).astype(np.float32)
            else:
                tmpl_b = _inflate_exact(sections["template"], 12 * nv, "template", where)
                template = np.frombuffer(tmpl_b, "<f4").reshape(nv, 3).astype(np.float32)
            reg = sections["regions"]
            r, code, decay = struct.unpack_from("<IId", reg, 0)
            if not 1 <= r <= MAX_REGIONS or r > nv:
                raise ValueError(f"region count {r} out of range")
            k = code - 6 * r
            if not 0 <= k <= MAX_COMPONENTS:
                raise ValueError("code size does not match the regions")
            if len(reg) != 16 + 4 * r + 24 * r + 8 * code:
                raise ValueError("regions section has the wrong length")
            sources = np.frombuffer(reg, "<u4", r, 16).astype(np.int64)
            centres = np.frombuffer(reg, "<f8", 3 * r, 16 + 4 * r).reshape(r, 3).copy()
            scales = np.frombuffer(reg, "<f8", code, 16 + 28 * r).copy()
            if (sources >= nv).any() or len(np.unique(sources)) != r:
                raise ValueError("region sources are not distinct vertices")
            if not (0 < decay < 1) or not np.all(np.isfinite(centres)) or not (
                    np.all(np.isfinite(scales)) and np.all(scales > 0)):
                raise ValueError("invalid region constants")
            mean_b = sections["mean"]
            n_mean, mean_step = struct.unpack_from("<Id", mean_b, 0)
            if n_mean != 3 * nv or not (np.isfinite(mean_step) and mean_step > 0):
                raise ValueError("mean header does not match the mesh")
            if packed:
                mean_q = unpack_grid(mean_b[12:], nv, "mean", where).reshape(-1).astype(np.int32)
            else:
                mean_q = np.frombuffer(_inflate_exact(mean_b[12:], 4 * n_mean, "mean", where), "<i4")
            basis_b = sections["basis"]
            kb, d = struct.unpack_from("<II", basis_b, 0)
            if kb != k or d != 3 * nv or len(basis_b) < 8 + 4 * k:
                raise ValueError("basis header does not match the mesh")
            steps = np.frombuffer(basis_b, "<f4", k, 8).astype(np.float32)
            if not (np.all(np.isfinite(steps)) and np.all(steps > 0)):
                raise ValueError("invalid basis steps")
            if not packed:
                q = np.frombuffer(_inflate_exact(basis_b[8 + 4 * k:], 2 * k * d, "basis", where),
                                  "<i2").reshape(k, d)
            if not np.all(np.isfinite(template)):
                raise ValueError("non-finite template")
            per_cell = _CORNERS.get(kind)
            if per_cell is not None:
                cells_len = 4 * per_cell * n_cells
            else:
                if packed:
                    sizes = unpack_ints(sections["sizes"], n_cells, 4, "sizes", where)
                    if (sizes < 3).any() or (sizes >= 2**31).any():
                        raise ValueError("invalid polygon sizes")
                    sizes = sizes.astype(np.int32)
                else:
                    sizes = np.frombuffer(_inflate_exact(sections["sizes"], 4 * n_cells, "sizes", where), "<i4")
                if (sizes < 3).any():
                    raise ValueError("invalid polygon sizes")
                cells_len = 4 * int(sizes.astype(np.int64).sum())
            if packed:
                cells = unpack_cells(sections["cells"], cells_len // 4, per_cell, "cells", where)
            else:
                cells = np.frombuffer(_inflate_exact(sections["cells"], cells_len, "cells", where), "<i4")
            topo = Topology(nv, kind, cells, sizes if per_cell is None else None)
            if packed:
                # After the cells: the mesh layout predicts each vertex from its neighbours.
                mesh = None
                if basis_b[8 + 4 * k:9 + 4 * k] == bytes([BASIS_MESH]):
                    mesh = MeshOrder(topo.cells, per_cell, nv, topo.sizes, where)
                q = unpack_basis(basis_b[8 + 4 * k:], k, d, "basis", where, mesh)
        except (KeyError, ValueError, TypeError, struct.error, zlib.error, UnicodeDecodeError) as e:
            raise StreamError(f"piecewise-rigid model bundle is invalid ({e})", where) from None
        except VcmError as e:
            raise StreamError(f"piecewise-rigid model bundle is invalid ({e.message})", where) from None
        if topo.hash() != top.get("hash"):
            raise StreamError("piecewise-rigid model bundle topology does not match its recorded hash", where)
        keep = {k_: v for k_, v in meta.items() if k_ in _KEPT_META}
        out = cls(topo, template, sources, decay, centres, scales, mean_q, mean_step, q, steps, keep, where,
                  template_step)
        if packed:
            # Its bytes are the sections read, not a new LZMA2 run: the model hash is the file's
            # whatever liblzma this machine has (zlib sections re-deflate to the same bytes).
            out._bytes = pack_sections(sections, FLAG_PACKED, version=CONTAINER_VERSION)
        return out

    # ------------------------------------------------------------------ identity
    @property
    def n_regions(self) -> int:
        return int(len(self.sources))

    @property
    def k(self) -> int:
        return int(self.basis.shape[0])

    @property
    def code_size(self) -> int:
        return 6 * self.n_regions + self.k

    @property
    def latent_shape(self) -> tuple[int, int]:
        return (1, self.code_size)

    # The latent file (docs/format.md) names a row per latent vertex plus a global row: this
    # model's code is one row of region maps and PCA coefficients, so it is the global row.
    @property
    def latent_vertices(self) -> np.ndarray:
        return np.zeros(0, np.int64)

    @property
    def has_global_row(self) -> bool:
        return True

    @property
    def n_latent_vertices(self) -> int:
        return 0

    def latent_row(self, key: str | int) -> int:
        """Refused: the code has no per-vertex rows (``vcm mix`` / ``interpolate`` need them)."""
        from vcm.errors import InputError

        raise InputError(f"latent vertex {key!r}: a piecewise-rigid model has no per-vertex latent "
                         "rows (its code is one row of region maps and PCA coefficients)", self.path)

    def info(self) -> dict[str, Any]:
        return {"path": self.path, "format": "vcm model bundle (piecewise-rigid)", "kind": KIND,
                "vertices": self.n_vertices, "cells": self.topology.n_cells,
                "topology_hash": self.topology.hash(), "regions": self.n_regions,
                "components": self.k, "latent_shape": list(self.latent_shape),
                "bytes": len(self.to_bytes()), "model_hash": self.decoder_hash,
                **({"training": self.metadata["training"]} if "training" in self.metadata else {})}

    # ------------------------------------------------------------------ run
    def _maps(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row-vector rotations ``[T, R, 3, 3]`` and centroid shifts ``[T, R, 3]``."""
        t, r = len(frames), self.n_regions
        rot = np.repeat(np.eye(3)[None, None], t, 0).repeat(r, 1)
        shift = np.zeros((t, r, 3))
        tmpl = self.template.astype(np.float64)
        for i in range(r):
            sel = self.owner == i
            if sel.any():
                rot[:, i], qc = _kabsch_rows(tmpl, frames, sel)
                shift[:, i] = qc - self.centres[i]
        return rot, shift

    def _blend(self, rot: np.ndarray, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-vertex blended row-vector matrix ``[T, V, 3, 3]`` and offset ``[T, V, 3]``."""
        w = self.weights
        tau_r = self.centres[None] + shift - np.einsum("ri,trij->trj", self.centres, rot)
        return np.einsum("rv,trij->tvij", w, rot), np.einsum("rv,tri->tvi", w, tau_r)

    def _unskin(self, frames: np.ndarray) -> np.ndarray:
        mat, tau = self._blend(*self._maps(frames))
        return np.einsum("tvi,tvij->tvj", frames - tau, np.linalg.inv(mat)) - self.template

    def encode(self, positions: np.ndarray) -> np.ndarray:
        """Positions ``[T, V, 3]`` -> latents ``[T, 1, 6 R + K]``: the region maps, the
        least-squares coefficients of the unskinned offsets on the rounded basis, then
        :data:`REFINE_STEPS` Gauss-Newton steps of the whole code (:meth:`_refine`)."""
        p = np.asarray(positions, np.float64)
        out = np.empty((len(p), self.code_size), np.float32)
        r = self.n_regions
        if self._proj is None and self.k:
            self._proj = np.linalg.pinv(self.basis)
        step = _chunk(self.n_vertices)
        for s in range(0, len(p), step):
            f = p[s:s + step]
            rot, shift = self._maps(f)
            mat, tau = self._blend(rot, shift)
            u = (np.einsum("tvi,tvij->tvj", f - tau, np.linalg.inv(mat)) - self.template).reshape(len(f), -1)
            coef = (u - self.mean) @ self._proj if self.k else np.zeros((len(f), 0))
            for _ in range(REFINE_STEPS):
                rot, shift, coef = self._refine(f, rot, shift, coef)
            sig = mrp_from_matrix(np.swapaxes(rot, 2, 3).reshape(-1, 3, 3)).reshape(len(f), r, 3)
            maps = np.concatenate([sig, shift], 2).reshape(len(f), 6 * r)
            out[s:s + len(f)] = np.concatenate([maps, coef], 1) * self.scales
        return out[:, None, :]

    def _reconstruct(self, rot: np.ndarray, shift: np.ndarray, coef: np.ndarray, cols: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """One frame's decoded vertices ``cols`` ``[n, 3]`` from row-vector rotations ``[R, 3, 3]``,
        shifts ``[R, 3]`` and PCA coefficients ``[K]`` (float64, BLAS allowed: the encoder's
        view of :meth:`decode`), and the regions' rotated arms ``[R, n, 3]``."""
        b = (self.template[cols].astype(np.float64) + self.mean.reshape(-1, 3)[cols]
             + np.tensordot(coef, self.basis.reshape(self.k, self.n_vertices, 3)[:, cols], 1))
        arm = np.matmul(b[None] - self.centres[:, None], rot)
        x = np.einsum("rv,rvj->vj", self.weights[:, cols], arm + (self.centres + shift)[:, None])
        return x, arm

    def _refine(self, frames: np.ndarray, rot: np.ndarray, shift: np.ndarray, coef: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One damped Gauss-Newton step per frame on the whole code (rotations, shifts, PCA
        coefficients) towards the fit of the decoded frame to ``frames`` of least mean distance
        per vertex (squares reweighted by 1 / distance), kept where it lowers that mean over
        every vertex.

        The Kabsch maps fit each region's own vertices rigidly, as if the blend and the PCA
        part were not there; the decoder blends them and deforms the template first, so the
        best code for what it decodes is elsewhere, most of all on poses unseen in the fit
        (docs/ablation.md: unseen error -4..-21 % on four shared sets for one step). Decoding
        is unchanged: this only chooses better latent values."""
        v, r, k = self.n_vertices, self.n_regions, self.k
        cols = np.arange(0, v, max(1, -(-v // _REFINE_VERTICES)))
        allv = np.arange(v)
        rot, shift, coef = rot.copy(), shift.copy(), coef.copy()
        w = self.weights[:, cols]
        basis = self.basis.reshape(k, v, 3)[:, cols]
        for t in range(len(frames)):
            x, arm = self._reconstruct(rot[t], shift[t], coef[t], cols)
            res = x - frames[t, cols]
            # Reweighted least squares: each vertex by 1 / its distance, so that the step lowers
            # the mean distance (the error the model is judged by), not the squared one.
            dist = np.sqrt((res * res).sum(1))
            root = 1 / np.sqrt(np.maximum(dist, _REFINE_FLOOR * max(float(dist.mean()), 1e-300)))
            res = (res * root[:, None]).reshape(-1)
            wa = w[:, :, None] * arm  # d(x)/d(rotation j of region i) = w_i (arm_i x e_j)
            jm = np.zeros((len(cols), 3, r, 6))
            jm[:, 1, :, 0], jm[:, 2, :, 0] = wa[:, :, 2].T, -wa[:, :, 1].T
            jm[:, 0, :, 1], jm[:, 2, :, 1] = -wa[:, :, 2].T, wa[:, :, 0].T
            jm[:, 0, :, 2], jm[:, 1, :, 2] = wa[:, :, 1].T, -wa[:, :, 0].T
            for j in range(3):
                jm[:, j, :, 3 + j] = w.T
            blend = np.einsum("rv,rij->vij", w, rot[t])
            jac = np.concatenate([jm.reshape(len(cols), 3, 6 * r),
                                  np.einsum("kvi,vij->vjk", basis, blend)], 2)
            jac = (jac * root[:, None, None]).reshape(-1, 6 * r + k)
            h = jac.T @ jac
            h[np.diag_indices_from(h)] += _REFINE_DAMPING * max(float(np.trace(h)) / len(h), 1e-300)
            try:
                step = -np.linalg.solve(h, jac.T @ res)
            except np.linalg.LinAlgError:
                continue
            if not np.all(np.isfinite(step)):
                continue
            turn = matrix_from_rotvec(step[:6 * r].reshape(r, 6)[:, :3])
            new = (rot[t] @ turn, shift[t] + step[:6 * r].reshape(r, 6)[:, 3:], coef[t] + step[6 * r:])
            before = (x if len(cols) == v else self._reconstruct(rot[t], shift[t], coef[t], allv)[0]
                      ) - frames[t]
            after = self._reconstruct(*new, allv)[0] - frames[t]
            if np.sqrt((after * after).sum(1)).sum() < np.sqrt((before * before).sum(1)).sum():
                rot[t], shift[t], coef[t] = new
        return rot, shift, coef

    def decode(self, latents: np.ndarray) -> np.ndarray:
        """Latents ``[T, 1, 6 R + K]`` -> positions ``[T, V, 3]`` float32, in fixed-order
        elementwise float64 arithmetic (no BLAS): the same bits on every machine."""
        z = np.asarray(latents, np.float64).reshape(len(latents), -1)
        if z.shape[1] != self.code_size:
            raise ValueError(f"latents must be [T, 1, {self.code_size}], got {np.shape(latents)}")
        v, r = self.n_vertices, self.n_regions
        out = np.empty((len(z), v, 3), np.float32)
        base = self.template.astype(np.float64).reshape(-1) + self.mean
        step = _chunk(v)
        for s in range(0, len(z), step):
            c = z[s:s + step] / self.scales
            x = np.broadcast_to(base, (len(c), base.size)).copy()
            for j in range(self.k):
                x += c[:, 6 * r + j: 6 * r + j + 1] * self.basis[j]
            x = x.reshape(len(c), v, 3)
            acc = np.zeros_like(x)
            for i in range(r):
                m = matrix_from_mrp(c[:, 6 * i: 6 * i + 3])  # column vectors: row form is m^T
                d = x - self.centres[i]
                y = (d[:, :, 0:1] * m[:, None, :, 0] + d[:, :, 1:2] * m[:, None, :, 1]
                     + d[:, :, 2:3] * m[:, None, :, 2])
                y += (self.centres[i] + c[:, 6 * i + 3: 6 * i + 6])[:, None, :]
                acc += self.weights[i][None, :, None] * y
            out[s:s + len(c)] = acc.astype(np.float32)
        return out


def _template_grid(template: np.ndarray, error: float | None, components: int) -> float:
    """The template's grid step: the mean's own (``BASIS_STEP * error / sqrt(K)``, so the
    difference the mean absorbs is on its grid's scale) or, with no error given, 2^-17 of the
    bounding-box diagonal; at least 2^-22 of the largest coordinate, so that the float32
    template holds every grid point exactly (``rint(float32(q step) / step) == q``)."""
    t = np.asarray(template, np.float64).reshape(-1, 3)
    diag = float(np.linalg.norm(t.max(0) - t.min(0))) if t.size else 0.0
    if error is not None and error > 0:
        step = BASIS_STEP * float(error) / math.sqrt(max(int(components), 1))
    else:
        step = diag * 2.0 ** -17
    peak = float(np.abs(t).max()) if t.size else 0.0
    return float(max(step, peak / 2**22, 1e-30))


def _on_grid(template: np.ndarray, step: float) -> np.ndarray:
    """float32 of ``rint(template / step) * step`` (what the packed layout stores and reads)."""
    return (np.rint(np.asarray(template, np.float64) / step) * step).astype(np.float32)


#: Corners per cell of the fixed-size kinds (polygon meshes have sizes instead).
_CORNERS = {CellKind.TRIANGLE: 3, CellKind.QUAD: 4, CellKind.TETRA: 4, CellKind.EDGE: 2}


def _inflate_exact(blob: bytes, size: int, what: str, where: str) -> bytes:
    """``blob`` inflated, which must give exactly ``size`` bytes (checked while inflating; a
    size zlib cannot reach from ``blob``'s length is refused before anything is inflated)."""
    if size < 0 or size > _ZLIB_MAX_RATIO * len(blob) + 64:
        raise ValueError(f"{what} section is too short for {size} bytes")
    d = zlib.decompressobj()
    out = d.decompress(blob, size + 1)
    if len(out) != size or d.unconsumed_tail or not d.eof:
        raise ValueError(f"{what} section does not inflate to {size} bytes")
    return out
