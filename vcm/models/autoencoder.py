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
                 neighbor_order: str = "distance", residual: str = "density",
                 linear_path: bool = False) -> None:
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
        self.linear_path = bool(linear_path)
        if self.linear_path:
            d, k = self.n_vertices * 3, self.n_latent * channels[-1]
            # Filled by set_linear_path (PCA of the training frames); zeros until then, so a
            # checkpoint's state loads into the same shapes.
            self.register_buffer("lin_neg_mean", torch.zeros(d))
            self.register_buffer("lin_mean", torch.zeros(d))
            self.register_buffer("lin_proj", torch.zeros(d, k))
            self.register_buffer("lin_basis", torch.zeros(k, d))
            self.gate_enc = nn.Parameter(torch.zeros(()))
            self.gate_dec = nn.Parameter(torch.zeros(()))
        #: Set by :func:`vcm.models.export.inference_copy` when both gates are exactly 0 (the
        #: correction was not kept): the halves are then the linear path alone, which computes
        #: the same values (``lin + 0 * conv``) without the convolution weights and tables.
        self.linear_only = False

    def correction_is_off(self) -> bool:
        """Whether the linear path is on and both gates are exactly 0 (pure PCA)."""
        return (self.linear_path and float(self.gate_enc.detach()) == 0.0
                and float(self.gate_dec.detach()) == 0.0)

    def open_decoder_gate(self) -> None:
        """Start the decoder gate at 1 with the last decoder block's output weights at 0: the
        model still starts exactly at its linear path, but the last layer gets gradients from
        the first step (at gate 0 no convolution weight does)."""
        if not self.linear_path:
            raise ValueError("open_decoder_gate needs the linear path")
        last = self.decoder_blocks[-1]
        with torch.no_grad():
            last.conv.basis.zero_()
            if last.conv.bias is not None:
                last.conv.bias.zero_()
            if getattr(last.res, "c", None) is not None:
                last.res.c.zero_()
            self.gate_dec.fill_(1.0)

    def set_linear_path(self, frames: np.ndarray) -> None:
        """Fix the linear path to the PCA of ``frames`` (normalised offsets ``[T, V, 3]``): as
        many components as latent values (rows of zeros where there are fewer frames)."""
        x = np.asarray(frames, np.float64).reshape(len(frames), -1)
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        k = self.lin_basis.shape[0]
        basis = np.zeros((k, x.shape[1]))
        basis[: min(k, len(vt))] = vt[:k]
        # The SVD's last bits depend on the BLAS thread count: rounding to a 2^-20 grid makes
        # the basis (and so seeded training) the same on every worker and machine.
        basis = np.round(basis * 2.0**20) / 2.0**20
        dev = self.lin_basis.device
        self.lin_mean.copy_(torch.from_numpy(mean).float().to(dev))
        self.lin_neg_mean.copy_(-self.lin_mean)
        self.lin_basis.copy_(torch.from_numpy(basis).float().to(dev))
        self.lin_proj.copy_(self.lin_basis.t())

    @property
    def latent_channels(self) -> int:
        return self.channels[-1]

    def n_parameters(self) -> int:
        """Effective parameter count (masked padding excluded)."""
        return sum(b.n_parameters() for b in [*self.encoder_blocks, *self.decoder_blocks])

    def encode(self, x: torch.Tensor, linear_input: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, V, 3] -> [B, L_v, C]``. ``linear_input`` (training only): what the linear path
        projects instead of ``x`` (the out-of-fold reconstruction of ``x``, so that the code is
        the one the start gives a frame it did not see; :mod:`vcm.models.out_of_fold`)."""
        if self.linear_only:
            b = x.shape[0]
            flat = x.reshape(b, self.n_vertices * 3) + self.lin_neg_mean
            return (flat @ self.lin_proj).reshape(b, self.n_latent, self.latent_channels)
        h = x.transpose(0, 1)  # vertex-major inside the network
        for b in self.encoder_blocks:
            h = b(h)
        z = h.transpose(0, 1)
        if self.linear_path:  # PCA projection + gated convolutional correction (Add/MatMul only)
            # Reshapes keep the batch axis from the input so the exported graph's other axes stay
            # static (the bundle checks its signature).
            b = x.shape[0]
            src = x if linear_input is None else linear_input
            flat = src.reshape(b, self.n_vertices * 3) + self.lin_neg_mean
            z = (flat @ self.lin_proj).reshape(b, self.n_latent, self.latent_channels) + self.gate_enc * z
        return z

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """``[B, L_v, C] -> [B, V, 3]``."""
        if self.linear_only:
            b = z.shape[0]
            flat = z.reshape(b, self.n_latent * self.latent_channels)
            return (flat @ self.lin_basis + self.lin_mean).reshape(b, self.n_vertices, 3)
        h = z.transpose(0, 1)
        for b in self.decoder_blocks:
            h = b(h)
        out = h.transpose(0, 1)
        if self.linear_path:
            b = z.shape[0]
            flat = z.reshape(b, self.n_latent * self.latent_channels)
            lin = (flat @ self.lin_basis + self.lin_mean).reshape(b, self.n_vertices, 3)
            out = lin + self.gate_dec * out
        return out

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
