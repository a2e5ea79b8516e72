"""Stream codec for registered mesh sequences (see docs/codec.md, docs/format.md (section 3)).

The codec never imports torch or ``vcm.models``: a model is anything that follows
:class:`~vcm.codec.model.LatentModel` (numpy in, numpy out), or None.
"""

from vcm.codec.encoder import CompressReport, compress
from vcm.codec.model import CallableModel, LatentModel
from vcm.codec.params import CodecParams, auto_chunk_frames
from vcm.codec.reader import StreamReader, open_stream
from vcm.codec.stream import StreamHeader

__all__ = [
    "CallableModel",
    "CodecParams",
    "CompressReport",
    "LatentModel",
    "StreamHeader",
    "StreamReader",
    "compress",
    "auto_chunk_frames",
    "open_stream",
]
