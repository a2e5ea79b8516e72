"""Training: real improvement, determinism, resume, schedules, and a real-data smoke run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import grid_topology  # noqa: E402

from vcm.formats import Topology  # noqa: E402
from vcm.models import ModelBundle  # noqa: E402
from vcm.models.config import ModelConfig  # noqa: E402
from vcm.models.training import Normalisation, Trainer, schedule_lr, train  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def wave_frames(nx: int = 10, ny: int = 9, t: int = 40, seed: int = 0) -> np.ndarray:
    """A grid deformed by two travelling waves and translated: a low-dimensional sequence."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    base = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    out = []
    for i in range(t):
        a, b = rng.uniform(-0.2, 0.2, 2)
        z = a * np.sin(2 * np.pi * (u.ravel() + i / t)) + b * np.cos(2 * np.pi * v.ravel())
        p = base.copy()
        p[:, 2] = z
        out.append(p + rng.uniform(-0.5, 0.5, 3))
    return np.asarray(out, np.float32)


# The pure network: these tests are about the trainer making a network learn; training with the
# PCA linear path (which starts near the optimum here) is tests/test_linear_path.py's.
SMALL = ModelConfig(channels=[8, 16], latent_channels=6, target_latent_vertices=4, linear_path=False)


@pytest.mark.parametrize("scheme", ["rigid", "centroid", "none"])
def test_normalisation_round_trip(scheme):
    p = wave_frames()
    norm = Normalisation.fit(p, scheme)
    x, g = norm.forward(p, 6)
    assert g.shape == ((len(p), 1, 6) if scheme != "none" else (len(p), 1, 0))
    assert abs(np.sqrt(np.mean(x.astype(np.float64) ** 2)) - 1.0) < 1e-3  # unit RMS offsets
    assert np.abs(x.mean(0)).max() < 0.05                          # near-zero mean offsets
    np.testing.assert_allclose(norm.inverse(x, g), p, atol=1e-5)


def test_rigid_normalisation_removes_rotation():
    from vcm.models.normalisation import matrix_from_rotvec, rotvec_from_matrix

    rng = np.random.default_rng(1)
    v = rng.normal(size=(20, 3))
    v[0] = [np.pi - 1e-7, 0, 0]
    r = matrix_from_rotvec(v)
    np.testing.assert_allclose(matrix_from_rotvec(rotvec_from_matrix(r)), r, atol=1e-6)
    base = wave_frames(t=1)[0]
    p = np.einsum("vj,tij->tvi", base, r) + rng.normal(size=(20, 1, 3))  # rigid copies
    norm = Normalisation.fit(p, "rigid")
    x, g = norm.forward(p, 6)
    assert np.abs(x).max() * norm.scale < 1e-5       # nothing non-rigid left to learn
    np.testing.assert_allclose(norm.inverse(x, g), p, atol=1e-5)


def test_schedules():
    assert schedule_lr("paper", 1e-4, 0.5, 2) == pytest.approx(1e-4 * 0.81)
    assert schedule_lr("cosine", 1e-3, 0.0, 0) == pytest.approx(1e-4)
    assert schedule_lr("cosine", 1e-3, 0.03, 0) == pytest.approx(1e-3)
    assert schedule_lr("cosine", 1e-3, 1.0, 9) == pytest.approx(1e-5)
    with pytest.raises(ValueError):
        schedule_lr("bogus", 1e-3, 0.0, 0)


@pytest.mark.slow  # trains
def test_training_reduces_validation_error_and_is_deterministic():
    p, topo = wave_frames(), grid_topology(10, 9)
    runs = []
    for _ in range(2):
        tr = Trainer(p, topo, SMALL, val_fraction=0.2, batch_size=8, seed=3)
        tr.fit(epochs=25, progress=False)
        runs.append(tr)
    a, b = runs
    assert a.best_val < 0.35 * a.initial_val, (a.initial_val, a.best_val)
    assert a.best_val == b.best_val
    for (ka, va), (_, vb) in zip(a.best_state.items(), b.best_state.items(), strict=True):
        assert torch.equal(va, vb), ka
    assert set(a.val_idx).isdisjoint(a.train_idx) and len(a.val_idx) == 8


@pytest.mark.slow  # trains
def test_resume_matches_uninterrupted_run(tmp_path):
    p, topo = wave_frames(t=24), grid_topology(10, 9)
    full = Trainer(p, topo, SMALL, batch_size=8, seed=1)
    full.fit(epochs=6, progress=False)
    ck = tmp_path / "ck.pt"
    part = Trainer(p, topo, SMALL, batch_size=8, seed=1)
    part.fit(epochs=6, progress=False, checkpoint=ck, callback=lambda tr: tr.epoch >= 3)
    resumed = Trainer(p, topo, SMALL, batch_size=8, seed=1)
    resumed.load_checkpoint(ck)
    assert resumed.epoch == 3
    resumed.fit(epochs=6, progress=False)
    assert resumed.epoch == 6
    for (k, va), vb in zip(full.model.state_dict().items(),
                           resumed.model.state_dict().values(), strict=True):
        torch.testing.assert_close(va, vb, msg=k)


@pytest.mark.slow  # trains
def test_train_returns_bundle_with_metadata(tmp_path):
    p, topo = wave_frames(t=20), grid_topology(10, 9)
    msgs: list[str] = []
    b = train(p, topo, SMALL, epochs=3, progress=False, log=msgs.append, batch_size=8)
    assert isinstance(b, ModelBundle)
    meta = b.metadata["training"]
    assert meta["epochs"] == 3 and meta["n_frames"] == 20 and len(meta["data_sha256"]) == 64
    assert meta["val_error"] > 0 and b.metadata["config"] == SMALL.to_dict()
    assert msgs and "best validation error" in msgs[-1]
    rec = b.decode(b.encode(p))
    assert rec.shape == p.shape and np.isfinite(rec).all()


def test_mismatched_positions_are_rejected():
    from vcm.errors import TopologyMismatchError

    with pytest.raises(TopologyMismatchError):
        Trainer(np.zeros((4, 7, 3), np.float32), grid_topology(10, 9))


@pytest.mark.slow
def test_real_sequence_short_training():
    path = DATA / "warp-cloth-bunny" / "cloth_euler_300.npz"
    if not path.exists():
        pytest.skip("shared data not available")
    d = np.load(path)
    p = d["positions"][::3]
    topo = Topology(p.shape[1], "triangle", d["faces"])
    tr = Trainer(p, topo, ModelConfig(linear_path=False), seed=0)
    tr.fit(time_budget=40, progress=False)
    assert tr.best_val < 0.5 * tr.initial_val


@pytest.mark.slow  # trains
def test_validation_is_the_last_block_by_default_and_random_on_request():
    p, topo = wave_frames(t=30), grid_topology(10, 9)
    block = Trainer(p, topo, SMALL, val_fraction=0.2, batch_size=8)
    assert block.val_split == "block"
    np.testing.assert_array_equal(block.val_idx, np.arange(24, 30))
    np.testing.assert_array_equal(block.train_idx, np.arange(24))
    rand = Trainer(p, topo, SMALL, val_fraction=0.2, val_split="random", batch_size=8)
    assert len(rand.val_idx) == 6 and not np.array_equal(rand.val_idx, block.val_idx)
    assert set(rand.val_idx).isdisjoint(rand.train_idx)
    with pytest.raises(ValueError):
        Trainer(p, topo, SMALL, val_split="bogus")
    b = train(p, topo, SMALL, epochs=1, progress=False, batch_size=8, val_split="random")
    assert b.metadata["training"]["val_split"] == "random"
