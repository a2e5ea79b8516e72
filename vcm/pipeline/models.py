"""Models as the pipeline hands them out: the one loader (:func:`load_model`), the bundle a
stream needs (:func:`resolve_model`), training (:func:`train_model`, :func:`fit_pca`) and the
adapter that makes a bundle the codec's :class:`~vcm.codec.LatentModel` (:class:`BundleModel`).

Callers (the CLI, ``vcm archive``, the Python API) import these instead of :mod:`vcm.models`;
torch is imported only by :func:`train_model`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vcm.errors import InputError
from vcm.formats import MeshSequence, Topology

if TYPE_CHECKING:  # pragma: no cover
    from vcm.codec import StreamReader


def load_model(source: str | os.PathLike[str] | bytes, path: str | None = None) -> Any:
    """A ``.vcmm`` model of either kind (autoencoder or PCA) from a file or its bytes
    (``path`` names bytes in messages); the file is read and checked once."""
    from vcm.models.loader import load_model as load

    return load(source, path=path)


class BundleModel:
    """A trained autoencoder or PCA bundle as the codec's :class:`~vcm.codec.LatentModel`."""

    def __init__(self, bundle: Any) -> None:
        from vcm.codec.model import digest

        self.bundle = bundle
        self.latent_shape = tuple(bundle.latent_shape)
        self.model_hash = digest(bundle.decoder_hash, "model hash")
        self.topology_hash = digest(bundle.topology_hash, "topology hash")
        self.n_vertices = bundle.n_vertices

    @property
    def size_bytes(self) -> int:
        return len(self.bundle.decoder_only_bytes())

    def encode(self, positions: np.ndarray) -> np.ndarray:
        return self.bundle.encode(positions)

    def decode(self, latents: np.ndarray) -> np.ndarray:
        return self.bundle.decode(latents)


def resolve_model(model: str | os.PathLike[str] | None, stream: StreamReader | None = None) -> Any | None:
    """The bundle ``model`` names; a folder (e.g. an archive's ``models/``) is searched for
    the bundle whose hash ``stream`` records; None: the stream's embedded decoder, or None
    for a stream that needs no model."""
    if model and os.path.isdir(model) and stream is not None:
        want = stream.header.model_hash.hex()
        candidates = sorted(Path(model).glob("*.vcmm"))
        # Archives name bundles by their model hash: try that one first.
        candidates.sort(key=lambda p: not want.startswith(p.stem))
        for path in candidates:
            bundle = load_model(path)
            if bundle.decoder_hash == want:
                return bundle
        raise InputError(f"no model in {model} made this stream (model hash {want[:16]}...)", stream.path)
    if model:
        return load_model(model)
    if stream is not None:
        if stream.embedded_model is not None:
            return load_model(stream.embedded_model, path=f"{stream.path} (embedded model)")
        if not stream.has_model:
            return None
        raise InputError("this stream has no embedded model: give the model bundle with -m MODEL.vcmm",
                         stream.path)
    return None


def require_model(model: str | os.PathLike[str] | None) -> Any:
    """The bundle ``model`` names, for jobs that cannot run without one."""
    bundle = resolve_model(model)
    if bundle is None:
        raise InputError("this command needs a model: give -m MODEL.vcmm")
    return bundle


# ---------------------------------------------------------------------------- training
def load_model_config(config: str | os.PathLike[str] | Mapping[str, Any] | Any | None = None) -> Any:
    """A :class:`~vcm.models.ModelConfig` from an architecture file (``ARCH.json``), a dict,
    a config already made, or None (the defaults)."""
    from vcm.models import ModelConfig

    if config is None:
        return ModelConfig()
    if isinstance(config, ModelConfig):
        return config
    if isinstance(config, Mapping):
        return ModelConfig.from_dict(config)
    return ModelConfig.load(config)


def extremity_vertices(seq: MeshSequence, count: int = 5) -> list[int]:
    """The mesh vertex nearest the centre and ``count`` geodesic extremities (head, hands,
    feet of a body) on the first frame: where ``--latent-vertices extremities:N`` puts the
    latent vertices."""
    from vcm.models.latent_edit import geodesic_extremities

    if count < 1:
        raise InputError(f"extremities needs at least 1, got {count}")
    return geodesic_extremities(seq.read(0, 1)[0], seq.topology.edges(), count).tolist()


def train_model(positions: np.ndarray | MeshSequence, topology: Topology | None = None,
                config: str | os.PathLike[str] | Mapping[str, Any] | Any | None = None, *,
                latent_vertices: Sequence[int] | None = None, weight_bits: int | None = None,
                **settings: Any) -> Any:
    """Train an autoencoder on ``positions [T, V, 3]`` (or a sequence, whose topology is then
    used) and return its bundle.

    Args:
        config: architecture (see :func:`load_model_config`).
        latent_vertices: mesh vertex indices for the latent vertices (checked against the mesh).
        weight_bits: store the weights as N-bit integers (``bundle.compact(N)``).
        settings: passed to :func:`vcm.models.training.train`: ``settings=`` a
            ``TrainSettings`` and/or its fields as overrides (``epochs``, ``time_budget``, ``lr``,
            ``seed``, ``float16`` ...), and ``latent_names``, ``resume``, ``checkpoint``,
            ``progress``, ``log``.
    """
    from vcm.models.training import train

    if isinstance(positions, MeshSequence):
        topology = topology or positions.topology
        positions = positions.positions
    if topology is None:
        raise InputError("training needs the mesh's topology")
    cfg = load_model_config(config)
    if latent_vertices is not None:
        n = topology.n_vertices
        bad = [i for i in latent_vertices if not 0 <= i < n]
        if bad:
            raise InputError(f"--latent-vertices {bad[0]} is not a vertex index (the mesh has {n} vertices)")
        cfg = dataclasses.replace(cfg, latent_vertices=list(latent_vertices))
    bundle = train(positions, topology, cfg, **settings)
    return bundle.compact(weight_bits) if weight_bits is not None else bundle


def fit_pca(positions: np.ndarray | MeshSequence, topology: Topology | None = None, k: int = 16) -> Any:
    """A ``k``-component PCA model (a ``.vcmm`` of kind pca; seconds, no torch)."""
    from vcm.models.pca_bundle import PCABundle

    if isinstance(positions, MeshSequence):
        topology = topology or positions.topology
        positions = positions.positions
    if topology is None:
        raise InputError("a PCA model needs the mesh's topology")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputError(f"PCA needs at least 1 component, got {k}")
    return PCABundle.fit(positions, topology, k)


def fit_pca_ladder(positions: np.ndarray, topology: Topology, ks: Sequence[int]) -> dict[int, Any]:
    """PCA models of each of ``ks`` components from one fit: the SVD (the whole cost of a fit:
    25 s of CPU each on 512 frames of samba under load) is done once for the largest K, and
    each smaller model keeps its leading rows. The basis is quantised row by row, so each is
    byte for byte the model :func:`fit_pca` would fit with that K (tests/test_pipeline.py)."""
    largest = fit_pca(positions, topology, max(ks))
    return {k: largest.leading(k) for k in ks}
