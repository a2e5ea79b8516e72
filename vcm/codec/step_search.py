"""Choosing the latent quantisation step on a sample of the frames.

For a ``mean_error`` target the step is bisected on the decoded error; for a ``rate``
target on the coded size; for a ``max_error`` bound without a step, a coarse-to-fine scan
finds the step that minimises latents + residual on the sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from vcm.codec import spatial
from vcm.codec.chunk import Decode, Encode, check_latents, check_recon, code_chunk
from vcm.codec.latent_blocks import encode_latent_indices
from vcm.codec.quantize import dequantize, quantize
from vcm.codec.stream import CHUNK_HEAD_SIZE, INDEX_ENTRY_SIZE
from vcm.errors import InputError

#: Without a target, the latent step adds this factor to the model's reconstruction error.
DEFAULT_ERROR_MARGIN = 1.05


class StepSample:
    """Frames used to choose the step: their latents, computed once."""

    def __init__(self, blocks: list[np.ndarray], encode: Encode, latent_shape: tuple[int, int],
                 traversal: spatial.Traversal | None = None):
        self.blocks = blocks
        self.latents = [check_latents(encode(b), len(b), latent_shape) for b in blocks]
        self.frames = sum(len(b) for b in blocks)
        self.vertices = blocks[0].shape[1]
        self.traversal = traversal

    def reference_step(self) -> float:
        """A step of the order of the latents' spread (start of every search)."""
        z = np.concatenate([x.reshape(-1, x.shape[-1]) for x in self.latents])
        s = float(np.median(z.std(axis=0)))
        return s if s > 0 and math.isfinite(s) else 1.0

    def mean_error(self, step: np.ndarray | None, decode: Decode) -> float:
        """Mean decoded error at ``step`` (None: unquantised latents, the model's floor)."""
        tot = 0.0
        for b, z in zip(self.blocks, self.latents, strict=True):
            zq = z if step is None else dequantize(quantize(z, step), step)
            rec = check_recon(decode(zq), len(b), self.vertices)
            tot += float(np.linalg.norm(rec.astype(np.float64) - b, axis=-1).sum())
        return tot / (self.frames * self.vertices)

    def bytes(self, step: np.ndarray, decode: Decode, modes: tuple[int, ...], max_error: float | None,
              families: tuple[int, ...] | None = None) -> int:
        """Stream bytes the sample's chunks take at ``step`` (chunk heads and index included)."""
        tot = 0
        for b, z in zip(self.blocks, self.latents, strict=True):
            if max_error is None:
                tot += len(encode_latent_indices(quantize(z, step), modes)[2])
            else:
                tot += len(code_chunk(b, z, decode, step, modes, max_error, families, self.traversal,
                                      search=True).payload)
            tot += CHUNK_HEAD_SIZE + INDEX_ENTRY_SIZE
        return tot

    def bpvf(self, nbytes: int) -> float:
        """Bits per vertex per frame of ``nbytes`` over the sample."""
        return 8.0 * nbytes / (self.frames * self.vertices)


def bisect_log(
    f: Callable[[float], float], target: float, s0: float, increasing: bool, iters: int = 14, rtol: float = 0.01
) -> float:
    """Largest (increasing f) / smallest (decreasing f) step with f(step) <= target."""
    ok, bad = None, None
    s = s0
    for _ in range(40):  # bracket by factors of 4, within 1e-6..1e6 of the reference
        try:
            v = f(s)
        except InputError:  # step so small that indices overflow: treat as infeasible
            v = math.inf if increasing else -math.inf
            if not increasing:
                break
        if v <= target:
            ok = s
            if bad is not None:
                break
            s = s * 4 if increasing else s / 4
        else:
            bad = s
            if ok is not None:
                break
            s = s / 4 if increasing else s * 4
        if s > 1e6 * s0 or s < 1e-6 * s0:
            break
    if ok is None:
        return math.nan
    if bad is None:
        return ok
    for _ in range(iters):
        mid = math.sqrt(ok * bad)
        v = f(mid)
        if v <= target:
            ok = mid
            if v >= target * (1 - rtol):
                break
        else:
            bad = mid
    return ok


def choose_step(
    sample: StepSample, decode: Decode, modes: tuple[int, ...], *, mean_error: float | None,
    rate: float | None, max_error: float | None, fixed_bits_per_vf: float = 0.0
) -> float:
    """The latent step for the target (``fixed_bits_per_vf``: header bytes spread per vertex-frame)."""
    s0 = sample.reference_step()
    C = sample.latents[0].shape[-1]

    def vec(s: float) -> np.ndarray:
        return np.full(C, s, np.float32)

    if mean_error is None and rate is None and max_error is None:
        # No target: quantise so finely that it adds 5 % to the model's own error, the knee
        # of the rate-distortion curve (coarser steps save little rate, finer ones none).
        mean_error = DEFAULT_ERROR_MARGIN * sample.mean_error(None, decode)
    if mean_error is not None:
        floor = sample.mean_error(None, decode)
        if mean_error <= floor * 1.001:
            raise InputError(
                f"mean_error target {mean_error:.4g} is below the model's own reconstruction "
                f"error {floor:.4g} on these frames; use max_error for tighter bounds"
            )
        s = bisect_log(lambda s: sample.mean_error(vec(s), decode), mean_error, s0 / 16, True)
    elif rate is not None:
        s = bisect_log(
            lambda s: sample.bpvf(sample.bytes(vec(s), decode, modes, None)) + fixed_bits_per_vf,
            rate,
            s0 / 16,
            False,
        )
        if math.isnan(s):
            raise InputError(f"rate target {rate:g} bpvf is below what the coder can reach")
    else:
        # Error-bounded without a step: coarse-to-fine search for the step that minimises the
        # total (latent + residual) size on the sample; Laplace only to keep it quick.
        def total(s: float) -> int:
            return sample.bytes(vec(s), decode, modes, max_error, (1,))

        grid = [s0 * 2.0**j for j in range(2, -12, -1)]
        sizes: list[int] = []
        for s in grid:
            sizes.append(total(s))
            if len(sizes) >= 3 and sizes[-1] > sizes[-2] > sizes[-3]:
                break
        i = int(np.argmin(sizes))
        best, best_size = grid[i], sizes[i]
        for s in (best * 2**0.5, best / 2**0.5):
            v = total(s)
            if v < best_size:
                best, best_size = s, v
        s = best
    if math.isnan(s):
        raise InputError("could not find a quantisation step for the target")
    return float(np.float32(s))
