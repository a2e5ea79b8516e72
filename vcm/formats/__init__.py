"""Mesh-sequence file formats: one module per format, a registry keyed by extension."""

from vcm.formats.sequence import ArraySource, FileListSource, FrameSource, MeshSequence
from vcm.formats.topology import CellKind, Topology

__all__ = ["ArraySource", "CellKind", "FileListSource", "FrameSource", "MeshSequence", "Topology"]
