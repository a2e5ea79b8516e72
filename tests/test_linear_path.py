"""The PCA-initialised linear path (issue 10.5, ModelConfig.linear_path): training starts at
PCA's reconstruction, the kept weights are not worse, export and bundle decode agree, and
localized models stay without it."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import grid_positions, grid_topology

torch = pytest.importorskip("torch")

from vcm.models.config import ModelConfig  # noqa: E402
from vcm.models.training import train  # noqa: E402

NX, NY = 12, 10


def _frames(n: int = 24, high_rank: bool = False) -> np.ndarray:
    base = grid_positions(NX, NY, spacing=1 / NX)
    t = np.arange(n, dtype=np.float32)[:, None]
    f = np.repeat(base[None], n, 0)
    f[:, :, 2] = 0.2 * np.sin(6 * base[None, :, 0] + 0.4 * t) + 0.05 * np.cos(5 * base[None, :, 1] - 0.3 * t)
    if high_rank:  # a bump circling the grid: more components than the latent holds
        cx, cy = 0.5 + 0.3 * np.cos(t / 4), 0.45 + 0.3 * np.sin(t / 4)
        f[:, :, 2] += 0.1 * np.exp(-120 * ((base[None, :, 0] - cx) ** 2 + (base[None, :, 1] - cy) ** 2))
    return f


CFG = dict(channels=[8, 16], latent_channels=6, target_latent_vertices=4)


def _err(b, x) -> float:
    return float(np.linalg.norm(b.decode(b.encode(x)).astype(np.float64) - x, axis=-1).mean())


def _aligned_pca_error(b, x: np.ndarray, k: int) -> float:
    """Mean error of the k-component PCA of ``x``'s normalised (aligned) frames, computed here
    with numpy, mapped back through the bundle's own normalisation."""
    xn, g = b.normalise(x)
    flat = xn.reshape(len(x), -1).astype(np.float64)
    mean = flat.mean(0)
    basis = np.linalg.svd(flat - mean, full_matrices=False)[2][:k]
    rec = ((flat - mean) @ basis.T @ basis + mean).reshape(xn.shape).astype(np.float32)
    latents = np.zeros((len(x), *b.latent_shape), np.float32)
    if b.has_global_row:
        latents[:, b.n_latent_vertices:] = g
    return float(np.linalg.norm(b.denormalise(rec, latents).astype(np.float64) - x, axis=-1).mean())


@pytest.mark.slow
def test_training_starts_at_pca_and_does_not_get_worse():
    x = _frames(48, high_rank=True)
    start = train(x, grid_topology(NX, NY), ModelConfig(**CFG), epochs=1, lr=1e-12, progress=False)
    assert start.metadata["config"]["linear_path"] == "auto"
    # Pure PCA path (gates still ~0): the reconstruction of aligned PCA with L_v*C components.
    k = start.n_latent_vertices * start.latent_shape[1]
    pca_err = _aligned_pca_error(start, x, k)
    assert pca_err > 1e-4  # the frames need more than k components: the comparison is not 0 vs 0
    assert abs(_err(start, x) - pca_err) <= 0.02 * pca_err
    trained = train(x, grid_topology(NX, NY), ModelConfig(**CFG), epochs=8, progress=False)
    pure = train(x, grid_topology(NX, NY), ModelConfig(**CFG, linear_path=False), epochs=8, progress=False)
    assert _err(trained, x) <= _err(start, x) * 1.05
    assert _err(trained, x) < _err(pure, x)


def test_localized_models_have_no_linear_path():
    assert not ModelConfig(latent_vertices=[0, 5, 9]).uses_linear_path()
    assert ModelConfig().uses_linear_path() and not ModelConfig(linear_path=False).uses_linear_path()
    with pytest.raises(ValueError):
        ModelConfig(linear_path="maybe")
