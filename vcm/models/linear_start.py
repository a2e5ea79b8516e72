"""Where the autoencoder starts: the linear path (a PCA basis the latent values drive) is fitted
in the coordinates that extrapolate best to the validation frames, chosen among raw coordinates
(normalisation ``"none"``: the PCA a codec would fit, which follows physics that moves linearly)
and rigidly aligned frames (``"rigid"``: centroid and rotation travel in the latent's global row,
which suits a performer turning and walking). Numpy only; :class:`~vcm.models.training.Trainer`
calls :func:`choose_normalisation` when ``ModelConfig.normalisation`` is ``"auto"``.
"""

from __future__ import annotations

import numpy as np

from vcm.models.normalisation import GLOBAL_VALUES, Normalisation

__all__ = ["LINEAR_START_SCHEMES", "choose_normalisation", "pca_validation_error"]

#: Candidates, in the order a tie is resolved (aligned first: it was the only start before).
LINEAR_START_SCHEMES = ("rigid", "none")


def pca_validation_error(positions: np.ndarray, train_idx: np.ndarray, val_idx: np.ndarray,
                         scheme: str, components: int, channels: int) -> float:
    """Mean per-vertex error (data units) on ``val_idx`` of the ``components``-component PCA of
    the ``train_idx`` frames in the coordinates of normalisation ``scheme`` (the global row, where
    there is one, carried exactly, as the latent carries it)."""
    norm = Normalisation.fit(positions[train_idx], scheme)
    x, g = norm.forward(positions, channels)
    flat = x.reshape(len(x), -1).astype(np.float64)
    mean = flat[train_idx].mean(0)
    basis = np.linalg.svd(flat[train_idx] - mean, full_matrices=False)[2][:components]
    y = flat[val_idx] - mean
    rec = ((y @ basis.T) @ basis + mean).reshape(len(val_idx), -1, 3).astype(np.float32)
    out = norm.inverse(rec, g[val_idx] if norm.has_global_row else None)
    return float(np.linalg.norm(out.astype(np.float64) - positions[val_idx], axis=-1).mean())


def choose_normalisation(positions: np.ndarray, train_idx: np.ndarray, val_idx: np.ndarray,
                         components: int, channels: int) -> tuple[str, dict[str, float]]:
    """``(scheme, {scheme: validation error})``: the candidate of :data:`LINEAR_START_SCHEMES`
    whose PCA start has the lowest validation error (``"rigid"`` when there are no validation
    frames or the latent has too few channels for a candidate's global row)."""
    usable = [s for s in LINEAR_START_SCHEMES if channels >= GLOBAL_VALUES[s]]
    if len(val_idx) == 0 or len(usable) < 2:
        return (usable[0] if usable else "rigid"), {}
    errors = {s: pca_validation_error(positions, train_idx, val_idx, s, components, channels)
              for s in usable}
    # Compared at 6 significant digits, ties to the earlier candidate: an SVD's last bits depend
    # on the BLAS thread count, and two workers must choose alike.
    return min(usable, key=lambda s: (float(f"{errors[s]:.6g}"), usable.index(s))), errors
