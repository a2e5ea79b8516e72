"""Architecture configuration of the mesh autoencoder (JSON/TOML-able dataclass).

Torch-free: the bundle stores a config as JSON and the inference runner reads it back.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

#: The paper's D-FAUST latent: about 7 vertices x 9 channels = 63 values.
PAPER_LATENT_VERTICES = 7
#: ``seam_levels="auto"`` with placed latent vertices: free levels are added while the seam
#: reach stays within this fraction of the mean latent-region radius (in hops) ...
SEAM_FRACTION = 0.3
#: ... up to this many (at least one, so a region never meets its neighbour in a crease).
MAX_AUTO_SEAM_LEVELS = 3


@dataclass
class ModelConfig:
    """Architecture of the fully convolutional autoencoder (Zhou et al. 2020, sec. 3.3).

    Attributes:
        n_blocks: down-sampling residual blocks (the decoder mirrors them). ``None`` (default)
            derives it from the mesh: levels are added until the coarsest graph is the one
            closest (in log scale) to ``target_latent_vertices`` among those reached while
            shrinking to ``<= target_latent_vertices + 1`` vertices.
        stride: graph-sampling stride ``s`` of every block (paper: 2).
        radius: kernel radius ``r`` of every block (paper: 2).
        basis_size: ``M``, weight-basis size per layer (default 8); ``"auto"`` uses the rounded
            mean neighbourhood size of the first level, as the paper suggests, capped to 8..32.
        channels: output channels of the encoder blocks before the latent block, finest first.
            Shorter lists repeat their last entry; the decoder mirrors them.
        latent_channels: channels per latent vertex ``C`` (paper: 9).
        latent_vertices: ``"auto"`` or original-mesh vertex indices that must be latent vertices
            (passed as ``keep`` to the graph sampling; other latent vertices may be added).
        target_latent_vertices: latent-vertex count aimed for when ``n_blocks`` is ``None``.
        connect_components: link disconnected parts before sampling so the latent is not forced
            to hold one vertex per part.
        max_neighbors: cap on a kernel's neighbourhood (default 12); ``None`` keeps the full
            r-ring. Padding to the widest row costs compute, see docs/models.md.
        neighbor_order: which neighbours the cap keeps: ``"distance"`` (default): the nearest
            on the training template, ties broken so every side of the ring is represented;
            ``"hops"``: nearer rings first, the same nearest-and-balanced choice within the
            ring the cap cuts (e.g. the whole 1-ring, then the nearest 2-ring vertices);
            ``"index"``: the first in table order (hops, then vertex index; one-sided on regular
            grids, the behaviour before 2026-12-15).
        residual: each block's residual path: ``"density"`` (default, the paper's
            vdDownRes/vdUpRes with learned densities), ``"mean"`` (densities fixed uniform:
            average pooling) or ``"none"`` (no residual path; ablations).
        normalisation: per-frame normalisation, ``"rigid"`` (centroid and best-fit rotation
            removed, carried in an extra "global" latent row), ``"centroid"`` or ``"none"``;
            see :mod:`vcm.models.normalisation`. ``"auto"`` (default, 2026-12-16): with the
            linear path, the one of ``"rigid"`` and ``"none"`` (raw coordinates) whose PCA start
            has the lower error on the validation frames
            (:func:`vcm.models.linear_start.choose_normalisation`); ``"rigid"`` otherwise.
        seam_levels: localized decoding. ``None``: the decoder's transpose convolutions use the
            full kernel radius everywhere, as in the paper. An integer ``k``: only the ``k``
            finest decoder blocks may cross the border between two latent vertices' regions
            (their geodesic Voronoi cells); the coarser blocks connect vertices of one region
            only, so a latent row moves its region plus a seam ``k`` blocks wide and nothing
            else (see :func:`vcm.models.graph_sampling.restrict_to_regions`). ``"auto"``
            (default): 2 when ``latent_vertices`` places the latent vertices by hand, else
            ``None``.
        linear_path: "start where PCA ends" (issue 10.5): the latent values also drive a
            linear decoder path fixed to the training frames' PCA basis, and the encoder adds
            the PCA projection; the convolutional halves enter through gates that start at 0,
            so training starts at the error of PCA with as many components as the model has
            latent values and the kept (best-validation) weights are never worse than it on
            the validation frames. ``"auto"`` (default): on, unless ``latent_vertices`` places
            the latent vertices by hand (localized codes: a PCA coefficient belongs to no
            region); ``False`` is the paper's pure network.
        seed: graph-sampling seed.
    """

    n_blocks: int | None = None
    stride: int = 2
    radius: int = 2
    basis_size: int | str = 8
    channels: list[int] = field(default_factory=lambda: [16, 16, 32, 32])
    latent_channels: int = 9
    latent_vertices: str | list[int] = "auto"
    target_latent_vertices: int = PAPER_LATENT_VERTICES
    connect_components: bool = True
    max_neighbors: int | None = 12
    neighbor_order: str = "distance"
    residual: str = "density"
    linear_path: bool | str = "auto"
    normalisation: str = "auto"
    seam_levels: int | str | None = "auto"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_blocks is not None and self.n_blocks < 1:
            raise ValueError("n_blocks must be >= 1")
        if isinstance(self.basis_size, str) and self.basis_size != "auto":
            raise ValueError("basis_size must be an integer or 'auto'")
        if isinstance(self.latent_vertices, str) and self.latent_vertices != "auto":
            raise ValueError("latent_vertices must be 'auto' or a list of vertex indices")
        if not isinstance(self.latent_vertices, str):
            self.latent_vertices = [int(v) for v in self.latent_vertices]
        self.channels = [int(c) for c in self.channels]
        if self.normalisation not in ("auto", "rigid", "centroid", "none"):
            raise ValueError("normalisation must be 'auto', 'rigid', 'centroid' or 'none'")
        if not self.channels:
            raise ValueError("channels must not be empty")
        if self.neighbor_order not in ("distance", "hops", "index"):
            raise ValueError("neighbor_order must be 'distance', 'hops' or 'index'")
        if self.residual not in ("density", "mean", "none"):
            raise ValueError("residual must be 'density', 'mean' or 'none'")
        if self.linear_path not in (True, False, "auto"):
            raise ValueError("linear_path must be true, false or 'auto'")
        if isinstance(self.seam_levels, str):
            if self.seam_levels != "auto":
                raise ValueError("seam_levels must be an integer >= 0, 'auto' or None")
        elif self.seam_levels is not None:
            if int(self.seam_levels) < 0:
                raise ValueError("seam_levels must be >= 0")
            self.seam_levels = int(self.seam_levels)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelConfig:
        """Build from a dict (e.g. parsed JSON/TOML); unknown keys raise ``ValueError``."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(sorted(unknown))}")
        return cls(**dict(d))

    @classmethod
    def from_json(cls, text: str) -> ModelConfig:
        return cls.from_dict(json.loads(text))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ModelConfig:
        """Read an architecture file: JSON, or TOML when the name ends in ``.toml``. Any
        problem (missing, unparsable, unknown key, bad value) is an ``InputError`` naming it."""
        from vcm.errors import InputError

        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise InputError(f"cannot read architecture file ({exc.strerror})", path) from None
        try:
            if str(path).endswith(".toml"):
                import tomllib

                data = tomllib.loads(text)
            else:
                data = json.loads(text)
            if not isinstance(data, dict):
                raise ValueError("expected a table/object of config fields")
            return cls.from_dict(data)
        except (ValueError, TypeError) as exc:  # JSONDecodeError and TOMLDecodeError included
            raise InputError(f"invalid architecture file ({exc})", path) from None

    # ------------------------------------------------------------------ derived values
    def block_channels(self, n_blocks: int) -> list[int]:
        """Encoder channel counts ``[3, c1, ..., latent_channels]`` for ``n_blocks`` blocks."""
        inner = [self.channels[min(i, len(self.channels) - 1)] for i in range(n_blocks - 1)]
        return [3, *inner, self.latent_channels]

    def keep(self) -> list[int] | None:
        return None if isinstance(self.latent_vertices, str) else list(self.latent_vertices)

    def uses_linear_path(self) -> bool:
        """Whether the model gets the PCA-initialised linear path (``linear_path`` resolved)."""
        if self.linear_path == "auto":
            return self.latent_vertices == "auto"
        return bool(self.linear_path)

    def resolved_seam_levels(self, reach: Callable[[int], int], region_radius: float
                             ) -> int | None:
        """``seam_levels`` with ``"auto"`` decided (see the class docstring): ``reach(k)`` is
        the seam width in hops for ``k`` free levels, ``region_radius`` the mean latent-region
        radius in hops."""
        if self.seam_levels != "auto":
            return self.seam_levels  # type: ignore[return-value]
        if not self.keep():
            return None
        k = 1
        while k < MAX_AUTO_SEAM_LEVELS and reach(k + 1) <= SEAM_FRACTION * region_radius:
            k += 1
        return k


def choose_levels(counts: Sequence[int], target: int) -> int:
    """Pick how many levels to use from the vertex counts ``[V, n1, n2, ...]`` of a cascade.

    The last count is the first one ``<= target + 1``; the one before may be closer to the target
    in log scale (e.g. 12 vs 4 for a target of 7), so the closer one wins.
    """
    if len(counts) <= 2:
        return max(len(counts) - 1, 1)
    last, prev = counts[-1], counts[-2]
    if abs(math.log(prev / target)) < abs(math.log(max(last, 1) / target)):
        return len(counts) - 2
    return len(counts) - 1


def auto_basis_size(mask: np.ndarray) -> int:
    """The paper's rule of thumb: M = mean neighbourhood size (clamped to 8..32)."""
    return int(min(32, max(8, round(float(np.asarray(mask).sum(1).mean())))))
