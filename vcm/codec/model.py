"""What the codec needs from a model: the :class:`LatentModel` protocol.

The codec never imports torch or ``vcm.models``. A model is anything with ``encode`` /
``decode`` on float32 numpy arrays, its latent shape and two 32-byte digests: the trained
autoencoder bundle, a PCA basis, or :class:`CallableModel` around two functions. "No model"
is ``None``: positions are then predicted from earlier frames and neighbours only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from vcm.errors import InputError

#: The model hash of a stream made without a model.
NO_MODEL_HASH = bytes(32)


@runtime_checkable
class LatentModel(Protocol):
    """A per-topology model: positions ``[T, V, 3]`` <-> latents ``[T, L, C]``."""

    @property
    def latent_shape(self) -> tuple[int, int]: ...

    @property
    def model_hash(self) -> bytes: ...

    @property
    def topology_hash(self) -> bytes: ...

    @property
    def size_bytes(self) -> int: ...

    def encode(self, positions: np.ndarray) -> np.ndarray: ...

    def decode(self, latents: np.ndarray) -> np.ndarray: ...


def digest(h: bytes | str, what: str) -> bytes:
    """A 32-byte SHA-256 digest from bytes or its 64-character hex form."""
    if isinstance(h, str):
        try:
            h = bytes.fromhex(h)
        except ValueError:
            raise InputError(f"{what} is not a hex digest") from None
    if len(h) != 32:
        raise InputError(f"{what} must be 32 bytes (SHA-256)")
    return bytes(h)


@dataclass
class CallableModel:
    """A :class:`LatentModel` from two callables (tests, baselines, adapters)."""

    encode_fn: Callable[[np.ndarray], np.ndarray]
    decode_fn: Callable[[np.ndarray], np.ndarray]
    latent_shape: tuple[int, int]
    model_hash: bytes
    topology_hash: bytes
    size_bytes: int = 0
    #: Vertex count the frames must have (checked when no topology is given).
    n_vertices: int | None = None

    def __post_init__(self) -> None:
        self.model_hash = digest(self.model_hash, "model_hash")
        self.topology_hash = digest(self.topology_hash, "topology_hash")
        self.latent_shape = (int(self.latent_shape[0]), int(self.latent_shape[1]))

    def encode(self, positions: np.ndarray) -> np.ndarray:
        return self.encode_fn(positions)

    def decode(self, latents: np.ndarray) -> np.ndarray:
        return self.decode_fn(latents)
