"""The plan's size proxy on a sample of the traversal (kernels.grid_cost's ``stride``) and its
in-place temporal rows: the compiled and pure paths agree, a sample's sums are exact terms of
the whole proxy, and the sample is taken only on chunks past residual._PLAN_VERTEX_ROWS."""

from __future__ import annotations

import numpy as np
import pytest

from vcm.codec import kernels, residual, spatial
from vcm.codec.kernels import reference
from vcm.codec.quantize import predict
from vcm.formats import CellKind, Topology

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


def _strip(nx: int, ny: int) -> Topology:
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    quads = np.stack([a, b, c, d], -1).reshape(-1, 4)
    return Topology(nx * ny, CellKind.TRIANGLE, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))


def _field(V: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = np.linspace(0, 4, V)
    x = np.stack([np.stack([u, np.sin(u + 0.3 * t), 0.2 * t * u], -1) for t in range(n)])
    return np.rint((x + rng.normal(0, 0.05, x.shape)) / 1e-3).astype(np.int64)


TOPO = _strip(20, 14)  # 280 vertices: 5 blocks of kernels.COST_BLOCK


@pytest.mark.parametrize("stride", [1, 2, 3, 5, 1000])
def test_sampled_cost_matches_the_reference_and_sums_exact_terms(stride):
    t = spatial.traversal_for(TOPO).tables
    y = predict(_field(TOPO.n_vertices, 4, seed=stride), 2)
    got = kernels.grid_cost(y, t, stride)
    assert got == reference.grid_cost(y, t.astuple(), stride, kernels.COST_BLOCK)
    # the sample's terms are exact: the blocks left out make up the rest of the whole sum
    whole = kernels.grid_cost(y, t)
    rest = [0, 0, 0, 0]
    for k in range(1, stride):  # blocks k, k + stride, ...: shift the sampled blocks' start
        rest = [a + b for a, b in zip(rest, _cost_of_blocks(y, t, k, stride), strict=True)]
    if stride <= 5:
        assert [a + b for a, b in zip(got, rest, strict=True)] == list(whole)
    assert all(0 < g <= w for g, w in zip(got, whole, strict=True))


def _cost_of_blocks(y, t, first, stride):
    """The proxy over blocks first, first + stride, ... (pure path, positions filtered)."""
    tab = t.astuple()
    cost = [0, 0, 0, 0]
    for fr in range(len(y)):
        f = y[fr].astype(object)
        for i, v in enumerate(tab[0]):
            if (i // kernels.COST_BLOCK) % stride != first:
                continue
            for w, pred in enumerate(reference._pred_all(tab, i, f)):
                for a in range(3):
                    r = abs(int(f[v, a]) - pred[a])
                    cost[w] += 2 * r.bit_length() + 1 if r else 1
    return cost


def test_stride_is_refused_under_one():
    t = spatial.traversal_for(TOPO).tables
    with pytest.raises(ValueError):
        kernels.grid_cost(np.zeros((1, TOPO.n_vertices, 3), np.int64), t, 0)


def test_plan_samples_only_past_its_budget(monkeypatch):
    assert residual._plan_stride(8, 9_971) == 1  # samba's 8 sample frames: whole
    assert residual._plan_stride(8, 42_321) == 2  # the 42k elephant's: every other block
    assert residual._plan_stride(3, 677_106) == 8
    t = spatial.traversal_for(TOPO).tables
    q = _field(TOPO.n_vertices, 6, seed=1)
    whole = residual._plan_grid(q, t, field=False)
    calls = []
    real = kernels.grid_cost

    def spy(y, tables, stride=1):
        calls.append(stride)
        return real(y, tables, stride)

    monkeypatch.setattr(kernels, "grid_cost", spy)
    monkeypatch.setattr(residual, "_PLAN_VERTEX_ROWS", TOPO.n_vertices)  # 5 rows: a stride of 5
    sampled = residual._plan_grid(q, t, field=False)
    assert calls == [5, 5, 5, 1]
    assert all(c in kernels.WEIGHTS for c in sampled[1:3]) and sampled[0] in residual.KERNEL_TEMPORAL
    monkeypatch.setattr(residual, "_PLAN_VERTEX_ROWS", 1 << 18)
    calls.clear()
    assert residual._plan_grid(q, t, field=False) == whole and calls == [1, 1, 1, 1]


@pytest.mark.parametrize("n", [2, 3, 4, 9, 20])
@pytest.mark.parametrize("backend", ["c", "python"])
def test_temporal_rows_equal_predict_with_int64_wrapping(n, backend, monkeypatch):
    if backend == "python":
        monkeypatch.setenv("VCM_KERNELS", "python")
    rng = np.random.default_rng(n)
    q = rng.integers(-(2**62), 2**62, (n, 37, 3))
    q[-1, 0] = [np.iinfo(np.int64).min, np.iinfo(np.int64).max, -1]
    frames = residual._later_frames(n)
    assert (kernels.temporal_rows(q, 1, frames) is None) == (backend == "python")
    for tmode in residual.KERNEL_TEMPORAL:
        with np.errstate(over="ignore"):
            assert np.array_equal(residual._temporal_rows(q, tmode, frames), predict(q, tmode)[frames])
    small = (q >> 40).astype(np.int32)  # a narrower input is summed in int64 as before
    assert np.array_equal(residual._temporal_rows(small, 3, frames), predict(small.astype(np.int64), 3)[frames])


def test_compiled_rows_refuse_frames_outside_the_chunk():
    q = np.zeros((4, 5, 3), np.int64)
    for frames, tmode in (([0], 1), ([4], 1), ([2], 0), ([2], 4)):
        with pytest.raises(ValueError):
            kernels.temporal_rows(q, tmode, np.array(frames))
    assert kernels.temporal_rows(q[:, :, :2].copy(), 1, np.array([1])) is not None  # any row width


def test_both_paths_agree_on_a_sampled_plan(monkeypatch):
    t = spatial.traversal_for(TOPO).tables
    q = _field(TOPO.n_vertices, 5, seed=3)
    monkeypatch.setattr(residual, "_PLAN_VERTEX_ROWS", 100)
    monkeypatch.delenv("VCM_KERNELS", raising=False)
    compiled = residual._plan_grid(q, t, field=False)
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert kernels.backend() == "python"
    assert residual._plan_grid(q, t, field=False) == compiled


def test_released_grid_rows_are_made_again_the_same():
    x = (_field(TOPO.n_vertices, 4, seed=7) * 1e-3).astype(np.float32)
    g = residual._GridRows(x, None, 5e-4)
    g.need([0, 2])
    q0, out0 = g.q[[0, 2]].copy(), g.out[[0, 2]].copy()
    g.release()
    assert not g.done.any()
    q, out = g.full()
    assert np.array_equal(q[[0, 2]], q0) and np.array_equal(out[[0, 2]], out0)


def test_a_forced_closed_loop_that_breaks_the_bound_falls_back_to_the_grid(monkeypatch):
    """A carried closed-loop chunk drops its plan's grid rows (residual._GridRows.release); where
    the loop's float32 output would break the bound, the grid-first coding is made again from
    scratch, the bytes of a grid-first chunk."""
    trav = spatial.traversal_for(TOPO)
    x = (_field(TOPO.n_vertices, 5, seed=8) * 1e-3).astype(np.float32)
    zero = np.broadcast_to(np.float32(0), x.shape)
    grid = residual.encode_residual(x, zero, 5e-4, (), None, trav, spatial_coding="grid-first")
    real = residual._loop_code

    def broken(*args):
        blob, out, _ = real(*args)
        return blob, out, 1.0  # beyond any bound

    monkeypatch.setattr(residual, "_loop_code", broken)
    forced = residual.encode_residual(x, zero, 5e-4, (), None, trav, spatial_coding="closed-loop")
    assert forced[0] == residual.RES_KGRID and forced[1] == grid[1] and np.array_equal(forced[2], grid[2])
