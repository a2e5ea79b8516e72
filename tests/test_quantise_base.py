"""kernels.quantise_f32 over a base (a reference chunk's decoded frames): the compiled pass gives
residual._quantise_at's numpy indices and output bit for bit, and the bound holds; values that no
index brings within the bound are counted."""

from __future__ import annotations

import numpy as np
import pytest

from vcm.codec import kernels, residual

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


def _numpy(x, rec, s, E, monkeypatch):
    with monkeypatch.context() as m:
        m.setenv("VCM_KERNELS", "python")
        return residual._quantise_at(x, rec, s, E)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_quantisation_over_a_base_equals_numpy(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 50, (3, 400, 3)).astype(np.float32)
    rec = (x + rng.normal(0, 0.5, x.shape)).astype(np.float32)
    rec[0, :10] = x[0, :10]  # zero residuals
    E = 1e-4
    s = residual.residual_step(x, rec, E)
    want = _numpy(x, rec, s, E, monkeypatch)
    q_in, out_in = np.empty(x.shape, np.int64), np.empty(x.shape, np.float32)
    got = residual._quantise_at(x, rec, s, E, q_in, out_in)
    assert got[0] is q_in and got[1] is out_in  # written in place
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert np.abs(got[1].astype(np.float64) - x).max() <= E
    plain = kernels.quantise_f32(x, s, E)
    assert not np.array_equal(plain[0], got[0])  # the base is used


def test_a_base_of_another_shape_or_dtype_goes_to_numpy():
    x = np.zeros((2, 5, 3), np.float32)
    assert kernels.quantise_f32(x, 1e-3, 5e-4, rec=np.zeros((2, 5, 3), np.float64)) is None
    assert kernels.quantise_f32(x, 1e-3, 5e-4, rec=np.zeros((1, 5, 3), np.float32)) is None
    with pytest.raises(ValueError):
        kernels._ckernel.quantise_f32(x, 1e-3, 5e-4, np.empty(30, np.int64), np.empty(30, np.float32),
                                      np.zeros(29, np.float32))


def test_unreachable_values_are_counted_over_a_base():
    rec = np.full((1, 4, 3), 3.0, np.float32)
    x = rec + np.float32(0.5)  # half a step from every index: no index within E = 0.1
    q, out, bad = kernels.quantise_f32(x, 1.0, 0.1, rec=rec)
    assert bad == x.size
    assert kernels.quantise_f32(x, 1.0, 0.5, rec=rec)[2] == 0
