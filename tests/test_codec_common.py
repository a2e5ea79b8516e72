"""Shared helpers for the codec tests (no tests here): a small synthetic animated mesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def wave_sequence(n_frames: int = 96, nx: int = 24, ny: int = 16, seed: int = 0) -> np.ndarray:
    """A flag-like sheet [T, nx*ny, 3]: travelling waves plus a little noise (float32)."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    t = np.arange(n_frames)[:, None] / 24.0
    z = 0.1 * np.sin(6 * u - 2.0 * t) * u + 0.05 * np.cos(4 * v + 1.3 * t) * u
    x = u + 0.02 * np.sin(3 * v + t)
    y = v + 0.01 * np.cos(5 * u - 0.7 * t)
    p = np.stack([np.broadcast_to(x, z.shape), np.broadcast_to(y, z.shape), z], axis=-1)
    p = p + rng.normal(0, 2e-4, p.shape)
    return p.astype(np.float32)


def grid_faces(nx: int = 24, ny: int = 16) -> np.ndarray:
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    return np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    ).astype(np.int32)


def compress_with(frames, encode, decode, out, *, topology_hash, model_hash, n_vertices, latent_shape,
                  embedded_model=None, keep_reconstruction=False, progress=False, **params):
    """:func:`vcm.codec.compress` with a model given as two callables and its identity (the
    shape most codec tests use); ``params`` are :class:`vcm.codec.CodecParams` fields."""
    from vcm.codec import CallableModel, CodecParams, compress

    model = CallableModel(encode, decode, latent_shape, model_hash, topology_hash, n_vertices=n_vertices)
    return compress(frames, model, out, CodecParams(**params), embedded_model=embedded_model,
                    keep_reconstruction=keep_reconstruction, progress=progress)
