"""Latent editing: frames to latent codes and back, regions swapped between two shapes
(:func:`mix_frames`), a localized interpolation (:func:`interpolate_frames`) and the region
each latent vertex governs (:func:`latent_regions`). Everything takes a loaded bundle (see
:func:`vcm.pipeline.load_model`) and numpy arrays."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from vcm.errors import InputError, TopologyMismatchError
from vcm.formats import MeshSequence, read_sequence
from vcm.formats.latent_file import LatentFile, read_latents, write_latents


def latent_rows(bundle: Any, text: str, what: str) -> list[int]:
    """``"3,head"`` → latent rows, by index or by the names stored in the model."""
    rows = [bundle.latent_row(t.strip()) for t in text.split(",") if t.strip()]
    if not rows:
        raise InputError(f"{what} needs at least one latent vertex")
    return rows


def read_frame(path: str | os.PathLike[str], bundle: Any) -> np.ndarray:
    """The first frame of the mesh file ``path`` as ``[1, V, 3]``, checked against ``bundle``'s mesh."""
    seq = read_sequence([path])
    bundle.check_topology(seq.topology, what=os.fspath(path))
    return seq.read(0, 1)


def encode_latents(seq: MeshSequence, bundle: Any, output: str | os.PathLike[str],
                   progress: Callable[[int], None] | None = None) -> np.ndarray:
    """Encode every frame of ``seq`` to latent codes ``[T, R, C]`` and write them as a latent
    file (docs/format.md); ``progress(n)`` is told of each chunk's frames. Returns the codes."""
    bundle.check_topology(seq.topology, what=seq.name or None)
    z = np.empty((seq.n_frames, *bundle.latent_shape), np.float32)
    for start, chunk in seq.chunks(256):
        z[start:start + len(chunk)] = bundle.encode(chunk)
        if progress is not None:
            progress(len(chunk))
    write_latents(output, z, bundle.latent_vertices, bundle.has_global_row, bundle.decoder_hash,
                  seq.frame_names)
    return z


def decode_latents(path: str | os.PathLike[str], bundle: Any) -> tuple[LatentFile, MeshSequence]:
    """A latent file (maybe edited) decoded by ``bundle``, which must be the model that made it."""
    lat = read_latents(path)
    if lat.model_hash != bundle.decoder_hash:
        raise TopologyMismatchError("these latents were made by another model (model hash "
                                    f"{lat.model_hash[:12]}..., the model given is "
                                    f"{bundle.decoder_hash[:12]}...)", os.fspath(path))
    return lat, MeshSequence.from_arrays(bundle.decode(lat.latents), bundle.topology)


def mix_frames(bundle: Any, a: np.ndarray, b: np.ndarray, rows: Sequence[int]) -> np.ndarray:
    """Shape ``a`` with the latent vertices ``rows`` taken from ``b`` (``[1, V, 3]`` each)."""
    from vcm.models.latent_edit import mix_latents

    return bundle.decode(mix_latents(bundle.encode(a), bundle.encode(b), rows, bundle.n_latent_vertices))


def interpolate_frames(bundle: Any, a: np.ndarray, b: np.ndarray, rows: Sequence[int],
                       steps: int) -> np.ndarray:
    """``steps`` frames from ``a`` to ``b`` moving only the latent vertices ``rows``."""
    from vcm.models.latent_edit import interpolate_latents

    if steps < 2:
        raise InputError(f"--steps must be at least 2, got {steps}")
    z = interpolate_latents(bundle.encode(a), bundle.encode(b), rows, steps, bundle.n_latent_vertices)
    return bundle.decode(z)


def latent_regions(bundle: Any, export: str | os.PathLike[str] | None = None
                   ) -> tuple[list[dict[str, Any]], list[str]]:
    """One row per latent vertex (index, name, mesh vertex, position, region size and share,
    locality), measured by perturbing each code through the decoder; with ``export``, the
    template coloured by region is written there (and a PNG render beside it). Returns the
    rows and the files written."""
    from vcm.models.latent_edit import receptive_fields, write_receptive_mesh

    fields = receptive_fields(bundle)
    rows = [{**r, "name": bundle.latent_names[r["latent"]]} for r in fields.table()]
    written = [str(p) for p in write_receptive_mesh(bundle, fields, os.fspath(export))] if export else []
    return rows, written
