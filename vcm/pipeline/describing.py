"""Looking at files and comparing codecs: :func:`describe` (what ``vcm info`` prints for a
stream, a model, a latent file or a sequence) and :func:`bench` (the rate-distortion report)."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from vcm.errors import InputError
from vcm.formats import MeshSequence, read_sequence
from vcm.formats.latent_file import is_latent_file, read_latents
from vcm.formats.sequence_io import sequence_info
from vcm.pipeline.models import fit_pca, load_model

#: PCA components of the "vcm + PCA" curve of :func:`bench`.
RD_PCA_COMPONENTS = 16


def describe(paths: Sequence[str | os.PathLike[str]], topology: str | os.PathLike[str] | None = None,
             prim: str | None = None) -> dict[str, Any]:
    """A JSON-ready summary: of a ``.vcm`` stream (``StreamReader.info``), a ``.vcmm`` model
    (``info()`` of either kind), a latent file, or else the sequence ``paths`` name
    (:func:`vcm.formats.sequence_io.sequence_info`)."""
    if len(paths) == 1:
        path = os.fspath(paths[0])
        if path.endswith(".vcm"):
            from vcm.codec import open_stream

            return open_stream(path).info()
        if path.endswith(".vcmm"):
            return load_model(path).info()
        if path.endswith(".npz") and is_latent_file(path):
            return read_latents(path).info()
    return sequence_info(read_sequence(list(paths), topology=topology, prim=prim))


def bench(seq: MeshSequence, model: Any | None = None, *, test_fraction: float = 0.2,
          output_prefix: str | Path = "bench", quick: bool = False, title: str = "",
          progress: Callable[[str], None] | None = None, frames_per_topology: int | None = None,
          curves: bool = True, pca_components: int = RD_PCA_COMPONENTS) -> str:
    """The rate-distortion report (markdown) of vcm against Draco, SZ3, ZFP, PCA and delta
    coding on the last ``test_fraction`` of ``seq``; writes ``PREFIX.md``, ``.png``, ``.json``.

    ``curves`` (default): every codec swept over mean errors of 0.01-2 % of the bbox diagonal,
    vcm with no model, with a PCA basis of ``pca_components`` fitted on the first frames (as
    ``vcm compress`` stores it) and with ``model``; rates count the model / basis once over
    ``frames_per_topology`` frames (default: the sequence's own count). Without ``curves``:
    the fixed table of :func:`vcm.codec.bench.standard_codecs` (side bytes over 1,000 frames).
    """
    from vcm.codec.bench import bench_sequence, split_frames

    if not 0 < test_fraction < 1:
        raise InputError(f"--test-fraction must be between 0 and 1, got {test_fraction}")
    if frames_per_topology is not None and (isinstance(frames_per_topology, bool) or frames_per_topology < 1):
        raise InputError(f"--frames-per-topology must be a positive whole number, got {frames_per_topology}")
    if model is not None:
        model.check_topology(seq.topology, what=seq.name or None)
    positions = seq.positions
    pca_model = None
    if curves and len(positions) >= 3:
        train, _ = split_frames(positions, test_fraction)
        if len(train) > 1:
            pca_model = fit_pca(train, seq.topology, min(pca_components, len(train) - 1))
    return bench_sequence(positions, seq.topology, model, test_fraction=test_fraction,
                          output_prefix=output_prefix, quick=quick, title=title or seq.name,
                          progress=progress, curves=curves, frames_per_topology=frames_per_topology,
                          pca_model=pca_model)
