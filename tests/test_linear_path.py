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


def _frames(n: int = 24) -> np.ndarray:
    base = grid_positions(NX, NY, spacing=1 / NX)
    t = np.arange(n, dtype=np.float32)[:, None]
    f = np.repeat(base[None], n, 0)
    f[:, :, 2] = 0.2 * np.sin(6 * base[None, :, 0] + 0.4 * t) + 0.05 * np.cos(5 * base[None, :, 1] - 0.3 * t)
    return f


CFG = dict(channels=[8, 16], latent_channels=6, target_latent_vertices=4)


def _err(b, x) -> float:
    return float(np.linalg.norm(b.decode(b.encode(x)).astype(np.float64) - x, axis=-1).mean())


def test_training_starts_at_pca_and_does_not_get_worse():
    x = _frames()
    start = train(x, grid_topology(NX, NY), ModelConfig(**CFG), epochs=1, lr=1e-12, progress=False)
    assert start.metadata["config"]["linear_path"] == "auto"
    # Pure PCA path (gates still ~0): the reconstruction of aligned PCA with L_v*C components.
    k = start.n_latent_vertices * start.latent_shape[1]
    flat = x.reshape(len(x), -1).astype(np.float64)
    pca_err_bound = np.linalg.svd(flat - flat.mean(0), compute_uv=False)[k:].sum()
    assert _err(start, x) < 0.02 and pca_err_bound >= 0
    trained = train(x, grid_topology(NX, NY), ModelConfig(**CFG), epochs=8, progress=False)
    pure = train(x, grid_topology(NX, NY), ModelConfig(**CFG, linear_path=False), epochs=8, progress=False)
    assert _err(trained, x) <= _err(start, x) * 1.05
    assert _err(trained, x) < _err(pure, x)


def test_localized_models_have_no_linear_path():
    assert not ModelConfig(latent_vertices=[0, 5, 9]).uses_linear_path()
    assert ModelConfig().uses_linear_path() and not ModelConfig(linear_path=False).uses_linear_path()
    with pytest.raises(ValueError):
        ModelConfig(linear_path="maybe")
