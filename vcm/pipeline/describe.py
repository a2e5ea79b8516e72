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
from vcm.pipeline.models import load_model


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
          progress: Callable[[str], None] | None = None) -> str:
    """The rate-distortion table (markdown) of vcm against Draco, SZ3, ZFP, PCA and delta
    coding on the last ``test_fraction`` of ``seq``; writes ``PREFIX.md``, ``.png``, ``.json``."""
    from vcm.codec.bench import bench_sequence

    if not 0 < test_fraction < 1:
        raise InputError(f"--test-fraction must be between 0 and 1, got {test_fraction}")
    if model is not None:
        model.check_topology(seq.topology, what=seq.name or None)
    return bench_sequence(seq.positions, seq.topology, model, test_fraction=test_fraction,
                          output_prefix=output_prefix, quick=quick, title=title or seq.name,
                          progress=progress)
