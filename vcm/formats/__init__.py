"""Mesh-sequence file formats: one module per format, a registry keyed by extension.

Entry points: :func:`read_sequence`, :func:`write_sequence`, :func:`read_mesh`,
:func:`load_topology`, :func:`sequence_info`. See ``docs/formats.md`` for the formats and their options.
"""

from vcm.formats.atomic import atomic_directory, atomic_write
from vcm.formats.registry import known_extensions, natural_key, natural_sorted
from vcm.formats.sequence import ArraySource, FileListSource, FrameSource, MeshSequence
from vcm.formats.sequence_io import load_topology, read_mesh, read_sequence, sequence_info, write_sequence
from vcm.formats.topology import CellKind, Topology

__all__ = [
    "ArraySource",
    "CellKind",
    "FileListSource",
    "FrameSource",
    "MeshSequence",
    "Topology",
    "atomic_directory",
    "atomic_write",
    "known_extensions",
    "load_topology",
    "natural_key",
    "natural_sorted",
    "read_mesh",
    "read_sequence",
    "sequence_info",
    "write_sequence",
]
