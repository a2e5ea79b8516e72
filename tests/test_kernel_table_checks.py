"""The traversal tables' index checks, vectorised (docs/kernels.md, "Work only where the values
are"): an index out of range anywhere in the neighbour or rule tables (a vector lane at either
end, the middle, the scalar tail) is still refused before any loop reads it."""

from __future__ import annotations

import numpy as np
import pytest
from test_kernels_v4 import _kuhn_cube

from vcm.codec import kernels, spatial

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


@pytest.mark.parametrize("where", ["midx", "pidx"])
def test_an_index_out_of_range_is_refused_wherever_it_is(where):
    t = spatial.traversal_for(_kuhn_cube(3)).tables
    y = np.zeros((1, t.n_vertices, 3), np.int64)
    arr = getattr(t, where)
    n = len(arr)
    assert n > 20
    # the vector part's first and last lanes, the middle, and the scalar tail (n % 8 entries)
    for pos in sorted({0, 3, 7, 8, n // 2, n - 8 - n % 8, n - 1 - n % 8, n - 1}):
        for bad in (t.n_vertices, -1, np.iinfo(np.int32).max, np.iinfo(np.int32).min):
            broken = arr.copy()
            broken[pos] = bad
            fields = {k: getattr(t, k) for k in ("order", "mptr", "midx", "pptr", "pidx")}
            fields[where] = broken
            tab = kernels.KernelTables(**fields)
            with pytest.raises(ValueError, match="tables"):
                kernels.grid_cost(y, tab)
            with pytest.raises(ValueError, match="tables"):
                kernels.encode_grid(y, tab, 0, 0)
