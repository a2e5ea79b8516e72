"""kernels.temporal_field: a chunk's grid differenced in time by the compiled pass gives
quantize.predict's values bit for bit (int64 wrapping included) for the kernel's three orders
and every chunk length, residual._grid_field uses it, and the pure path, other modes and other
arrays fall back to predict."""

from __future__ import annotations

import numpy as np
import pytest

from vcm.codec import kernels, residual
from vcm.codec.quantize import PRED_NONE, predict

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


def _grid(n: int, V: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.integers(-1000, 1000, (n, V, 3), dtype=np.int64)
    if n > 1:  # values whose order-3 sums wrap in int64, as numpy's do
        q[1, 0] = [2**62, -(2**63), 2**63 - 1]
        q[-1, -1] = [-(2**62), 2**63 - 1, -(2**63)]
    return q


@pytest.mark.parametrize("n", [1, 2, 3, 4, 9])
@pytest.mark.parametrize("tmode", [1, 2, 3])
def test_the_compiled_field_is_predicts(n, tmode):
    q = _grid(n, 37, seed=10 * n + tmode)
    want = predict(q, tmode)
    got = kernels.temporal_field(q, tmode)
    assert got is not None and got.dtype == np.int64 and got.shape == q.shape
    assert np.array_equal(got, want)
    assert np.array_equal(q, _grid(n, 37, seed=10 * n + tmode))  # the grid is left as it was


def test_a_slice_of_frames_and_the_grid_field():
    q = np.random.default_rng(3).integers(-500, 500, (12, 20, 3), dtype=np.int64)
    for tmode in (1, 2, 3):
        assert np.array_equal(kernels.temporal_field(q[4:9], tmode), predict(q[4:9], tmode))
        assert np.array_equal(residual._grid_field(q, tmode), predict(q, tmode))


def test_other_arrays_modes_and_the_pure_path_go_to_predict(monkeypatch):
    q = _grid(5, 8, seed=1)
    assert kernels.temporal_field(q, PRED_NONE) is None
    assert kernels.temporal_field(q[:, ::2], 2) is None
    assert kernels.temporal_field(q.astype(np.int32), 2) is None
    assert kernels.temporal_field(q[:0], 1) is None
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert kernels.temporal_field(q, 3) is None
    small = q % 1000  # within the kernel's range
    assert np.array_equal(residual._grid_field(small, 3), predict(small, 3))


def test_the_grid_field_still_refuses_out_of_range_indices():
    q = np.zeros((3, 4, 3), np.int64)
    q[2, 1, 0] = residual._KERNEL_MAX_INDEX
    with pytest.raises(Exception, match="out of range"):
        residual._grid_field(q, 1)
