"""What the correction is trained against (issue 18.3): the residual the linear start leaves on
frames it did *not* see, instead of the in-sample residual.

A PCA with about as many components as there are training frames nearly interpolates the frames
it was fitted on: on them its residual is 5-300x smaller than on unseen frames, so a correction
trained on the in-sample residual learns to do nothing. :func:`out_of_fold_reconstruction` fits
the start ``folds`` times, each time without one contiguous block of the training frames, and
reconstructs every frame with the PCA that did not see it; the trainer then feeds the code of
that reconstruction to the decoder and asks for the true frame, which is what the start faces
on new poses (docs/ablation.md, "Out-of-fold residuals"). Numpy only.
"""

from __future__ import annotations

import numpy as np

__all__ = ["out_of_fold_reconstruction"]


def out_of_fold_reconstruction(frames: np.ndarray, components: int, folds: int) -> np.ndarray:
    """``frames [T, V, 3]`` (normalised offsets) -> ``[T, V, 3]`` float32: frame ``t`` rebuilt by
    the ``components``-component PCA of the frames outside its fold (``folds`` contiguous
    blocks; a contiguous block, like the validation block, measures extrapolation rather than
    interpolation between neighbouring frames). With fewer than two frames or folds the frames
    are returned unchanged (nothing can be left out)."""
    x = np.asarray(frames, np.float64)
    t = x.shape[0]
    folds = min(int(folds), t)
    if folds < 2:
        return x.astype(np.float32)
    flat = x.reshape(t, -1)
    out = np.empty_like(flat)
    for block in np.array_split(np.arange(t), folds):
        rest = np.setdiff1d(np.arange(t), block)
        mean = flat[rest].mean(axis=0)
        basis = np.linalg.svd(flat[rest] - mean, full_matrices=False)[2][:components]
        # Rounded to the 2^-20 grid the linear path uses, so seeded training does not depend
        # on the BLAS thread count's last bits.
        basis = np.round(basis * 2.0**20) / 2.0**20
        out[block] = ((flat[block] - mean) @ basis.T) @ basis + mean
    return out.reshape(x.shape).astype(np.float32)
