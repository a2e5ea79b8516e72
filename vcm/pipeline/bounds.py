"""Error bounds and coding settings as the user gives them: ``"0.01%"`` style bounds, the
default bound (Draco's 11-bit quantisation), lossless (bound 0) and the one place the latent
targets are checked (:func:`coding_params`, which defers to :meth:`CodecParams.validate`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vcm.codec import CodecParams
from vcm.errors import InputError

#: Draco's default position quantisation, the bound a stream gets when none is named.
DEFAULT_BITS = 11


def default_max_error(lo: np.ndarray, hi: np.ndarray, bits: int = DEFAULT_BITS) -> float:
    """Half a step of a ``bits``-bit grid over the largest extent of the bounding box:
    the per-coordinate error of Draco's default quantisation, E = extent / (2^b - 1) / 2."""
    extent = float(np.max(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
    if not extent > 0 or not math.isfinite(extent):
        extent = max(float(np.max(np.abs(hi))), 1.0)
    return extent / ((1 << bits) - 1) / 2


def is_share(text: str | float | None) -> bool:
    """Whether ``text`` is a bound relative to the bounding box (``"0.01%"``): only then does
    the bound need a pass over the frames."""
    return isinstance(text, str) and text.strip().endswith("%")


def parse_error(text: str | float | None, lo: np.ndarray | None = None,
                hi: np.ndarray | None = None, *, allow_zero: bool = False) -> float | None:
    """A bound in data units: a number, or ``"P%"`` of the bounding-box diagonal (``lo``/``hi``:
    the box, needed only for a share). ``allow_zero``: 0 is a bound (lossless)."""
    if text is None:
        return None
    bad = f"cannot read the error bound {text!r} (a number, or a share like 0.01%)"
    if is_share(text):
        try:
            share = float(str(text).strip()[:-1]) / 100.0
        except ValueError:
            raise InputError(bad) from None
        if lo is None or hi is None:
            raise InputError(f"the error bound {text!r} is a share of the bounding box: give the box")
        diag = float(np.linalg.norm(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
        value = share * diag
    else:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise InputError(bad) from None
    if allow_zero and value == 0:
        return 0.0
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"the error bound must be positive, got {text}")
    return value


def lossless_available() -> bool:
    """Whether this build's codec codes ``max_error=0`` (bit-exact float32) streams."""
    try:
        CodecParams(max_error=0.0).validate(has_model=False)
    except InputError:
        return False
    return True


def check_threads(threads: int | None) -> None:
    """``threads``: None (every usable core) or a positive whole number."""
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise InputError(f"threads must be a positive whole number, got {threads!r}")


def coding_params(*, max_error: float | None = None, step: float | None = None,
                  mean_error: float | None = None, rate: float | None = None, temporal: str = "auto",
                  chunk_frames: int | None = None, frame_rate: float | None = None,
                  threads: int | None = None, has_model: bool = True, **extra: Any) -> CodecParams:
    """The codec's settings, checked once by :meth:`CodecParams.validate` (at most one latent
    target, positive values, a bound without a model ...), so a bad setting is refused before
    a frame is read or a model trained."""
    check_threads(threads)
    if max_error == 0 and not lossless_available():
        raise InputError("lossless coding (max_error 0) is not in this build of the codec")
    params = CodecParams(max_error=max_error, step=step, mean_error=mean_error, rate=rate, temporal=temporal,
                         chunk_frames=chunk_frames, frame_rate=frame_rate, threads=threads, **extra)
    params.validate(has_model)
    return params
