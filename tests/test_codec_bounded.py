"""Error-bounded mode: every decoded coordinate of every frame within E of the input."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import DATA, compress_with, wave_sequence

from vcm.codec import open_stream
from vcm.codec.pca import PCAModel
from vcm.codec.residual import quantise_residual
from vcm.errors import InputError, StreamError


def _run(seq, model, path, **kw):
    return compress_with(
        seq,
        model.encode,
        model.decode,
        path,
        topology_hash=bytes(32),
        model_hash=model.model_hash,
        n_vertices=seq.shape[1],
        latent_shape=model.latent_shape,
        keep_reconstruction=True,
        **kw,
    )


def _check_bound(out, seq, e):
    err = np.abs(out.astype(np.float64) - seq.astype(np.float64))
    assert err.max() <= e, (err.max(), e)


@pytest.mark.parametrize("e", [1e-2, 1e-3, 1e-4, 3e-6])
def test_bound_every_coordinate(tmp_path, e):
    seq = wave_sequence(n_frames=40)
    model = PCAModel.fit(seq[:20], 6)  # deliberately poor model: large residuals
    p = tmp_path / "b.vcm"
    rep = _run(seq, model, p, max_error=e, chunk_frames=16)
    out = open_stream(p).read(model.decode)
    np.testing.assert_array_equal(out, rep.positions)
    _check_bound(out, seq, e)
    assert rep.max_error <= e and rep.max_error_bound == e
    assert open_stream(p).header.max_error == e


def test_bound_with_given_step_and_temporal_modes(tmp_path):
    seq = wave_sequence(n_frames=40)
    model = PCAModel.fit(seq, 8)
    for temporal in ("off", "on", "auto"):
        p = tmp_path / f"{temporal}.vcm"
        _run(seq, model, p, max_error=5e-4, step=1e-2, temporal=temporal, chunk_frames=16)
        _check_bound(open_stream(p).read(model.decode), seq, 5e-4)


def test_grid_edges_float32():
    # Coordinates sitting exactly half a grid step from the reconstruction, at magnitudes
    # where float32 spacing is coarse: the encoder's fix-up must still hold the bound.
    rng = np.random.default_rng(0)
    e = 1e-3
    rec = (rng.uniform(-300, 300, (4, 500, 3))).astype(np.float32)
    x = (rec.astype(np.float64) + e * rng.choice([-1, 1], rec.shape) * rng.integers(0, 9, rec.shape)).astype(
        np.float32
    )
    q, s, out = quantise_residual(x, rec, e)
    assert s < 2 * e
    _check_bound(out, x, e)
    with pytest.raises(InputError, match="too small"):
        quantise_residual(x, rec, 1e-7)


def test_reconstruction_mismatch_detected(tmp_path):
    seq = wave_sequence(n_frames=20)
    model = PCAModel.fit(seq, 6)
    p = tmp_path / "b.vcm"
    _run(seq, model, p, max_error=1e-3)

    def other_machine(z):
        out = model.decode(z)
        return np.nextafter(out, np.float32(np.inf))  # one-ulp difference, like another build

    with pytest.raises(StreamError, match="cannot be guaranteed on this machine"):
        open_stream(p).read(other_machine)
    with pytest.warns(UserWarning, match="reconstruction differs"):
        out = open_stream(p).read(other_machine, on_mismatch="warn")
    # The residual is additive, so the bound degrades only by the reconstruction difference.
    _check_bound(out, seq, 1e-3 + 1e-4)


def test_bound_on_cloth(tmp_path):
    path = DATA / "warp-cloth-bunny" / "cloth_euler_300.npz"
    if not path.exists():
        pytest.skip("shared data not available")
    with np.load(path) as z:
        seq = z["positions"][::4].astype(np.float32)
    model = PCAModel.fit(seq[: int(0.8 * len(seq))], 16)
    test = seq[int(0.8 * len(seq)) :]
    for e in (1e-2, 1e-3):
        p = tmp_path / "c.vcm"
        _run(test, model, p, max_error=e)
        _check_bound(open_stream(p).read(model.decode), test, e)
