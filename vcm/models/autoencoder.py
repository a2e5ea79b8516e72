"""The fully convolutional mesh autoencoder (Zhou et al. 2020, sec. 3.3): residual blocks only,
no fully connected layer. Level ``l`` of the hierarchy gives encoder block ``l`` (down) and
decoder block ``L-1-l`` (up), so one latent row belongs to one coarsest-graph vertex.

Inputs/outputs are *normalised* offsets (see :mod:`vcm.models.bundle`, "Normalisation"):
encoder ``[B, V, 3] -> [B, L_v, C]``, decoder ``[B, L_v, C] -> [B, V, 3]``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from vcm.models.blocks import DownBlock, UpBlock
from vcm.models.graph_sampling import Hierarchy


class MeshAutoencoder(nn.Module):
    """Encoder/decoder stacks over a :class:`~vcm.models.graph_sampling.Hierarchy`.

    Args:
        hierarchy: sampling levels, finest first (one block per level each way).
        channels: ``[3, c1, ..., C_latent]``, ``len == n_levels + 1``; the decoder mirrors it.
        basis_size: ``M`` of every vcConv/vcTransConv.
        max_neighbors: optional neighbourhood cap (see :func:`graph_sampling.cap_table`).
        positions: ``[V, 3]`` rest positions (the training template) that decide which
            neighbours the cap keeps; ``None`` keeps the first ones in table order.
        neighbor_order: ``"distance"`` (nearest on ``positions``, balanced ties) or ``"index"``.
        residual: ``"density"`` (vdDownRes/vdUpRes), ``"mean"`` (fixed uniform densities) or
            ``"none"`` (conv only; ablations).
    """

    def __init__(self, hierarchy: Hierarchy, channels: list[int], basis_size: int,
                 max_neighbors: int | None = None, positions: np.ndarray | None = None,
                 neighbor_order: str = "distance", residual: str = "density") -> None:
        super().__init__()
        levels = hierarchy.levels
        if len(channels) != len(levels) + 1:
            raise ValueError(f"need {len(levels) + 1} channel counts, got {len(channels)}")
        self.channels = list(channels)
        self.n_vertices = levels[0].n_in
        self.n_latent = levels[-1].n_out
        last = len(levels) - 1
        pos: list[np.ndarray | None] = [None] * len(levels)
        if positions is not None:
            p = np.asarray(positions, np.float64)
            if p.shape != (self.n_vertices, 3):
                raise ValueError(f"positions must be [{self.n_vertices}, 3], got {p.shape}")
            for i, lv in enumerate(levels):
                pos[i] = p
                p = p[lv.selected]
        cap = dict(max_neighbors=max_neighbors, neighbor_order=neighbor_order, residual=residual)
        self.encoder_blocks = nn.ModuleList(
            DownBlock(channels[i], channels[i + 1], lv, basis_size, activation=i != last,
                      positions=pos[i], **cap)
            for i, lv in enumerate(levels))
        self.decoder_blocks = nn.ModuleList(
            UpBlock(channels[i + 1], channels[i], levels[i], basis_size, activation=i != 0,
                    positions=pos[i], **cap)
            for i in reversed(range(len(levels))))

    @property
    def latent_channels(self) -> int:
        return self.channels[-1]

    def n_parameters(self) -> int:
        """Effective parameter count (masked padding excluded)."""
        return sum(b.n_parameters() for b in [*self.encoder_blocks, *self.decoder_blocks])

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, V, 3] -> [B, L_v, C]``."""
        h = x.transpose(0, 1)  # vertex-major inside the network
        for b in self.encoder_blocks:
            h = b(h)
        return h.transpose(0, 1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """``[B, L_v, C] -> [B, V, 3]``."""
        h = z.transpose(0, 1)
        for b in self.decoder_blocks:
            h = b(h)
        return h.transpose(0, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))


class EncoderModule(nn.Module):
    """The encoder half as its own module (for ONNX export)."""

    def __init__(self, ae: MeshAutoencoder) -> None:
        super().__init__()
        self.ae = ae

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.ae.encode(x)


class DecoderModule(nn.Module):
    """The decoder half as its own module (for ONNX export)."""

    def __init__(self, ae: MeshAutoencoder) -> None:
        super().__init__()
        self.ae = ae

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.ae.decode(z)
