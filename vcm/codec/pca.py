"""PCA: a linear "autoencoder" for tests, and the PCA baseline codec.

:class:`PCAModel` maps frames [T,V,3] to coefficients shaped as latents [T, 1, K] (K
channels, one "latent vertex"), so the latent codec treats every component as its own
channel with its own quantiser and entropy model. The basis is rounded to float16 once, and
the *rounded* basis is used on both sides, so the side cost reported is what a decoder needs.
"""

from __future__ import annotations

import hashlib
import io

import numpy as np


class PCAModel:
    """Mean + K principal components of training frames (float16-rounded basis).

    Attributes:
        mean: ``[V*3]`` float32.
        basis: ``[K, V*3]`` float32 (values exactly representable in float16).
    """

    def __init__(self, mean: np.ndarray, basis: np.ndarray) -> None:
        self.mean = np.asarray(mean, np.float32)
        self.basis = np.asarray(basis, np.float16).astype(np.float32)
        self.n_vertices = self.mean.size // 3
        # Projection with the pseudo-inverse of the rounded basis keeps encode an exact
        # least-squares fit even though rounding made the rows slightly non-orthonormal.
        self._proj = np.linalg.pinv(self.basis.astype(np.float64)).astype(np.float32)

    @classmethod
    def fit(cls, train: np.ndarray, k: int) -> PCAModel:
        """Fit on ``train`` [T, V, 3]; K is capped by the number of frames."""
        x = np.asarray(train, np.float64).reshape(len(train), -1)
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        k = max(1, min(int(k), vt.shape[0]))
        return cls(mean, vt[:k])

    @property
    def k(self) -> int:
        return int(self.basis.shape[0])

    @property
    def latent_shape(self) -> tuple[int, int]:
        return (1, self.k)

    @property
    def side_bytes(self) -> int:
        """Decoder cost: float16 basis and float32 mean."""
        return self.basis.size * 2 + self.mean.size * 4

    def encode(self, positions: np.ndarray) -> np.ndarray:
        x = np.asarray(positions, np.float32).reshape(len(positions), self.mean.size) - self.mean
        return (x @ self._proj).astype(np.float32)[:, None, :]

    def decode(self, latents: np.ndarray) -> np.ndarray:
        z = np.asarray(latents, np.float32).reshape(len(latents), self.k)
        return (z @ self.basis + self.mean).astype(np.float32).reshape(len(z), self.n_vertices, 3)

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, mean=self.mean, basis=self.basis.astype(np.float16))
        return buf.getvalue()

    @property
    def model_hash(self) -> bytes:
        return hashlib.sha256(self.mean.tobytes() + self.basis.tobytes()).digest()


class PCACodec:
    """PCA baseline: basis from training frames, coefficients coded by the latent codec.

    Args:
        k: number of components.
        step / mean_error / rate: passed to :func:`vcm.codec.compress` (at most one). With
            none, the target is the basis's own error on the frames times ``1 + excess``
            (coefficients quantised just finely enough not to matter much).
        temporal: temporal prediction of the coefficients (``"auto"`` by default).
    """

    def __init__(
        self,
        k: int,
        *,
        step: float | None = None,
        mean_error: float | None = None,
        rate: float | None = None,
        temporal: str = "auto",
        excess: float = 0.1,
    ) -> None:
        self.k, self.step, self.mean_error, self.rate, self.temporal = k, step, mean_error, rate, temporal
        self.excess = excess
        self.model: PCAModel | None = None
        self.name = "PCA"

    def fit(self, train: np.ndarray) -> PCACodec:
        self.model = PCAModel.fit(train, self.k)
        return self

    @property
    def side_bytes(self) -> int:
        return 0 if self.model is None else self.model.side_bytes

    def compress(self, positions: np.ndarray) -> bytes:
        from vcm.codec import CodecParams, compress
        from vcm.codec.model import CallableModel

        if self.model is None:
            raise RuntimeError("PCACodec.fit() first")
        buf = io.BytesIO()
        m = self.model
        target = {"step": self.step, "mean_error": self.mean_error, "rate": self.rate}
        if all(v is None for v in target.values()):
            x = np.asarray(positions, np.float32)
            floor = float(np.linalg.norm(m.decode(m.encode(x)) - x, axis=-1).mean())
            target["mean_error"] = max(floor, 1e-12) * (1 + self.excess)
        model = CallableModel(m.encode, m.decode, m.latent_shape, m.model_hash, bytes(32),
                              n_vertices=m.n_vertices)
        compress(positions, model, buf, CodecParams(temporal=self.temporal, **target))
        return buf.getvalue()

    def decompress(self, data: bytes) -> np.ndarray:
        from vcm.codec import open_stream

        if self.model is None:
            raise RuntimeError("PCACodec.fit() first")
        return open_stream(data).read(self.model.decode)
