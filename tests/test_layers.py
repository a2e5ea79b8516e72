"""vcConv / vcTransConv / vdPool / residual layers: formulas, gradients, reference loops."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from vcm.models.blocks import DownBlock, UpBlock  # noqa: E402
from vcm.models.graph_sampling import build_hierarchy  # noqa: E402
from vcm.models.tables import group_tables, split_widths  # noqa: E402
from vcm.models.vc_conv import VCConv, VCTransConv  # noqa: E402
from vcm.models.vd_pool import VDDownRes, VDPool, VDUnpool, VDUpRes  # noqa: E402


def grid_edges(nx: int, ny: int) -> tuple[int, np.ndarray]:
    """A triangulated nx x ny grid: vertex count and edges."""
    idx = np.arange(nx * ny).reshape(ny, nx)
    e = [np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
         np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], 1),
         np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()], 1)]
    return nx * ny, np.concatenate(e)


@pytest.fixture(scope="module")
def level():
    n, e = grid_edges(7, 6)
    return build_hierarchy(n, e, 2).levels[0]


def naive_conv(x, index, mask, alpha, basis, bias):
    """Per-vertex loop of the paper's equations: y_i = sum_j (sum_k a_ijk B_k)^T x_ij + b."""
    n_out = index.shape[0]
    y = torch.zeros(n_out, x.shape[1], basis.shape[2], dtype=x.dtype)
    for i in range(n_out):
        for j in range(index.shape[1]):
            if mask[i, j]:
                w = (alpha[i, j][:, None, None] * basis).sum(0)  # [I, O]
                y[i] += x[index[i, j]] @ w
    return y + bias


def naive_pool(x, index, mask, rho):
    y = torch.zeros(index.shape[0], *x.shape[1:], dtype=x.dtype)
    for i in range(index.shape[0]):
        r = rho[i].abs() * torch.as_tensor(mask[i], dtype=x.dtype)
        r = r / r.sum()
        for j in range(index.shape[1]):
            if mask[i, j]:
                y[i] += r[j] * x[index[i, j]]
    return y


def random_params(layer, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    return layer


ALL_ORDERS = ["gather", "basis", "kernel", "csr_gather", "csr_basis"]


@pytest.mark.parametrize("order", ALL_ORDERS)
@pytest.mark.parametrize("direction", ["down", "up"])
def test_conv_matches_naive_loop(level, order, direction):
    if direction == "down":
        idx, msk, n_in, cls = level.down_index, level.down_mask, level.n_in, VCConv
    else:
        idx, msk, n_in, cls = level.up_index, level.up_mask, level.n_out, VCTransConv
    conv = random_params(cls(4, 5, idx, msk, n_in, basis_size=6, order=order).double())
    x = torch.randn(n_in, 3, 4, dtype=torch.float64)
    ref = naive_conv(x, idx, msk, conv.alpha_dense(), conv.basis, conv.bias)
    torch.testing.assert_close(conv(x), ref, rtol=1e-10, atol=1e-10)


def test_grouping_is_exact(level):
    idx, msk = level.down_index, level.down_mask
    torch.manual_seed(0)
    one = VCConv(3, 4, idx, msk, level.n_in, 5, max_groups=1).double()
    many = VCConv(3, 4, idx, msk, level.n_in, 5).double()
    with torch.no_grad():
        dense = one.alpha_dense()
        for g in range(many.n_groups):
            rows = many._buf("rows", g)
            many.alphas[g].copy_(dense[rows, :many.widths[g]])
        many.basis.copy_(one.basis)
        many.bias.copy_(torch.randn(4))
        one.bias.copy_(many.bias)
    x = torch.randn(level.n_in, 2, 3, dtype=torch.float64)
    torch.testing.assert_close(one(x), many(x))


def test_split_widths_reduces_padding():
    w = np.array([19] * 90 + [25] * 9 + [61])
    groups = split_widths(w)
    padded = sum(len(g) * w[g].max() for g in groups)
    assert padded < 0.5 * len(w) * w.max()
    assert sorted(np.concatenate(groups).tolist()) == list(range(len(w)))
    tabs = group_tables(np.tile(np.arange(61), (len(w), 1)), np.arange(61)[None] < w[:, None])
    assert sum(t[2].sum() for t in tabs) == w.sum()


@pytest.mark.parametrize("cls", [VCConv, VCTransConv])
def test_conv_parameter_count(level, cls):
    i, o, m = 3, 7, 5
    if cls is VCConv:
        idx, msk, n_in = level.down_index, level.down_mask, level.n_in
    else:
        idx, msk, n_in = level.up_index, level.up_mask, level.n_out
    conv = cls(i, o, idx, msk, n_in, m)
    e_sum = int(msk.sum())
    assert conv.n_parameters() == i * o * m + m * e_sum + o
    # Stored tensors hold only padding beyond the formula, and padding never learns.
    x = torch.randn(n_in, 2, i)
    conv(x).square().sum().backward()
    for g, a in enumerate(conv.alphas):
        pad = conv._buf("mask", g) == 0
        assert torch.all(a.grad[pad] == 0)
    valid_alpha = sum(int(conv._buf("mask", g).sum()) * m for g in range(conv.n_groups))
    assert valid_alpha + conv.basis.numel() + conv.bias.numel() == conv.n_parameters()


def test_pool_and_res_parameter_count(level):
    e_sum = int(level.down_mask.sum())
    assert VDPool(level.down_index, level.down_mask, level.n_in).n_parameters() == e_sum
    res = VDDownRes(3, 8, level.down_index, level.down_mask, level.n_in)
    assert res.n_parameters() == e_sum + 3 * 8
    assert VDDownRes(8, 8, level.down_index, level.down_mask, level.n_in).n_parameters() == e_sum


def gradcheck_module(module, x):
    """gradcheck w.r.t. the input and every parameter (via torch.func.functional_call)."""
    names = [n for n, _ in module.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_(True) for _, p in module.named_parameters())

    def f(x_, *ps):
        return torch.func.functional_call(module, dict(zip(names, ps, strict=True)), (x_,))

    return torch.autograd.gradcheck(f, (x, *params), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("order", ALL_ORDERS)
def test_conv_gradcheck(level, order):
    conv = VCConv(2, 3, level.down_index, level.down_mask, level.n_in, 3, order=order).double()
    x = torch.randn(level.n_in, 2, 2, dtype=torch.float64, requires_grad=True)
    assert gradcheck_module(conv, x)


@pytest.mark.parametrize("order", ALL_ORDERS)
def test_transconv_gradcheck(level, order):
    conv = VCTransConv(3, 2, level.up_index, level.up_mask, level.n_out, 3, order=order).double()
    x = torch.randn(level.n_out, 2, 3, dtype=torch.float64, requires_grad=True)
    assert gradcheck_module(conv, x)


@pytest.mark.parametrize("csr", [True, False])
@pytest.mark.parametrize("cls,channels", [(VDDownRes, (2, 3)), (VDDownRes, (3, 3)),
                                          (VDUpRes, (3, 2)), (VDUpRes, (2, 2))])
def test_res_gradcheck(level, cls, channels, csr):
    if cls is VDDownRes:
        args = (level.down_index, level.down_mask, level.n_in)
        n = level.n_in
    else:
        args = (level.up_index, level.up_mask, level.n_out)
        n = level.n_out
    # rho away from 0 (|rho| has a kink there), C random.
    res = random_params(cls(*channels, *args).double())
    res.pool.use_csr = csr
    with torch.no_grad():
        for r in res.pool.rhos:
            r.copy_(r.abs() + 0.5)
    x = torch.randn(n, 2, channels[0], dtype=torch.float64, requires_grad=True)
    assert gradcheck_module(res, x)


@pytest.mark.parametrize("csr", [True, False])
@pytest.mark.parametrize("cls", [VDPool, VDUnpool])
def test_pool_matches_naive_and_preserves_constants(level, cls, csr):
    if cls is VDPool:
        idx, msk, n_in = level.down_index, level.down_mask, level.n_in
    else:
        idx, msk, n_in = level.up_index, level.up_mask, level.n_out
    pool = random_params(cls(idx, msk, n_in).double())
    pool.use_csr = csr
    x = torch.randn(n_in, 2, 3, dtype=torch.float64)
    torch.testing.assert_close(pool(x), naive_pool(x, idx, msk, pool.density_dense()))
    const = torch.full((n_in, 2, 3), 2.5, dtype=torch.float64)
    torch.testing.assert_close(pool(const), torch.full((pool.n_out, 2, 3), 2.5,
                                                       dtype=torch.float64))
    dens = pool.density_dense()
    torch.testing.assert_close(dens.sum(1), torch.ones(pool.n_out, dtype=torch.float64))


def test_blocks_shapes(level):
    down = DownBlock(3, 8, level, basis_size=4)
    up = UpBlock(8, 3, level, basis_size=4, activation=False)
    x = torch.randn(level.n_in, 5, 3)
    h = down(x)
    assert h.shape == (level.n_out, 5, 8)
    assert up(h).shape == (level.n_in, 5, 3)
    assert down.n_parameters() == down.conv.n_parameters() + down.res.n_parameters()


def test_cost_model_prefers_basis_order_for_wide_upsampling():
    # 4 coarse -> 400 fine vertices, 64 -> 2 channels: applying B on the few inputs first wins.
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 4, size=(400, 3))
    conv = VCTransConv(64, 2, idx, np.ones_like(idx, bool), 4, basis_size=8)
    c = conv.costs()
    assert c["basis"] < c["gather"]


def _real_level():
    """Level 1 of a 30 x 24 grid with a 12-neighbour cap (uneven rows, three width groups)."""
    n, e = grid_edges(30, 24)
    return build_hierarchy(n, e, 2).levels[1]


@pytest.mark.parametrize("direction", ["down", "up"])
def test_sparse_training_path_equals_old_formula_float32(direction):
    """The CSR orders (training default) give the old index_select + bmm results (values and
    every gradient) to 1e-5 in float32, on tables with several width groups."""
    lv = _real_level()
    if direction == "down":
        idx, msk, n_in, cls = lv.down_index, lv.down_mask, lv.n_in, VCConv
    else:
        idx, msk, n_in, cls = lv.up_index, lv.up_mask, lv.n_out, VCTransConv
    torch.manual_seed(0)
    ref = cls(16, 8, idx, msk, n_in, basis_size=8, order="gather")
    assert ref.n_groups > 1 or direction == "up"
    x = torch.randn(n_in, 16, 16)
    gy = torch.randn(ref.n_out, 16, 8)
    results = {}
    for order in ALL_ORDERS:
        conv = cls(16, 8, idx, msk, n_in, basis_size=8, order=order)
        conv.load_state_dict(ref.state_dict())
        xi = x.clone().requires_grad_(True)
        y = conv(xi)
        y.backward(gy)
        results[order] = (y.detach(), xi.grad, conv.basis.grad,
                          torch.cat([a.grad.reshape(-1) for a in conv.alphas]))
    for order in ALL_ORDERS:
        for a, b in zip(results[order], results["gather"], strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max()))
    pool_res = []
    for csr in (True, False):
        res = VDDownRes(16, 8, idx, msk, n_in)
        torch.manual_seed(1)
        random_params(res)
        res.pool.use_csr = csr
        xi = x.clone().requires_grad_(True)
        res(xi).backward(gy)
        pool_res.append((res(xi).detach(), xi.grad, res.c.grad,
                         torch.cat([r.grad.reshape(-1) for r in res.pool.rhos])))
    for a, b in zip(*pool_res, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max()))


def test_training_orders_are_sparse_and_export_orders_are_not(level):
    from vcm.models.vc_conv import CSR_ORDERS, ORDERS

    conv = VCConv(3, 16, level.down_index, level.down_mask, level.n_in, 8)
    assert conv.order in CSR_ORDERS
    assert conv.cheapest(training=False) in ORDERS
    assert conv.cheapest(training=True, orders=ORDERS) in ORDERS


def test_block_residual_variants(level):
    x = torch.randn(level.n_in, 2, 3)
    none = DownBlock(3, 8, level, basis_size=4, residual="none")
    assert none.res is None and none.n_parameters() == none.conv.n_parameters()
    torch.testing.assert_close(none(x), none.act(none.conv(x)))
    mean = DownBlock(3, 3, level, basis_size=4, residual="mean")
    assert not any(r.requires_grad for r in mean.res.pool.rhos)
    const = torch.full((level.n_in, 2, 3), 1.5)
    torch.testing.assert_close(mean.res(const), torch.full((level.n_out, 2, 3), 1.5))
    with pytest.raises(ValueError):
        DownBlock(3, 8, level, basis_size=4, residual="bogus")
