"""vcm: compression codec and file-format tool for registered mesh sequences.

Subpackages:

- :mod:`vcm.formats` reads and writes mesh sequences (OBJ/PLY/OFF frame sets, NPZ, PC2, MDD,
  Gmsh, VTK) into one in-memory type, :class:`vcm.formats.MeshSequence`.
- :mod:`vcm.models` builds the graph hierarchy and the fully convolutional mesh autoencoder,
  trains it, exports it to ONNX and reads/writes the ``.vcmm`` model bundle.
- :mod:`vcm.codec` quantises and entropy codes latents into ``.vcm`` streams, and holds the
  Draco / PCA / temporal-delta baselines.
- :mod:`vcm.pipeline` composes them: the one door the CLI, archive and the API call;
  :mod:`vcm.cli` is the ``vcm`` command line.

The API (:mod:`vcm.api`): files with ``vcm.compress(frames_or_paths, out, cells=None,
max_error=None, model=None, lossless=False, threads=None)`` and ``vcm.decompress(path,
frames=None) -> (positions, cells)``; bytes with ``vcm.encode(positions, cells, max_error=None)
-> bytes`` and ``vcm.decode(data) -> Decoded(positions, cells, sizes)``. ``max_error=0`` (or
``lossless=True``) decodes bit for bit.
"""

__version__ = "0.8.0"


def compress(*args, **kwargs):  # noqa: D103 - documented in vcm.api
    from vcm.api import compress as _compress

    return _compress(*args, **kwargs)


def decompress(*args, **kwargs):  # noqa: D103 - documented in vcm.api
    from vcm.api import decompress as _decompress

    return _decompress(*args, **kwargs)


def encode(*args, **kwargs):  # noqa: D103 - documented in vcm.api
    from vcm.api import encode as _encode

    return _encode(*args, **kwargs)


def decode(*args, **kwargs):  # noqa: D103 - documented in vcm.api
    from vcm.api import decode as _decode

    return _decode(*args, **kwargs)


def __getattr__(name: str):
    # Decoded is vcm.api's result type; imported on use so that `import vcm` stays light.
    if name == "Decoded":
        from vcm.api import Decoded

        return Decoded
    raise AttributeError(f"module 'vcm' has no attribute {name!r}")


compress.__doc__ = "Compress a registered sequence into a .vcm stream (see :func:`vcm.api.compress`)."
decompress.__doc__ = "Decode a .vcm stream to (positions, cells) (see :func:`vcm.api.decompress`)."
encode.__doc__ = "Positions and cells as the bytes of a .vcm stream (see :func:`vcm.api.encode`)."
decode.__doc__ = "The bytes of a .vcm stream as Decoded(positions, cells, sizes) (see :func:`vcm.api.decode`)."
