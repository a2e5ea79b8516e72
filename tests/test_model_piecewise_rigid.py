"""The piecewise-rigid start (vcm.models.piecewise_rigid, issue 18.3): latent values of its
own (a rotation and a shift per region) reproduce and extrapolate part motion that a PCA of the
same size cannot."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import grid_positions, grid_topology

from vcm.models.normalisation import matrix_from_rotvec
from vcm.models.piecewise_rigid import PiecewiseRigid, region_weights

NX, NY = 15, 4


def _parts(n_frames: int, seed: int):
    """Three thirds of a strip, each moved by its own random rotation and shift."""
    base = grid_positions(NX, NY, spacing=1 / NX).astype(np.float64)
    topo = grid_topology(NX, NY)
    sources = [NY // 2 * NX + 2, NY // 2 * NX + 7, NY // 2 * NX + 12]
    owner, weights = region_weights(topo.n_vertices, topo.edges(), sources, width=1e-3)
    rng = np.random.default_rng(seed)
    frames = np.empty((n_frames, *base.shape))
    for t in range(n_frames):
        for r in range(3):
            rot = matrix_from_rotvec(rng.normal(scale=0.6, size=(1, 3)))[0]
            sel = owner == r
            c = base[sel].mean(0)
            frames[t, sel] = (base[sel] - c) @ rot.T + c + rng.normal(scale=0.1, size=3)
    return base, owner, weights, frames


def test_regions_cover_the_mesh_and_weights_sum_to_one():
    base, owner, weights, _ = _parts(1, 0)
    assert weights.shape == (3, len(base)) and set(owner.tolist()) == {0, 1, 2}
    assert np.allclose(weights.sum(0), 1)
    with pytest.raises(ValueError, match="width"):
        region_weights(4, np.array([[0, 1], [1, 2], [2, 3]]), [0], width=0)


def test_part_motion_is_coded_exactly_and_extrapolates_where_pca_cannot():
    base, owner, weights, frames = _parts(14, 1)
    train, test = frames[:8], frames[8:]
    model = PiecewiseRigid.fit(train, base, owner, weights, components=0)
    assert model.code_size == 18
    codes = model.encode(test)
    assert codes.shape == (6, 18)
    assert np.abs(model.decode(codes) - test).max() < 1e-6
    # A PCA of the training frames with as many values cannot reach the unseen rotations.
    flat = train.reshape(len(train), -1)
    mean = flat.mean(0)
    basis = np.linalg.svd(flat - mean, full_matrices=False)[2][:18]
    y = test.reshape(len(test), -1) - mean
    pca_err = np.abs((y @ basis.T) @ basis + mean - test.reshape(len(test), -1)).mean()
    assert pca_err > 0.01


def test_pca_of_the_unskinned_offsets_carries_the_rest():
    base, owner, _, frames = _parts(10, 2)
    _, soft = region_weights(len(base), grid_topology(NX, NY).edges(),
                             [NY // 2 * NX + 2, NY // 2 * NX + 7, NY // 2 * NX + 12], width=0.5)
    bumped = frames + 0.02 * np.sin(7 * base[None, :, :1] + np.arange(10)[:, None, None])
    maps_only = PiecewiseRigid.fit(bumped, base, owner, soft, components=0)
    full = PiecewiseRigid.fit(bumped, base, owner, soft, components=9)
    err0 = np.abs(maps_only.decode(maps_only.encode(bumped)) - bumped).mean()
    err9 = np.abs(full.decode(full.encode(bumped)) - bumped).mean()
    assert err9 < 1e-6 < err0
    with pytest.raises(ValueError, match="codes must be"):
        full.decode(np.zeros((2, 5)))
