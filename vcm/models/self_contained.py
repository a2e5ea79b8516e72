"""What the numpy model kinds share (PCA, piecewise-rigid): a bundle that is its own decoder and
encoder, for one topology, identified by the hash of its bytes."""

from __future__ import annotations

import hashlib
import os

from vcm.errors import TopologyMismatchError
from vcm.formats.atomic import atomic_write
from vcm.formats.topology import Topology

__all__ = ["SelfContainedModel"]


class SelfContainedModel:
    """Mixin: needs ``self.topology`` and ``self.to_bytes()``."""

    topology: Topology

    def to_bytes(self) -> bytes:  # pragma: no cover - every kind defines it
        raise NotImplementedError

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the bundle atomically (never half a file)."""
        with atomic_write(path) as f:
            f.write(self.to_bytes())

    @property
    def n_vertices(self) -> int:
        return self.topology.n_vertices

    @property
    def topology_hash(self) -> str:
        return self.topology.hash()

    def decoder_only_bytes(self) -> bytes:
        """The whole bundle (it encodes with what it decodes with)."""
        return self.to_bytes()

    @property
    def decoder_hash(self) -> str:
        return hashlib.sha256(self.to_bytes()).hexdigest()

    @property
    def decoder_only(self) -> bool:
        return False

    def check_topology(self, topology: Topology, what: str | None = None) -> None:
        """``TopologyMismatchError`` unless ``topology`` is the one the model was made for."""
        if topology.hash() != self.topology.hash():
            raise TopologyMismatchError(
                f"model was made for another mesh (topology {self.topology.hash()[:12]}, "
                f"{self.n_vertices} vertices; the input has {topology.hash()[:12]}, "
                f"{topology.n_vertices} vertices)", what)
