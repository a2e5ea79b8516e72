"""What the correction is trained against (issue 18.3): out-of-fold reconstructions of the
training frames (vcm.models.out_of_fold), the open decoder gate, and the trainer options that
use them (TrainSettings.correction_target / folds / open_gate)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import grid_positions, grid_topology

from vcm.models.out_of_fold import out_of_fold_reconstruction
from vcm.models.settings import TrainSettings

NX, NY = 12, 10
CFG = dict(channels=[8, 16], latent_channels=6, target_latent_vertices=4)


def _frames(n: int = 30) -> np.ndarray:
    """A bump circling the grid: more components than a small latent holds, and each contiguous
    block of frames has bump positions the other blocks lack."""
    base = grid_positions(NX, NY, spacing=1 / NX)
    t = np.arange(n, dtype=np.float32)[:, None]
    f = np.repeat(base[None], n, 0)
    cx, cy = 0.5 + 0.3 * np.cos(t / 4), 0.45 + 0.3 * np.sin(t / 4)
    f[:, :, 2] = 0.1 * np.exp(-120 * ((base[None, :, 0] - cx) ** 2 + (base[None, :, 1] - cy) ** 2))
    return f


def test_out_of_fold_reproduces_what_the_other_folds_span():
    rng = np.random.default_rng(0)
    basis = rng.normal(size=(3, 40 * 3))
    frames = (rng.normal(size=(20, 3)) @ basis).reshape(20, 40, 3) + 0.5
    rec = out_of_fold_reconstruction(frames, components=3, folds=4)
    assert rec.shape == frames.shape and rec.dtype == np.float32
    # Every fold's complement spans the same 3-dimensional space: nothing is lost.
    assert np.abs(rec - frames).max() < 1e-4


def test_out_of_fold_misses_what_only_its_fold_has():
    frames = _frames(30).astype(np.float64)
    x = frames - frames.mean(0)
    k = 12  # fewer components than the circling bump needs
    rec = out_of_fold_reconstruction(x, components=k, folds=5)
    flat = x.reshape(len(x), -1)
    vt = np.linalg.svd(flat - flat.mean(0), full_matrices=False)[2][:k]
    in_sample = ((flat - flat.mean(0)) @ vt.T) @ vt + flat.mean(0)
    err_in = np.abs(in_sample - flat).mean()
    err_oof = np.abs(rec.reshape(len(x), -1) - flat).mean()
    # The out-of-fold residual is what the start leaves on frames it did not see: larger.
    assert err_oof > 2 * err_in > 0


def test_out_of_fold_with_nothing_to_leave_out_returns_the_frames():
    f = _frames(1)
    assert np.array_equal(out_of_fold_reconstruction(f, 4, 5), f.astype(np.float32))


def test_settings_check_the_correction_options():
    assert TrainSettings().correction_target == "in_sample"
    assert TrainSettings(correction_target="out_of_fold", folds=3).folds == 3
    with pytest.raises(ValueError, match="correction_target"):
        TrainSettings(correction_target="future")
    with pytest.raises(ValueError, match="folds"):
        TrainSettings(folds=1)


def _trainer(**overrides):
    pytest.importorskip("torch")
    from vcm.models.config import ModelConfig
    from vcm.models.training import Trainer

    return Trainer(_frames(30), grid_topology(NX, NY), ModelConfig(**CFG), **overrides)


def test_open_gate_starts_exactly_at_the_linear_path():
    torch = pytest.importorskip("torch")
    closed, opened = _trainer(), _trainer(open_gate=True)
    assert float(opened.model.gate_dec.detach()) == 1.0 and float(closed.model.gate_dec.detach()) == 0.0
    with torch.no_grad():
        a, b = closed.model(closed.x), opened.model(opened.x)
    assert torch.equal(a, b)


def test_out_of_fold_target_feeds_the_decoder_other_codes():
    torch = pytest.importorskip("torch")
    tr = _trainer(correction_target="out_of_fold", folds=3)
    plain = _trainer()
    assert plain._lin_in is None and tr._lin_in is not None
    idx = torch.as_tensor(tr.train_idx)
    # The training frames get the codes of a start that did not see them; validation frames
    # keep their own (they are only evaluated, as unseen frames are).
    assert float((tr._lin_in[idx] - tr.x[idx]).abs().max()) > 1e-3
    assert torch.equal(tr._lin_in[torch.as_tensor(tr.val_idx)], tr.x[torch.as_tensor(tr.val_idx)])
    with torch.no_grad():
        xb = tr.x[idx[:4]]
        assert not torch.equal(tr.model.encode(xb, tr._lin_in[idx[:4]]), tr.model.encode(xb))


@pytest.mark.slow
def test_out_of_fold_training_keeps_the_start_unless_validation_says_otherwise(tmp_path):
    from vcm.errors import InputError

    tr = _trainer(correction_target="out_of_fold", folds=3, open_gate=True, seed=1)
    tr.fit(epochs=3, progress=False, checkpoint=tmp_path / "c.ckpt")
    assert tr.epoch == 3 and len(tr.history.rows) == 3
    b = tr.bundle()
    assert b.metadata["training"]["correction_target"] == "out_of_fold"
    # The block validation decides: either the start (gates 0, refitted) or a correction that
    # beat it by the margin on the validation frames.
    model = tr.best_model()
    assert model.correction_is_off() != tr.correction_kept()
    # A checkpoint of one target does not resume a run of the other.
    other = _trainer(folds=3, open_gate=True, seed=1)
    with pytest.raises(InputError, match="other frames or another config"):
        other.load_checkpoint(tmp_path / "c.ckpt")
