"""Per-frame normalisation around a template (torch-free; used by training and the bundle).

Schemes (``ModelConfig.normalisation``):

- ``"rigid"`` (default): remove each frame's centroid ``c_t`` and its best-fit rotation
  ``R_t`` (Kabsch/Procrustes to the template), so the network models only non-rigid deformation
  in a canonical pose. The template is the generalised-Procrustes mean of the training frames.
  ``c_t`` and ``R_t`` (as a rotation vector) travel in the latent's global row.
- ``"centroid"``: remove only the centroid (global row carries ``c_t``).
- ``"none"``: subtract the mean shape only (no global row).

In every scheme the network sees ``x_t = (aligned_t - template) / scale`` with one global
``scale`` (RMS of the training offsets), and predicts offsets from the template.

Global row layout (``C`` channels): ``[(c_t - centroid_mean) / scale (3), rotvec(R_t) (3),
0, ...]``; ``"centroid"`` leaves the rotation entries at 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCHEMES = ("rigid", "centroid", "none")
#: Global-row entries a scheme uses (the latent needs at least this many channels).
GLOBAL_VALUES = {"rigid": 6, "centroid": 3, "none": 0}


def kabsch(q: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotations ``R [T, 3, 3]`` minimising ``|q_t @ R_t - target|`` for centred ``q [T, V, 3]``."""
    h = np.einsum("tvi,vj->tij", q, target)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]  # no reflections
    return u @ vt


def rotvec_from_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation vectors ``[T, 3]`` (axis * angle) of rotation matrices ``[T, 3, 3]``."""
    tr = np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    ang = np.arccos(tr)
    w = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], 1)
    s = np.sin(ang)
    out = np.zeros((len(r), 3))
    small = ang < 1e-6
    out[small] = 0.5 * w[small]
    big = ang > np.pi - 1e-4  # sin -> 0: read the axis from the symmetric part
    mid = ~small & ~big
    out[mid] = w[mid] * (ang[mid] / (2 * s[mid]))[:, None]
    for i in np.nonzero(big)[0]:
        b = (r[i] + np.eye(3)) / 2
        k = int(np.argmax(np.diag(b)))
        axis = b[k] / np.sqrt(max(b[k, k], 1e-12))
        if np.dot(w[i], axis) < 0:
            axis = -axis
        out[i] = axis * ang[i]
    return out


def matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[T, 3, 3]`` of rotation vectors ``[T, 3]`` (Rodrigues)."""
    v = np.asarray(v, np.float64)
    ang = np.linalg.norm(v, axis=1)
    k = v / np.where(ang > 1e-12, ang, 1.0)[:, None]
    kx = np.zeros((len(v), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(ang)[:, None, None], np.cos(ang)[:, None, None]
    return np.eye(3)[None] + s * kx + (1 - c) * (kx @ kx)


@dataclass
class Normalisation:
    """Constants of a normalisation (fit on training frames, stored in the bundle)."""

    scheme: str
    template: np.ndarray              # [V, 3] float64
    scale: float
    centroid_mean: np.ndarray         # [3] (zeros for "none")

    @property
    def global_values(self) -> int:
        return GLOBAL_VALUES[self.scheme]

    @property
    def has_global_row(self) -> bool:
        return self.global_values > 0

    @classmethod
    def fit(cls, positions: np.ndarray, scheme: str = "rigid", iterations: int = 4
            ) -> Normalisation:
        if scheme not in SCHEMES:
            raise ValueError(f"unknown normalisation {scheme!r} (choose from {SCHEMES})")
        p = np.asarray(positions, np.float64)
        cm = np.zeros(3)
        if scheme == "none":
            q = p
            template = p.mean(0)
        else:
            c = p.mean(1)
            cm = c.mean(0)
            q = p - c[:, None]
            template = q.mean(0)
            if scheme == "rigid":
                # Generalised Procrustes: align to the mean, re-average, repeat.
                for _ in range(iterations):
                    q_al = q @ kabsch(q, template)
                    template = q_al.mean(0)
                q = q @ kabsch(q, template)
        # The bundle stores the template as float32; use exactly that value everywhere.
        template = template.astype(np.float32).astype(np.float64)
        scale = float(np.sqrt(np.mean((q - template) ** 2)))
        if not np.isfinite(scale) or scale <= 1e-12:
            # A static input: any positive scale works; the bbox keeps latents in range.
            scale = float(np.linalg.norm(p.max((0, 1)) - p.min((0, 1)))) or 1.0
        return cls(scheme, template, scale, cm)

    def forward(self, positions: np.ndarray, channels: int) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``[T, V, 3]`` -> (network input float32 ``[T, V, 3]``, global rows
        float32 ``[T, 1, channels]``; width-0 rows for ``"none"``)."""
        p = np.asarray(positions, np.float64)
        g = np.zeros((p.shape[0], 1, channels), np.float32)
        if self.scheme == "none":
            return ((p - self.template) / self.scale).astype(np.float32), g[:, :, :0]
        c = p.mean(1)
        q = p - c[:, None]
        g[:, 0, :3] = (c - self.centroid_mean) / self.scale
        if self.scheme == "rigid":
            r = kabsch(q, self.template)
            q = q @ r
            g[:, 0, 3:6] = rotvec_from_matrix(r)
        return ((q - self.template) / self.scale).astype(np.float32), g

    def inverse(self, offsets: np.ndarray, global_rows: np.ndarray | None) -> np.ndarray:
        """Network output ``[T, V, 3]`` + global rows ``[T, 1, C]`` -> positions float32."""
        q = np.asarray(offsets, np.float64) * self.scale + self.template
        if self.scheme == "none":
            return q.astype(np.float32)
        g = np.asarray(global_rows, np.float64)[:, 0]
        if self.scheme == "rigid":
            q = q @ np.transpose(matrix_from_rotvec(g[:, 3:6]), (0, 2, 1))
        q += (g[:, :3] * self.scale + self.centroid_mean)[:, None, :]
        return q.astype(np.float32)
