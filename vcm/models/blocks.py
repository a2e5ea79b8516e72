"""Residual blocks (Zhou et al. 2020, appendix fig. "Residual block"): conv -> ELU, plus res.

``DownBlock``: vcConv + vdDownRes on a level's down table; ``UpBlock``: vcTransConv + vdUpRes on
its up table. Both paths use the same table, so they have the same stride and radius.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from vcm.models.graph_sampling import cap_table
from vcm.models.vc_conv import VCConv, VCTransConv
from vcm.models.vd_pool import VDDownRes, VDUpRes

#: Residual-path choices (``ModelConfig.residual``).
RESIDUALS = ("density", "mean", "none")


def _residual(cls, kind: str, in_channels: int, out_channels: int, index: np.ndarray,
              mask: np.ndarray, n_in: int) -> VDDownRes | None:
    """The block's residual path: learned densities (the paper's vdDownRes/vdUpRes), a plain
    neighbourhood mean (densities frozen at their uniform init), or none (ablations)."""
    if kind not in RESIDUALS:
        raise ValueError(f"unknown residual {kind!r}; expected one of {RESIDUALS}")
    if kind == "none":
        return None
    res = cls(in_channels, out_channels, index, mask, n_in)
    if kind == "mean":
        for r in res.pool.rhos:
            r.requires_grad_(False)
    return res


class ResBlock(nn.Module):
    """``y = act(conv(x)) + res(x)``; ``activation=False`` for the latent and output blocks,
    whose values must not be bounded below by the ELU."""

    conv: VCConv
    res: VDDownRes | None

    def __init__(self, conv: VCConv, res: VDDownRes | None, activation: bool = True) -> None:
        super().__init__()
        self.conv = conv
        self.res = res
        self.act = nn.ELU() if activation else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.conv(x))
        return y if self.res is None else y + self.res(x)

    def n_parameters(self) -> int:
        return self.conv.n_parameters() + (0 if self.res is None else self.res.n_parameters())


class DownBlock(ResBlock):
    """vcConv + vdDownRes from a level's input graph to its output graph."""

    def __init__(self, in_channels: int, out_channels: int, level, basis_size: int,
                 activation: bool = True, max_neighbors: int | None = None,
                 positions: np.ndarray | None = None, neighbor_order: str = "distance",
                 residual: str = "density") -> None:
        # positions: the level's input-graph vertices (the template at level 0); they decide
        # which neighbours a cap keeps (graph_sampling.cap_table).
        centers = None if positions is None else positions[level.selected]
        idx, msk = cap_table(level.down_index, level.down_mask, max_neighbors, centers,
                             positions, neighbor_order, level.down_dist)
        super().__init__(
            VCConv(in_channels, out_channels, idx, msk, level.n_in, basis_size),
            _residual(VDDownRes, residual, in_channels, out_channels, idx, msk, level.n_in),
            activation,
        )


class UpBlock(ResBlock):
    """vcTransConv + vdUpRes from a level's output (coarse) graph back to its input graph."""

    def __init__(self, in_channels: int, out_channels: int, level, basis_size: int,
                 activation: bool = True, max_neighbors: int | None = None,
                 positions: np.ndarray | None = None, neighbor_order: str = "distance",
                 residual: str = "density") -> None:
        coarse = None if positions is None else positions[level.selected]
        idx, msk = cap_table(level.up_index, level.up_mask, max_neighbors, positions, coarse,
                             neighbor_order, level.up_dist)
        super().__init__(
            VCTransConv(in_channels, out_channels, idx, msk, level.n_out, basis_size),
            _residual(VDUpRes, residual, in_channels, out_channels, idx, msk, level.n_out),
            activation,
        )
