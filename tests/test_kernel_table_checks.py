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


def test_with_merged_rules_only_the_rules_a_call_reads_are_checked():
    t = spatial.traversal_for(_kuhn_cube(4)).tables
    held = t.ctuple()
    assert held[5] is not None
    rng = np.random.default_rng(3)
    y = np.cumsum(rng.integers(-30, 31, (3, t.n_vertices, 3)), axis=0).astype(np.int64)
    want_cost = kernels._ckernel.grid_cost(y, 3, held, 1, 1)
    want_blob = kernels._ckernel.code_chunk(True, y, 3, held, 0, 2, 2, None, True, 1)
    q = np.diff(t.pptr)
    merged_at = int(np.flatnonzero(q >= 16)[0])  # merged (MERGE_MIN_RULES is 8)
    plain_at = int(np.flatnonzero((q > 0) & (q < 8))[0])  # no merged rules: its rules are read
    for at, read in ((merged_at, False), (plain_at, True)):
        broken = t.pidx.copy()
        broken[3 * t.pptr[at] + 1] = t.n_vertices + 5
        with_rules = (t.order, t.mptr, t.midx, t.pptr, broken, held[5])
        if read:
            with pytest.raises(ValueError, match="tables"):
                kernels._ckernel.grid_cost(y, 3, with_rules, 1, 1)
            with pytest.raises(ValueError, match="tables"):
                kernels._ckernel.code_chunk(True, y, 3, with_rules, 0, 2, 2, None, True, 1)
        else:  # the merged rules are read instead (built from the checked tables): the same results
            assert kernels._ckernel.grid_cost(y, 3, with_rules, 1, 1) == want_cost
            assert kernels._ckernel.code_chunk(True, y, 3, with_rules, 0, 2, 2, None, True, 1) == want_blob
        five = (t.order, t.mptr, t.midx, t.pptr, broken)
        for without in (five, five + (None,)):
            with pytest.raises(ValueError, match="tables"):  # no merged rules: every rule is checked
                kernels._ckernel.grid_cost(y, 3, without, 1, 1)
        with pytest.raises(ValueError, match="tables"):
            kernels._ckernel.merged_rules((t.order, t.mptr, t.midx, t.pptr, broken))
