"""Latent index blocks: the integer latents of one chunk, predicted and entropy coded.

A block is ``[n, L, C]`` quantised latent indices; the encoder tries each allowed prediction
mode (intra, delta, order-2, :mod:`vcm.codec.quantize`) and context granularity and keeps the
smallest (docs/format.md section 3).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from vcm.codec.entropy import ByteReader, decode_ints, encode_ints
from vcm.codec.quantize import PRED_NAMES, predict, unpredict
from vcm.errors import StreamError

#: Context granularity: one context per latent channel, or per latent element.
GRAN_CHANNEL, GRAN_ELEMENT = 0, 1


def latent_contexts(n: int, L: int, C: int, mode: int, gran: int) -> tuple[np.ndarray, int]:
    """Context per latent symbol: channel (or element) x (intra frame | predicted frame)."""
    chan = np.broadcast_to(np.arange(C), (L, C))
    base = chan if gran == GRAN_CHANNEL else np.arange(L * C).reshape(L, C)
    g = C if gran == GRAN_CHANNEL else L * C
    ctx = np.empty((n, L, C), np.int64)
    if mode == 0:
        ctx[:] = base
        return ctx, g
    # Unpredicted first frame gets per-channel contexts of its own: its statistics are the
    # latents' absolute values, unlike the small prediction residuals of later frames.
    ctx[0] = chan
    ctx[1:] = C + base
    return ctx, C + g


def encode_latent_indices(k: np.ndarray, modes: Iterable[int]) -> tuple[int, int, bytes]:
    """Best (prediction mode, context granularity, block) for indices ``k`` [n, L, C]."""
    n, L, C = k.shape
    best: tuple[int, int, bytes] | None = None
    grans = (GRAN_CHANNEL,) if L == 1 else (GRAN_CHANNEL, GRAN_ELEMENT)
    for mode in modes:
        s = predict(k, mode)
        if mode and s.size and np.abs(s).max() >= 1 << 31:
            continue  # order-2 residuals of huge indices can leave int32; intra always fits
        for gran in grans:
            ctx, n_ctx = latent_contexts(n, L, C, mode, gran)
            blob = encode_ints(s, ctx, n_ctx)
            if best is None or len(blob) < len(best[2]):
                best = (mode, gran, blob)
    if best is None:  # every requested predictor overflowed: fall back to intra
        return encode_latent_indices(k, (0,))
    return best


def decode_latent_indices(r: ByteReader, n: int, L: int, C: int, mode: int, gran: int) -> np.ndarray:
    """Read the ``[n, L, C]`` indices a block coded with ``mode`` and ``gran`` holds."""
    if mode not in PRED_NAMES or gran not in (GRAN_CHANNEL, GRAN_ELEMENT):
        raise StreamError(f"{r.what}: unknown latent coding mode")
    ctx, n_ctx = latent_contexts(n, L, C, mode, gran)
    s = decode_ints(r, n * L * C, ctx, n_ctx).reshape(n, L, C)
    return unpredict(s, mode)
