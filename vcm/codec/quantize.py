"""Uniform scalar quantisation and integer-domain temporal prediction.

Prediction works on the integer quantisation indices, never on floats: a closed-loop
predictor from the previous *decoded* value lands on the same grid, so predicting indices is
exactly closed-loop prediction, bit-identical between encoder and decoder, with no drift.
"""

from __future__ import annotations

import numpy as np

from vcm.errors import InputError, StreamError

#: Prediction modes stored per chunk (one byte in the stream).
PRED_NONE, PRED_DELTA, PRED_ORDER2 = 0, 1, 2
PRED_NAMES = {PRED_NONE: "intra", PRED_DELTA: "delta", PRED_ORDER2: "order2"}
#: Third-order differencing: only in stream version 3's kernel residual blocks (not latents).
PRED_ORDER3 = 3

# Indices beyond this are refused: the entropy coder and the int64 prediction sums must not
# overflow, and a latent 2^30 steps away from zero means the step is absurdly small.
_MAX_INDEX = 1 << 30


def quantize(x: np.ndarray, step: np.ndarray | float) -> np.ndarray:
    """Indices ``rint(x / step)`` (``step`` broadcasts over the last axis), int32.

    Computed in float64 so the result does not depend on the input's float width.
    """
    k = np.rint(np.asarray(x, np.float64) / np.asarray(step, np.float64))
    if k.size and not np.all(np.abs(k) < _MAX_INDEX):
        raise InputError(
            "quantisation step too small for the latent range (indices beyond 2^30); "
            "use a larger step or a looser target"
        )
    return k.astype(np.int32)


def dequantize(k: np.ndarray, step: np.ndarray | float) -> np.ndarray:
    """Reconstruction ``k * step`` as float32 (float64 product, then one rounding)."""
    return (np.asarray(k, np.float64) * np.asarray(step, np.float64)).astype(np.float32)


def predict(k: np.ndarray, mode: int) -> np.ndarray:
    """Prediction residual symbols along axis 0 (frames) for ``mode`` (int64).

    Frame 0 is never predicted, so every chunk decodes on its own (random access).
    """
    k = np.asarray(k, np.int64)
    if mode == PRED_NONE or len(k) == 0:
        return k.copy()
    s = k.copy()
    if mode == PRED_DELTA or len(k) < 3:
        s[1:] = k[1:] - k[:-1]
    elif mode == PRED_ORDER2:
        s[1] = k[1] - k[0]
        s[2:] = k[2:] - 2 * k[1:-1] + k[:-2]
    elif mode == PRED_ORDER3:  # frames 1 and 2 use the lower orders
        s[1] = k[1] - k[0]
        s[2] = k[2] - 2 * k[1] + k[0]
        s[3:] = k[3:] - 3 * k[2:-1] + 3 * k[1:-2] - k[:-3]
    else:
        raise ValueError(f"unknown prediction mode {mode}")
    return s


def unpredict(s: np.ndarray, mode: int, limit: int | None = _MAX_INDEX) -> np.ndarray:
    """Inverse of :func:`predict`; raises :class:`StreamError` if indices reach ``limit``
    (None: no check, the caller checks its own range)."""
    s = np.asarray(s, np.int64)
    if mode == PRED_NONE or len(s) == 0:
        k = s.copy()
    elif mode == PRED_DELTA or len(s) < 3:
        k = np.cumsum(s, axis=0)
    elif mode == PRED_ORDER3:
        k = s.copy()
        k[1] += k[0]
        if len(s) > 2:
            k[2] += 2 * k[1] - k[0]
        for t in range(3, len(s)):
            k[t] += 3 * k[t - 1] - 3 * k[t - 2] + k[t - 3]
    elif mode == PRED_ORDER2:
        # k_t = 2 k_{t-1} - k_{t-2} + s_t: the running delta is a cumulative sum of s.
        d = s.copy()
        d[0] = 0
        d = np.cumsum(d, axis=0)  # d_t = k_t - k_{t-1} for t >= 1
        k = s[0][None] + np.cumsum(np.concatenate([np.zeros_like(d[:1]), d[1:]]), axis=0)
    else:
        raise StreamError(f"unknown prediction mode {mode}")
    if limit is not None and k.size and np.abs(k).max() >= limit:
        raise StreamError("decoded quantisation index out of range (corrupt chunk)")
    return k
