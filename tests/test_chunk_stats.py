"""encoder._chunk_stats: the compiled one-pass error statistics and bounds of a decoded chunk give
the numbers of the numpy passes (encoder._error_stats, blocks.column_bounds) bit for bit, in one
slice of frames or several, and the pure path falls back to those passes."""

from __future__ import annotations

import numpy as np
import pytest

from vcm.codec import encoder, kernels
from vcm.codec.blocks import column_bounds

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


def _chunk(n: int, V: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 10, (n, V, 3)).astype(np.float32)
    x[0, 0] = [-0.0, 0.0, 3.5]
    out = (x + rng.normal(0, 1e-3, x.shape)).astype(np.float32)
    out[-1, -1] = x[-1, -1]  # some exact values
    return out, x


@pytest.mark.parametrize(("n", "V"), [(1, 1), (3, 50), (7, 200_000)])  # the last: three slices
def test_compiled_stats_equal_the_numpy_passes(n, V, monkeypatch):
    out, x = _chunk(n, V, seed=n)
    want = (*encoder._error_stats(out, x), *column_bounds(x))
    got = encoder._chunk_stats(out, x)
    assert got[0] == want[0] and got[1] == want[1]
    assert np.array_equal(got[2], want[2]) and np.array_equal(got[3], want[3])
    assert got[2].dtype == np.float32
    monkeypatch.setenv("VCM_KERNELS", "python")
    pure = encoder._chunk_stats(out, x)
    assert pure[:2] == want[:2] and np.array_equal(pure[2], want[2])


def test_arrays_the_pass_does_not_take_go_to_numpy():
    out, x = _chunk(2, 10, seed=5)
    norms = np.empty(20, np.float64)
    assert kernels.error_stats(out.astype(np.float64), x, norms) is None
    assert kernels.error_stats(out[:, ::2], x[:, ::2], norms[:10]) is None
    assert kernels.error_stats(out, x, norms[:5]) is None
    want = (*encoder._error_stats(out[:, ::2], x[:, ::2]), *column_bounds(x[:, ::2]))
    got = encoder._chunk_stats(out[:, ::2], x[:, ::2])
    assert got[:2] == want[:2] and np.array_equal(got[3], want[3])


def test_the_kernel_refuses_mismatched_buffers():
    out, x = _chunk(1, 4, seed=1)
    with pytest.raises(ValueError):
        kernels._ckernel.error_stats(out, x, np.empty(3, np.float64))
