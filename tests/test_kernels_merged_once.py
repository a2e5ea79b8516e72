"""kernels.KernelTables.ctuple: a tetrahedral mesh's merged parallelogram rules are built once
(``_ckernel.merged_rules``) and handed to every compiled call; the costs, bytes and decoded values
are those of the per-call build and of the reference, a triangle mesh has none, a capsule of
other tables is ignored, and the tables still pickle."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from test_kernels import MESHES
from test_kernels_v4 import _kuhn_cube

from vcm.codec import kernels, residual, spatial
from vcm.codec.kernels import reference

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


def _field(t: kernels.KernelTables, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = np.cumsum(rng.integers(-40, 41, (n, t.n_vertices, 3)), axis=0).astype(np.int64)
    return residual.predict(q, 1)


def test_the_built_once_rules_give_the_per_call_costs_and_bytes():
    t = spatial.traversal_for(_kuhn_cube()).tables
    held = t.ctuple()
    assert len(held) == 6 and held[5] is not None and t.ctuple()[5] is held[5]  # built once, kept
    y = _field(t, 4, seed=2)
    per_call = t.astuple()  # five items: the call builds the merged rules itself
    for stride in (1, 2):
        want = kernels._ckernel.grid_cost(y, 4, per_call, 1, stride)
        assert kernels._ckernel.grid_cost(y, 4, held, 1, stride) == want
        assert kernels.grid_cost(y, t, stride) == want
    assert kernels.grid_cost(y, t) == reference.grid_cost(y, per_call)
    for split in (False, True):
        blob = kernels.encode_grid(y, t, 2, 1, split=split)
        assert blob == kernels._ckernel.code_chunk(True, y, 4, per_call, 0, 2, 1, None, split, 1)
        assert blob == reference.encode_grid(y, per_call, 2, 1, split)
        assert np.array_equal(kernels.decode_grid(blob, 4, t, 2, 1, split=split), y)
        X = np.cumsum(_field(t, 3, seed=5), axis=0).astype(np.float64) * 0.37
        lblob, xh = kernels.encode_loop(X, t, 16, 1, 2, split=split)
        ref_blob, ref_xh = reference.encode_loop(X, per_call, 16, 1, 2, split)
        assert lblob == ref_blob and np.array_equal(xh, ref_xh)
        assert np.array_equal(kernels.decode_loop(lblob, 3, t, 16, 1, 2, split=split), xh)


def test_a_triangle_mesh_has_no_merged_rules_and_other_tables_ignore_a_capsule():
    tri = spatial.traversal_for(MESHES["triangle"]).tables
    assert kernels._ckernel.merged_rules(tri.astuple()) is None and tri.ctuple()[5] is None
    cube = spatial.traversal_for(_kuhn_cube()).tables
    small = spatial.traversal_for(_kuhn_cube(3)).tables
    y = _field(small, 3, seed=7)
    foreign = small.astuple() + (cube.ctuple()[5],)  # another mesh's rules: not used
    want = kernels._ckernel.grid_cost(y, 3, small.astuple(), 1, 1)
    assert kernels._ckernel.grid_cost(y, 3, foreign, 1, 1) == want
    assert kernels._ckernel.grid_cost(y, 3, small.astuple() + ("not a capsule",), 1, 1) == want
    with pytest.raises(TypeError):
        kernels._ckernel.grid_cost(y, 3, small.astuple() + (None, None), 1, 1)


def test_the_tables_pickle_without_the_capsule():
    t = spatial.traversal_for(_kuhn_cube()).tables
    t.ctuple()
    back = pickle.loads(pickle.dumps(t))
    assert all(np.array_equal(a, b) for a, b in zip(back.astuple(), t.astuple(), strict=True))
    assert "_merged" not in back.__dict__ and back.ctuple()[5] is not None
