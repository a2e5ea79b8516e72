"""Stream codec for registered mesh sequences (see docs/codec.md, docs/format.md (section 3)).

The codec never imports torch or ``vcm.models``: it takes the autoencoder as
``encode``/``decode`` callables on numpy arrays.
"""

from vcm.codec.latent_codec import CompressReport, StreamReader, compress, open_stream
from vcm.codec.stream import StreamHeader

__all__ = ["CompressReport", "StreamHeader", "StreamReader", "compress", "open_stream"]
