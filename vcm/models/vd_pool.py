"""vdPool / vdUnpool and the residual layers vdDownRes / vdUpRes (Zhou et al. 2020, sec. 3.2).

Aggregation with learned *variant densities*: ``y_i = sum_j rho'_ij x_ij`` with
``rho'_ij = |rho_ij| / sum_j |rho_ij|`` over the valid neighbours, so a constant input stays
constant. The residual layers add a learned channel map ``C`` (``O x I``) when the channel counts
differ. Same vertex-major ``[N, B, C]`` layout and grouped tables as :mod:`vc_conv`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from vcm.models.vc_conv import _exporting, _Grouped


class VDPool(_Grouped):
    """Density-weighted pooling over a neighbour table (down: r-ring; up: nearby coarse vertices).

    Args:
        index: int ``[N_out, K]`` input-vertex indices; mask: bool ``[N_out, K]``.
        n_in: input vertex count.
    """

    def __init__(self, index: np.ndarray, mask: np.ndarray, n_in: int,
                 max_groups: int | None = None) -> None:
        super().__init__()
        self._init_tables(index, mask, n_in, max_groups)
        # Uniform densities at init: the layer starts as a plain average over the neighbourhood.
        self.rhos = nn.ParameterList(
            nn.Parameter(self._buf("mask", g).clone()) for g in range(self.n_groups))
        # Aggregate as one sparse product (see vc_conv.CsrMatmul); False: index_select + bmm
        # (what export traces either way).
        self.use_csr = True
        row, col, flat = self._entries
        self._csr("p", row, col, flat, self.n_out, self.n_in)

    def n_parameters(self) -> int:
        return self.n_edges

    def fold_mask(self) -> None:
        """Zero the padding of rho in place and stop applying the mask (inference copies)."""
        with torch.no_grad():
            for g, r in enumerate(self.rhos):
                r.mul_(self._buf("mask", g))
        self.use_mask = False

    def density(self, g: int) -> torch.Tensor:
        """Normalised densities ``rho' [n_g, K_g]`` of group ``g`` (zero on padding)."""
        r = self.rhos[g].abs()
        if self.use_mask:
            r = r * self._buf("mask", g)
        # The epsilon only guards an all-zero row (every rho driven to 0), which is measure-zero.
        return r / (r.sum(1, keepdim=True) + 1e-12)

    def density_dense(self) -> torch.Tensor:
        """``rho'`` in the ``[N_out, K]`` table layout."""
        return self._dense([self.density(g)[:, :, None] for g in range(self.n_groups)])[..., 0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [N_in, B, C]`` -> ``[N_out, B, C]``."""
        n_b, c = x.shape[1], x.shape[2]
        if self.use_csr and not _exporting():
            flat = torch.cat([self.density(g).reshape(-1) for g in range(self.n_groups)])
            y = self._csr_apply("p", flat, x.reshape(self.n_in, n_b * c))
            return y.reshape(self.n_out, n_b, c)
        parts = []
        for g in range(self.n_groups):
            n_g, k = self.group_sizes[g], self.widths[g]
            xg = x.index_select(0, self._buf("index", g)).reshape(n_g, k, n_b * c)
            parts.append(torch.bmm(self.density(g).unsqueeze(1), xg).reshape(n_g, n_b, c))
        return self._restore(parts)


class VDUnpool(VDPool):
    """vdPool on an up-sampling table (``SamplingLevel.up_index``)."""


class VDDownRes(nn.Module):
    """Residual path ``y_i = sum_j rho'_ij C x_ij``; ``C`` is the identity when ``I == O``.

    ``C`` is applied on whichever side of the pooling touches fewer elements.
    """

    def __init__(self, in_channels: int, out_channels: int, index: np.ndarray, mask: np.ndarray,
                 n_in: int, max_groups: int | None = None) -> None:
        super().__init__()
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.pool = VDPool(index, mask, n_in, max_groups)
        self.c_first = False
        if self.in_channels != self.out_channels:
            c = torch.randn(self.in_channels, self.out_channels)
            # Stored transposed (I x O) so that it right-multiplies the channel dimension.
            self.c = nn.Parameter(c / np.sqrt(self.in_channels))
            p = self.pool
            nk = sum(n * k for n, k in zip(p.group_sizes, p.widths, strict=True))
            io = in_channels * out_channels
            first = p.n_in * io + nk * out_channels * 2
            last = nk * in_channels * 2 + p.n_out * io
            self.c_first = first < last
        else:
            self.c = None

    def n_parameters(self) -> int:
        n = self.pool.n_parameters()
        return n + (self.in_channels * self.out_channels if self.c is not None else 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.c is None:
            return self.pool(x)
        if self.c_first:
            return self.pool(torch.matmul(x, self.c))
        return torch.matmul(self.pool(x), self.c)


class VDUpRes(VDDownRes):
    """vdDownRes on an up-sampling table."""


# Paper spellings.
vdPool = VDPool
vdUnpool = VDUnpool
vdDownRes = VDDownRes
vdUpRes = VDUpRes
