"""vcm: compression codec and file-format tool for registered mesh sequences.

Subpackages:

- :mod:`vcm.formats` reads and writes mesh sequences (OBJ/PLY/OFF frame sets, NPZ, PC2, MDD,
  Gmsh, VTK) into one in-memory type, :class:`vcm.formats.MeshSequence`.
- :mod:`vcm.models` builds the graph hierarchy and the fully convolutional mesh autoencoder,
  trains it, exports it to ONNX and reads/writes the ``.vcmm`` model bundle.
- :mod:`vcm.codec` quantises and entropy codes latents into ``.vcm`` streams, and holds the
  Draco / PCA / temporal-delta baselines.
- :mod:`vcm.cli` is the ``vcm`` command line.
"""

__version__ = "0.1.0"
