"""Deprecated home of the stream codec, kept as re-exports for code that still imports it.

The codec now lives in stages: :mod:`vcm.codec.params`, :mod:`~vcm.codec.chunk`,
:mod:`~vcm.codec.step_search`, :mod:`~vcm.codec.encoder`, :mod:`~vcm.codec.reader`.
Import from :mod:`vcm.codec` instead.
"""

from vcm.codec.chunk import KIND_LATENTS, chunk_kind_name, recon_crc
from vcm.codec.encoder import CompressReport, compress
from vcm.codec.params import CodecParams, auto_chunk_frames
from vcm.codec.reader import StreamReader, open_stream
from vcm.codec.step_search import DEFAULT_ERROR_MARGIN
from vcm.codec.stream import TEMPORAL_CODES

__all__ = [
    "DEFAULT_ERROR_MARGIN", "KIND_LATENTS", "TEMPORAL_CODES", "CodecParams", "CompressReport", "StreamReader",
    "auto_chunk_frames", "chunk_kind_name", "compress", "open_stream", "recon_crc",
]
