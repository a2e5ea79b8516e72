"""The door: the one layer the CLI, ``vcm archive`` and the Python API (:mod:`vcm.api`) call.
It composes :mod:`vcm.formats`, :mod:`vcm.models` and :mod:`vcm.codec`, so that its callers
import none of the latter two; numpy arrays and :class:`~vcm.formats.MeshSequence` cross it.

- models (:mod:`.models`): :func:`load_model` (the one loader, either kind, path or bytes),
  :func:`resolve_model` (by path, by the hash a stream records in a folder, or the decoder a
  stream embeds), :func:`train_model`, :func:`fit_pca`, :func:`load_model_config`,
  :func:`extremity_vertices`, and :class:`BundleModel` (a bundle as the codec's model);
- bounds (:mod:`.bounds`): :func:`parse_error` (``"0.01%"`` style), :func:`default_max_error`
  (Draco-11's error), :func:`coding_params` (the settings, checked once);
- compression (:mod:`.compressing`): :func:`compress_sequence` (to a file or a file object,
  ``model_kind`` none / pca / ae / auto, ``lossless``, ``threads``), :func:`encode_sequence_bytes`;
- decompression (:mod:`.decoding`): :func:`open_decoded` (a stream, file or bytes, as a lazy
  sequence decoded chunk by chunk), :func:`decompress_stream` (to files carrying each
  frame's number), :func:`verify_stream` (largest difference from a source);
- editing (:mod:`.editing`): latent files, :func:`mix_frames`, :func:`interpolate_frames`,
  :func:`latent_regions`;
- preview (:mod:`.preview`): :func:`compress_to_mean_error` (``vcm compress --mean-error``: no
  model, PCA or the given model, whichever self-contained stream is smallest);
- :func:`describe` (``vcm info``) and :func:`bench` (:mod:`.describing`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: Where each name lives. The modules are imported on first use, so that ``vcm info`` of a
#: sequence (which needs ``describe`` only) does not pay for importing the codec.
_HOMES = {
    "CompressReport": "vcm.codec",
    **dict.fromkeys(("DEFAULT_BITS", "check_threads", "coding_params", "default_max_error", "is_share",
                     "lossless_available", "parse_error"), "vcm.pipeline.bounds"),
    **dict.fromkeys(("AUTO_MODEL_MIN_FRAMES", "MODEL_KINDS", "PCA_COMPONENTS", "CompressChoice", "choose_pca",
                     "compress_sequence", "encode_sequence_bytes"), "vcm.pipeline.compressing"),
    **dict.fromkeys(("StreamSource", "decompress_stream", "open_decoded", "verify_stream"),
                    "vcm.pipeline.decoding"),
    **dict.fromkeys(("bench", "describe"), "vcm.pipeline.describing"),
    **dict.fromkeys(("PreviewResult", "compress_to_mean_error"), "vcm.pipeline.preview"),
    **dict.fromkeys(("decode_latents", "encode_latents", "interpolate_frames", "latent_regions", "latent_rows",
                     "mix_frames", "read_frame"), "vcm.pipeline.editing"),
    **dict.fromkeys(("BundleModel", "extremity_vertices", "fit_pca", "load_model", "load_model_config",
                     "require_model", "resolve_model", "train_model"), "vcm.pipeline.models"),
}

__all__ = [
    "AUTO_MODEL_MIN_FRAMES",
    "BundleModel",
    "CompressChoice",
    "CompressReport",
    "DEFAULT_BITS",
    "MODEL_KINDS",
    "PCA_COMPONENTS",
    "PreviewResult",
    "StreamSource",
    "bench",
    "check_threads",
    "choose_pca",
    "coding_params",
    "compress_sequence",
    "compress_to_mean_error",
    "decode_latents",
    "decompress_stream",
    "default_max_error",
    "describe",
    "encode_latents",
    "encode_sequence_bytes",
    "extremity_vertices",
    "fit_pca",
    "interpolate_frames",
    "is_share",
    "latent_regions",
    "latent_rows",
    "load_model",
    "load_model_config",
    "lossless_available",
    "mix_frames",
    "open_decoded",
    "parse_error",
    "read_frame",
    "require_model",
    "resolve_model",
    "train_model",
    "verify_stream",
]

if TYPE_CHECKING:  # pragma: no cover
    from vcm.codec import CompressReport
    from vcm.pipeline.bounds import (
        DEFAULT_BITS,
        check_threads,
        coding_params,
        default_max_error,
        is_share,
        lossless_available,
        parse_error,
    )
    from vcm.pipeline.compressing import (
        AUTO_MODEL_MIN_FRAMES,
        MODEL_KINDS,
        PCA_COMPONENTS,
        CompressChoice,
        choose_pca,
        compress_sequence,
        encode_sequence_bytes,
    )
    from vcm.pipeline.decoding import StreamSource, decompress_stream, open_decoded, verify_stream
    from vcm.pipeline.describing import bench, describe
    from vcm.pipeline.editing import (
        decode_latents,
        encode_latents,
        interpolate_frames,
        latent_regions,
        latent_rows,
        mix_frames,
        read_frame,
    )
    from vcm.pipeline.models import (
        BundleModel,
        extremity_vertices,
        fit_pca,
        load_model,
        load_model_config,
        require_model,
        resolve_model,
        train_model,
    )
    from vcm.pipeline.preview import PreviewResult, compress_to_mean_error


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'vcm.pipeline' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # once found, an ordinary attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
