"""vcm's own stream behind the benchmark interface of the baselines (``fit`` / ``compress`` /
``decompress`` / ``side_bytes``), so ``vcm bench`` compares it on identical frames."""

from __future__ import annotations

import io

import numpy as np

from vcm.codec import CodecParams, compress, open_stream
from vcm.codec.model import LatentModel
from vcm.formats.topology import Topology


class StreamCodec:
    """A ``.vcm`` stream at a per-coordinate bound, without a model or with one.

    Args:
        topology: the mesh (stored in the stream when no external model is given).
        max_error: per-coordinate bound E.
        model: a :class:`~vcm.codec.model.LatentModel` kept outside the stream (``-m``):
            its ``size_bytes`` are the side cost.
        name: row label.
    """

    def __init__(self, topology: Topology, max_error: float, model: LatentModel | None = None,
                 name: str | None = None) -> None:
        self.topology, self.max_error, self.model = topology, float(max_error), model
        self.side_bytes = 0 if model is None else int(model.size_bytes)
        self.name = name or ("vcm (no model)" if model is None else "vcm + model (-m)")
        self.last_codings: dict[str, int] = {}

    def fit(self, train: np.ndarray) -> StreamCodec:
        return self

    def compress(self, positions: np.ndarray) -> bytes:
        buf = io.BytesIO()
        params = CodecParams(max_error=self.max_error)
        rep = compress(np.asarray(positions, np.float32), self.model, buf, params, topology=self.topology)
        self.last_codings = dict(rep.temporal)
        return buf.getvalue()

    def decompress(self, data: bytes) -> np.ndarray:
        decode = None if self.model is None else self.model.decode
        return open_stream(data).read(decode, topology=self.topology)
