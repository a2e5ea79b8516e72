"""vcConv / vcTransConv: convolutions with spatially varying kernels (Zhou et al. 2020, sec. 3.1).

Each output vertex ``i`` reads the ``E_i`` input vertices of its neighbourhood table row and uses
per-neighbour weights ``W_ij = sum_k alpha_ijk B_k`` built from a weight basis ``B`` shared by the
layer. Both layers are the same operation on different tables: vcConv reads the r-ring of each
selected vertex (down-sampling), vcTransConv reads the selected vertices near each fine vertex
(up-sampling).

Tensors inside the network use a *vertex-major* layout ``[N, B, C]`` (vertices, batch,
channels): the neighbour gather is then one ``index_select`` on dimension 0 and the per-vertex
contractions are ``bmm`` batched over vertices, with batch and channels folded into the matrix
columns. No einsum on the hot path: onnxruntime's Einsum measured 6-12x slower than MatMul.

Rows are split into width groups (:mod:`vcm.models.tables`) so padding stays small; ``alpha`` is
stored per group (``alphas[g]`` is ``[n_g, K_g, M]``), :meth:`VCConv.alpha_dense` gives the
paper's ``[N, max E, M]`` layout.

Training runs the neighbour aggregation as one sparse (CSR) matrix product instead
(``csr_gather`` / ``csr_basis`` orders, :class:`CsrMatmul`): the M per-neighbour coefficients
become the values of a sparse ``[N_out*M, N_in]`` (or ``[N_out, N_in*M]``) matrix, so nothing
is gathered or padded, the backward pass is the transposed product (no scatter-add), and the
dense part is one large GEMM with the basis. Measured 2.4-2.5x faster per training step than
``index_select`` + ``bmm`` on samba (docs/models.md). Exported graphs never contain it: ONNX
export and tracing use the gather/basis/kernel orders (same values).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import nn

from vcm.models.tables import csr_structure, group_tables, table_entries

#: Contraction orders that export to ONNX (see :meth:`VCConv.costs`).
ORDERS = ("gather", "basis", "kernel")
#: Training-only orders: the aggregation as a sparse CSR product (:class:`CsrMatmul`).
CSR_ORDERS = ("csr_gather", "csr_basis")

# torch marks sparse CSR as beta once per process; the products used here are stable.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")

#: Relative cost of one materialised (gathered/permuted) element vs one multiply-add; memory
#: traffic, not arithmetic, dominates these small per-vertex contractions on CPU.
MEMORY_WEIGHT = 8

#: Batch size the training-time cost model assumes (the default training batch).
NOMINAL_BATCH = 16


def _exporting() -> bool:
    """True while torch traces the module (ONNX export): only plain ops may run then."""
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


class CsrMatmul(torch.autograd.Function):
    """``y = S @ x`` for a sparse CSR ``S`` with a fixed pattern and learned ``values``.

    Gradients: ``dx = S^T @ dy`` (the transpose's pattern is precomputed, so no scatter-add)
    and ``dvalues = (dy @ x^T)`` sampled on the pattern (``torch.sparse.sampled_addmm``).
    """

    @staticmethod
    def forward(ctx, values: torch.Tensor, x: torch.Tensor, crow: torch.Tensor,  # type: ignore[override]
                col: torch.Tensor, t_perm: torch.Tensor, t_crow: torch.Tensor,
                t_col: torch.Tensor) -> torch.Tensor:
        n_rows = crow.numel() - 1
        s = torch.sparse_csr_tensor(crow, col, values, (n_rows, x.shape[0]),
                                    check_invariants=False)
        ctx.save_for_backward(values, x, crow, col, t_perm, t_crow, t_col)
        return s @ x

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        values, x, crow, col, t_perm, t_crow, t_col = ctx.saved_tensors
        grad = grad.contiguous()
        n_rows = crow.numel() - 1
        d_values = d_x = None
        if ctx.needs_input_grad[1]:
            st = torch.sparse_csr_tensor(t_crow, t_col, values.index_select(0, t_perm),
                                         (x.shape[0], n_rows),
                                         check_invariants=False)
            d_x = st @ grad
        if ctx.needs_input_grad[0]:
            s = torch.sparse_csr_tensor(crow, col, values, (n_rows, x.shape[0]),
                                        check_invariants=False)
            d_values = torch.sparse.sampled_addmm(s, grad, x.t(), beta=0.0).values()
        return d_values, d_x, None, None, None, None, None


class _Grouped(nn.Module):
    """Shared table handling: per-group index/mask buffers and the row-order restore."""

    def _init_tables(self, index: np.ndarray, mask: np.ndarray, n_in: int,
                     max_groups: int | None = None) -> None:
        index = np.asarray(index, np.int64)
        mask = np.asarray(mask, bool)
        if index.shape != mask.shape or index.ndim != 2:
            raise ValueError("index and mask must both be [N_out, K]")
        if index[mask].size and (index[mask].min() < 0 or index[mask].max() >= n_in):
            raise ValueError("neighbour index out of range")
        self.n_in, self.n_out, self.k = int(n_in), int(index.shape[0]), int(index.shape[1])
        groups = group_tables(index, mask) if max_groups is None else group_tables(
            index, mask, max_groups)
        self.n_groups = len(groups)
        self.widths = [int(g[1].shape[1]) for g in groups]
        self.group_sizes = [int(g[0].size) for g in groups]
        self.n_edges = int(mask.sum())
        # Padding entries of alpha/rho start at 0 and get zero gradients, so they stay 0; the
        # exported (inference) copy folds the mask in once and drops it (smaller files).
        self.use_mask = True
        rows = np.concatenate([g[0] for g in groups])
        self.identity_order = bool(np.array_equal(rows, np.arange(self.n_out)))
        inv = np.empty_like(rows)
        inv[rows] = np.arange(rows.size)
        self.register_buffer("restore", torch.from_numpy(inv.astype(np.int32)))
        for gi, (r, idx, msk) in enumerate(groups):
            self.register_buffer(f"rows{gi}", torch.from_numpy(r))
            # int32 tables: exact for any mesh, half the bytes in the exported ONNX files.
            self.register_buffer(f"index{gi}", torch.from_numpy(idx.reshape(-1).astype(np.int32)))
            self.register_buffer(f"mask{gi}", torch.from_numpy(msk.astype(np.float32)))
        # Valid entries in (row, col) order, for the sparse (CSR) training path.
        self._entries = table_entries(groups)

    def _csr(self, name: str, row: np.ndarray, col: np.ndarray, value_index: np.ndarray,
             n_rows: int, n_cols: int) -> None:
        """Register a CSR pattern ``name`` (not saved in state dicts: derived from the tables)
        whose values are ``flat_params[value_index]``; entries must be sorted by (row, col)."""
        st = csr_structure(row, col, n_rows, n_cols)
        for k, v in st.items():
            self.register_buffer(f"{name}_{k}", torch.from_numpy(v), persistent=False)
        self.register_buffer(f"{name}_values", torch.from_numpy(value_index), persistent=False)

    def _csr_apply(self, name: str, flat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``S @ x`` with the pattern ``name`` and values gathered from ``flat``."""
        b = [getattr(self, f"{name}_{k}") for k in ("crow", "col", "t_perm", "t_crow", "t_col")]
        values = flat.index_select(0, getattr(self, f"{name}_values"))
        return CsrMatmul.apply(values, x, *b)

    def _buf(self, name: str, g: int) -> torch.Tensor:
        return getattr(self, f"{name}{g}")

    def _restore(self, parts: list[torch.Tensor]) -> torch.Tensor:
        y = parts[0] if len(parts) == 1 else torch.cat(parts, 0)
        return y if self.identity_order else y.index_select(0, self.restore)

    def _dense(self, parts: list[torch.Tensor]) -> torch.Tensor:
        """Per-group ``[n_g, K_g, ...]`` tensors -> ``[N_out, K, ...]`` in table order."""
        tail = parts[0].shape[2:]
        out = parts[0].new_zeros((self.n_out, self.k, *tail))
        for g, p in enumerate(parts):
            out[self._buf("rows", g), :p.shape[1]] = p
        return out


class VCConv(_Grouped):
    """Spatially varying graph convolution ``y_i = sum_j W_ij^T x_ij + b``.

    Parameters: ``alphas`` (per width group ``[n_g, K_g, M]``; entries outside the mask are held
    at zero and do not count), ``basis`` ``[M, I, O]``, ``bias`` ``[O]``; effective count
    ``I*O*M + M*sum(E_i) + O``.

    Args:
        in_channels: ``I``.
        out_channels: ``O``.
        index: int ``[N_out, K]`` input-vertex indices of each output vertex's neighbourhood.
        mask: bool ``[N_out, K]`` valid entries of ``index``.
        n_in: input vertex count.
        basis_size: ``M``.
        order: ``"auto"`` (cheapest by the cost model, see :meth:`costs`), ``"gather"`` or
            ``"basis"``; ``"kernel"`` (precomputed ``W``) is for inference/export.
        max_groups: width groups (1 = the paper's single padded table).
    """

    def __init__(self, in_channels: int, out_channels: int, index: np.ndarray, mask: np.ndarray,
                 n_in: int, basis_size: int, order: str = "auto", bias: bool = True,
                 max_groups: int | None = None) -> None:
        super().__init__()
        self._init_tables(index, mask, n_in, max_groups)
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.m = int(basis_size)
        # Variance-preserving init: y sums E_i neighbours x M basis terms of alpha * B * x.
        # Drawn from torch's global generator: the trainer seeds it before building the model.
        alphas = []
        for g in range(self.n_groups):
            msk = self._buf("mask", g)
            size = msk.sum(1, keepdim=True).clamp_min(1)[:, :, None]
            a = torch.randn(msk.shape[0], msk.shape[1], self.m) / torch.sqrt(size * self.m)
            alphas.append(nn.Parameter(a * msk[:, :, None]))
        self.alphas = nn.ParameterList(alphas)
        basis = torch.randn(self.m, self.in_channels, self.out_channels)
        self.basis = nn.Parameter(basis * math.sqrt(2.0 / self.in_channels))
        self.bias = nn.Parameter(torch.zeros(self.out_channels)) if bias else None
        if order not in ("auto", *ORDERS, *CSR_ORDERS):
            raise ValueError(f"unknown contraction order {order!r}")
        self.order = self.cheapest(training=True) if order == "auto" else order
        self._init_csr_orders()

    def _init_csr_orders(self) -> None:
        row, col, flat = self._entries
        m = self.m
        mm = np.arange(m)
        # csr_gather: rows (output vertex, basis element), cols input vertices.
        r = (row[:, None] * m + mm).T.reshape(-1)
        c = np.broadcast_to(col, (m, col.size)).reshape(-1)
        v = (flat[:, None] * m + mm).T.reshape(-1)
        o = np.lexsort((c, r))
        self._csr("g", r[o], c[o], v[o], self.n_out * m, self.n_in)
        # csr_basis: rows output vertices, cols (input vertex, basis element).
        self._csr("b", np.repeat(row, m), (col[:, None] * m + mm).reshape(-1),
                  (flat[:, None] * m + mm).reshape(-1), self.n_out, self.n_in * m)

    # ------------------------------------------------------------------ cost model
    def costs(self, batch: int = NOMINAL_BATCH) -> dict[str, float]:
        """Cost of each contraction order per sample of a ``batch``-sized batch.

        Units: multiply-adds plus ``MEMORY_WEIGHT`` per materialised (gathered/permuted) element.

        gather: gather x, weight by alpha -> ``[N_out, M, I]``, contract with B.
        basis:  apply B to the input vertices (``[N_in, M, O]``), gather, weight by alpha; the
                gathered tensor is M times wider, so it only wins with few input vertices.
        kernel: build ``W [N_out, K, I, O]`` once per batch (one large GEMM), then one
                contraction; wins with few channels (the first encoder layer, I = 3).
        csr_gather / csr_basis (training only): gather / basis with the aggregation as one
                sparse product over the valid entries (``E = sum E_i``, no padding, nothing
                gathered); only the permuted intermediate is materialised.
        """
        n_i, m, i, o = self.n_in, self.m, self.in_channels, self.out_channels
        nk = sum(n * k for n, k in zip(self.group_sizes, self.widths, strict=True))
        n_o, w, e = self.n_out, MEMORY_WEIGHT, self.n_edges
        return {
            "gather": nk * m * i + n_o * m * i * o + w * (nk * i + 2 * n_o * m * i),
            "basis": n_i * i * m * o + nk * m * o + w * (2 * n_i * m * o + nk * m * o),
            "kernel": (nk * m * i * o + w * nk * i * o) / batch + nk * i * o
            + w * (2 * nk * i),
            "csr_gather": e * m * i + n_o * m * i * o + w * (2 * n_o * m * i),
            "csr_basis": n_i * i * m * o + e * m * o + w * (2 * n_i * m * o),
        }

    def cheapest(self, training: bool = True, orders: tuple[str, ...] | None = None) -> str:
        """Cheapest order among ``orders`` (default: the sparse orders when training, the
        exportable ones otherwise); at inference the kernel is built once, not per batch."""
        c = self.costs(NOMINAL_BATCH if training else 1 << 30)
        pick = orders or (CSR_ORDERS if training else ORDERS)
        return min(pick, key=c.get)

    def n_parameters(self) -> int:
        """Effective parameter count ``I*O*M + M*sum(E_i) + O`` (padding excluded)."""
        n = self.in_channels * self.out_channels * self.m + self.m * self.n_edges
        return n + (self.out_channels if self.bias is not None else 0)

    def masked_alpha(self, g: int) -> torch.Tensor:
        if not self.use_mask:
            return self.alphas[g]
        return self.alphas[g] * self._buf("mask", g)[:, :, None]

    def fold_mask(self) -> None:
        """Zero the padding of alpha in place and stop applying the mask (inference copies)."""
        with torch.no_grad():
            for g, a in enumerate(self.alphas):
                a.mul_(self._buf("mask", g)[:, :, None])
        self.use_mask = False

    def alpha_dense(self) -> torch.Tensor:
        """``alpha`` in the paper's ``[N_out, K, M]`` layout (zeros on padding)."""
        return self._dense([self.masked_alpha(g) for g in range(self.n_groups)])

    def kernel(self, g: int) -> torch.Tensor:
        """Per-neighbour weights of group ``g``: ``W [n_g, K_g*I, O]`` = ``sum_k alpha B_k``."""
        a = self.masked_alpha(g)
        n_g, k_g = a.shape[0], a.shape[1]
        w = a.reshape(n_g * k_g, self.m) @ self.basis.reshape(self.m, -1)
        return w.reshape(n_g, k_g * self.in_channels, self.out_channels)

    # ------------------------------------------------------------------ forward
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [N_in, B, I]`` (vertex-major) -> ``[N_out, B, O]``."""
        n_b = x.shape[1]
        i, o, m = self.in_channels, self.out_channels, self.m
        order = self.order
        if order in CSR_ORDERS and _exporting():
            order = "gather"
        if order in CSR_ORDERS:
            y = self._forward_csr(x, order)
            return y if self.bias is None else y + self.bias
        parts = []
        if order == "basis":
            bcat = self.basis.permute(1, 0, 2).reshape(i, m * o)
            z = torch.matmul(x, bcat)                                        # [N_in, B, M*O]
            z = z.reshape(-1, n_b, m, o).transpose(1, 2).reshape(-1, m, n_b * o)
        for g in range(self.n_groups):
            idx, k = self._buf("index", g), self.widths[g]
            n_g = self.group_sizes[g]
            if order == "gather":
                xg = x.index_select(0, idx).reshape(n_g, k, n_b * i)
                zg = torch.bmm(self.masked_alpha(g).transpose(1, 2), xg)     # [n_g, M, B*I]
                zg = zg.reshape(n_g, m, n_b, i).transpose(1, 2).reshape(n_g, n_b, m * i)
                parts.append(torch.matmul(zg, self.basis.reshape(m * i, o)))
            elif order == "basis":
                zg = z.index_select(0, idx).reshape(n_g, k * m, n_b * o)
                a = self.masked_alpha(g).reshape(n_g, 1, k * m)
                parts.append(torch.bmm(a, zg).reshape(n_g, n_b, o))
            else:  # "kernel"
                xg = x.index_select(0, idx).reshape(n_g, k, n_b, i)
                xg = xg.transpose(1, 2).reshape(n_g, n_b, k * i)
                parts.append(torch.bmm(xg, self.kernel(g)))
        y = self._restore(parts)
        if self.bias is not None:
            y = y + self.bias
        return y

    def _forward_csr(self, x: torch.Tensor, order: str) -> torch.Tensor:
        n_b = x.shape[1]
        i, o, m = self.in_channels, self.out_channels, self.m
        flat = torch.cat([a.reshape(-1) for a in self.alphas])  # padding is never indexed
        if order == "csr_gather":
            z = self._csr_apply("g", flat, x.reshape(self.n_in, n_b * i))  # [N_out*M, B*I]
            z = z.reshape(self.n_out, m, n_b, i).transpose(1, 2).reshape(self.n_out, n_b, m * i)
            return torch.matmul(z, self.basis.reshape(m * i, o))
        bcat = self.basis.permute(1, 0, 2).reshape(i, m * o)
        z = torch.matmul(x, bcat).reshape(self.n_in, n_b, m, o)           # [N_in, B, M, O]
        z = z.transpose(1, 2).reshape(self.n_in * m, n_b * o)
        return self._csr_apply("b", flat, z).reshape(self.n_out, n_b, o)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}->{self.out_channels}, N {self.n_in}->{self.n_out}, "
                f"K={self.widths}, M={self.m}, order={self.order}")


class VCTransConv(VCConv):
    """Transpose (up-sampling) vcConv: fine vertex ``i`` reads the coarse vertices of its up-table
    row (``SamplingLevel.up_index``). Same parameters and math as :class:`VCConv`."""


# Paper spellings.
vcConv = VCConv
vcTransConv = VCTransConv
