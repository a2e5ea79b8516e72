"""vcm: compression codec and file-format tool for registered mesh sequences.

Subpackages:

- :mod:`vcm.formats` reads and writes mesh sequences (OBJ/PLY/OFF frame sets, NPZ, PC2, MDD,
  Gmsh, VTK) into one in-memory type, :class:`vcm.formats.MeshSequence`.
- :mod:`vcm.models` builds the graph hierarchy and the fully convolutional mesh autoencoder,
  trains it, exports it to ONNX and reads/writes the ``.vcmm`` model bundle.
- :mod:`vcm.codec` quantises and entropy codes latents into ``.vcm`` streams, and holds the
  Draco / PCA / temporal-delta baselines.
- :mod:`vcm.pipeline` composes them (the CLI, archive and bench call it); :mod:`vcm.cli` is
  the ``vcm`` command line.

The two-call API: ``vcm.compress(frames_or_paths, out, cells=None, max_error=None,
model=None)`` and ``vcm.decompress(path, frames=None) -> (positions, cells)``.
"""

__version__ = "0.2.0"


def compress(*args, **kwargs):  # noqa: D103 - documented in vcm.api
    from vcm.api import compress as _compress

    return _compress(*args, **kwargs)


def decompress(*args, **kwargs):  # noqa: D103 - documented in vcm.api
    from vcm.api import decompress as _decompress

    return _decompress(*args, **kwargs)


compress.__doc__ = "Compress a registered sequence into a .vcm stream (see :func:`vcm.api.compress`)."
decompress.__doc__ = "Decode a .vcm stream to (positions, cells) (see :func:`vcm.api.decompress`)."
