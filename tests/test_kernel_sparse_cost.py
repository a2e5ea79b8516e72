"""The compiled size proxy's sparse rows (docs/kernels.md, "Work only where the values are"): a
row with few nonzero vertices gives the costs of the dense sum and of the pure reference on every
mesh (merged tetrahedral rules included), at any stride, either side of the sparse / dense
threshold, with values near the 63-bit fast path's edges, and mixed with dense rows in one call
and on the proxy's threads."""

from __future__ import annotations

import numpy as np
import pytest
from test_kernels import MESHES
from test_kernels_v4 import _kuhn_cube

from vcm.codec import kernels, spatial
from vcm.codec.kernels import reference

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


def _sparse_rows(V: int, n: int, nonzero: int, seed: int, big: bool = False) -> np.ndarray:
    """``n`` rows of ``V`` x 3 with ``nonzero`` vertices set in each (one axis or all three);
    ``big``: values near the kernel's 63-bit fast path's edges, so a wrong shortcut shows."""
    rng = np.random.default_rng(seed)
    y = np.zeros((n, V, 3), np.int64)
    for t in range(n):
        for v in rng.choice(V, size=min(nonzero, V), replace=False):
            axes = [int(rng.integers(3))] if rng.random() < 0.5 else [0, 1, 2]
            hi = 1 << 45 if big else 50
            y[t, v, axes] = rng.integers(-hi, hi, len(axes))
    return y


@pytest.mark.parametrize("mesh", [*MESHES, "kuhn"])
def test_sparse_rows_give_the_reference_costs(mesh):
    topo = _kuhn_cube(3) if mesh == "kuhn" else MESHES[mesh]
    t = spatial.traversal_for(topo).tables
    V = t.n_vertices
    # 0 nonzero (an all-zero row), 1, a few, and around a quarter / half of V (either side of
    # where the kernel switches to the dense sum, which depends on the mesh's reads per position)
    for k, nonzero in enumerate(sorted({0, 1, 2, max(1, V // 10), max(1, V // 5), V // 4, V // 2, V})):
        for big in (False, True):
            y = _sparse_rows(V, 3, nonzero, seed=10 * k + big, big=big)
            want = reference.grid_cost(y, t.astuple())
            assert kernels.grid_cost(y, t) == want, (mesh, nonzero, big)
            for stride in (2, 3):
                got = kernels._ckernel.grid_cost(y, 3, t.ctuple(), 1, stride)
                assert got == reference.grid_cost(y, t.astuple(), stride, kernels.COST_BLOCK)


def test_sparse_and_dense_rows_mixed_in_one_call_and_on_threads():
    t = spatial.traversal_for(_kuhn_cube(4)).tables
    V = t.n_vertices
    rows = [_sparse_rows(V, 1, nz, seed=s)[0] for s, nz in enumerate((0, 3, V, 1, V // 3, 0))]
    y = np.ascontiguousarray(np.stack(rows))
    want = reference.grid_cost(y, t.astuple())
    assert kernels.grid_cost(y, t) == want
    assert kernels._ckernel.grid_cost(y, len(y), t.ctuple(), 3, 1) == want  # split over threads
    # every row alone adds up to the whole
    parts = [kernels.grid_cost(y[i:i + 1], t) for i in range(len(y))]
    assert tuple(map(sum, zip(*parts, strict=True))) == want
    # an all-zero row costs one bit per value under every weight
    assert kernels.grid_cost(np.zeros((2, V, 3), np.int64), t) == (6 * V,) * 4
