"""The format registry: which module reads and writes which file extension.

Three kinds of format are registered, each by the extensions it owns:

- :class:`FrameFormat`: one mesh per file (OBJ, PLY, OFF, Gmsh, VTK). A set of such files
  is a sequence. A frame format parses *bytes*, so a frame inside a tar archive is read
  without unpacking it, and offers a positions-only fast path for every frame after the
  first that also checks the cells against the first frame's.
- :class:`SequenceFormat`: one file holds every frame (NPZ, PC2, MDD, USD).
- archives (``.tar``, ``.tar.xz`` ...): a set of frame files in one file; handled by
  :mod:`vcm.formats.tar_frames` and registered as a :class:`SequenceFormat`.

Format modules register themselves when imported; :func:`lookup` imports the built-in ones
on first use so that ``import vcm.formats`` stays cheap (meshio is imported only when a
Gmsh/VTK file is actually touched, pxr only when a USD file is).
"""

from __future__ import annotations

import importlib
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from vcm.errors import InputError
from vcm.formats.sequence import ArraySource, MeshSequence
from vcm.formats.topology import Topology

_BUILTIN_MODULES = (
    "vcm.formats.obj",
    "vcm.formats.ply",
    "vcm.formats.off",
    "vcm.formats.meshio_formats",
    "vcm.formats.npz",
    "vcm.formats.pc2",
    "vcm.formats.mdd",
    "vcm.formats.tar_frames",
    "vcm.formats.usd",
)


@dataclass
class MeshData:
    """One parsed frame.

    Attributes:
        positions: float32 ``[V, 3]``.
        topology: the frame's connectivity.
        attributes: per-vertex arrays ``name -> [V, k]`` (e.g. OBJ vertex colours ``rgb``).
        cells_key: a format-specific fingerprint of the raw cell records (e.g. a hash of an
            OBJ file's ``f`` lines), so later frames can be checked without parsing cells.
    """

    positions: np.ndarray
    topology: Topology
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    cells_key: bytes | None = None


#: ``parse(data, name) -> MeshData``: parse one file's bytes; ``name`` is for messages.
Parser = Callable[[bytes, str], MeshData]
#: ``parse_positions(data, name, first, first_name) -> [V, 3]``: positions of a later frame,
#: raising :class:`InputError` when its vertex count or cells differ from ``first``.
PositionsParser = Callable[[bytes, str, MeshData, str], np.ndarray]
#: ``encode(positions [V,3], attributes or None) -> bytes``: one frame's file.
Encoder = Callable[[np.ndarray, "dict[str, np.ndarray] | None"], bytes]
#: ``make_encoder(topology) -> Encoder``: built once per sequence so the cell records are
#: formatted once, not per frame.
EncoderFactory = Callable[[Topology], Encoder]


@dataclass(frozen=True)
class FrameFormat:
    """A one-mesh-per-file format."""

    name: str
    extensions: tuple[str, ...]
    parse: Parser
    parse_positions: PositionsParser
    make_encoder: EncoderFactory | None = None
    #: ``read_file(path) -> MeshData`` for libraries that only read paths (meshio); when
    #: set, files on disk are read with it and archive members go through :attr:`parse`.
    read_file: Callable[[str], MeshData] | None = None
    #: Cell kinds the writer can store (``None``: all).
    writes_kinds: frozenset[str] | None = None
    description: str = ""


@dataclass(frozen=True)
class SequenceFormat:
    """A format whose single file holds every frame (or an archive of frame files)."""

    name: str
    extensions: tuple[str, ...]
    #: ``read(path, topology) -> MeshSequence``; ``topology`` comes from ``--topology FILE``.
    read: Callable[[Path, Topology | None], MeshSequence]
    #: ``write(seq, path, progress) -> written paths``.
    write: Callable[[MeshSequence, Path, bool], list[Path]] | None = None
    #: True when the file stores no cells (PC2, MDD): a topology file is required.
    needs_topology: bool = False
    description: str = ""


Format = FrameFormat | SequenceFormat

_REGISTRY: dict[str, Format] = {}
_BY_NAME: dict[str, Format] = {}
_loaded = False


def register(fmt: Format) -> None:
    """Register ``fmt`` under each of its extensions (lower case, with the leading dot)."""
    for ext in fmt.extensions:
        _REGISTRY[ext.lower()] = fmt
    _BY_NAME[fmt.name] = fmt


def _ensure_loaded() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for mod in _BUILTIN_MODULES:
            importlib.import_module(mod)


def known_extensions() -> list[str]:
    """Every registered extension, sorted."""
    _ensure_loaded()
    return sorted(_REGISTRY)


def frame_extensions() -> list[str]:
    """Extensions of the one-mesh-per-file formats, sorted."""
    _ensure_loaded()
    return sorted(e for e, f in _REGISTRY.items() if isinstance(f, FrameFormat))


def extension_of(path: str | os.PathLike[str]) -> str:
    """The registered extension ``path`` ends with (longest match, e.g. ``.tar.xz``), or its
    last suffix (lower case) when none is registered."""
    _ensure_loaded()
    name = os.path.basename(os.fspath(path)).lower()
    best = ""
    for ext in _REGISTRY:
        if name.endswith(ext) and len(ext) > len(best) and len(name) > len(ext):
            best = ext
    return best or Path(name).suffix


def find(path: str | os.PathLike[str]) -> Format | None:
    """The format registered for ``path``'s extension, or ``None``."""
    return _REGISTRY.get(extension_of(path))


def lookup(path: str | os.PathLike[str]) -> Format:
    """The format for ``path``; :class:`InputError` listing the known extensions otherwise."""
    fmt = find(path)
    if fmt is None:
        ext = extension_of(path) or "(none)"
        raise InputError(
            f"unknown file extension {ext}; known: {', '.join(known_extensions())}", path)
    return fmt


def by_name(name: str) -> Format:
    """A format by its name (``"obj"``, ``"npz"`` ...) or one of its extensions."""
    _ensure_loaded()
    key = name.lower().lstrip(".")
    fmt = _BY_NAME.get(key) or _REGISTRY.get("." + key)
    if fmt is None:
        raise InputError(
            f"unknown format {name!r}; known: {', '.join(sorted(_BY_NAME))}")
    return fmt


_T = TypeVar("_T", str, Path)
_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str | os.PathLike[str]) -> tuple[str | int, ...]:
    """Sort key putting ``2.obj`` before ``10.obj`` (digit runs compare as numbers)."""
    parts = _DIGITS.split(os.fspath(name))
    # re.split with a capture group alternates text, number, text ... so equal positions
    # always hold the same type and tuples compare without TypeError.
    key = tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts))
    return key + (os.fspath(name),)  # "a01" vs "a1": fall back to the raw name, stably


def natural_sorted(names: Iterable[_T]) -> list[_T]:
    """``names`` sorted with :func:`natural_key`."""
    return sorted(names, key=natural_key)


# --------------------------------------------------------------------- frame consistency
def cells_difference(cells: Topology, first: Topology) -> str | None:
    """How ``cells`` differs from ``first`` in one phrase (``None`` when identical)."""
    if cells.kind is not first.kind:
        return f"cells are {cells.kind.value}s, the first frame's are {first.kind.value}s"
    word = "cells" if cells.kind.value in ("tetra", "edge") else "faces"
    if cells.n_cells != first.n_cells:
        return f"has {cells.n_cells} {word}, the first frame has {first.n_cells}"
    if cells.sizes is not None and first.sizes is not None:
        bad = np.flatnonzero(cells.sizes != first.sizes)
        if bad.size:
            return f"{word} differ from the first frame (first at face {int(bad[0])}: "\
                f"{int(cells.sizes[bad[0]])} corners, not {int(first.sizes[bad[0]])})"
        diff = np.flatnonzero(cells.cells != first.cells)
        if diff.size:
            face = int(np.searchsorted(np.cumsum(first.sizes), diff[0], side="right"))
            return f"{word} differ from the first frame (first at face {face})"
        return None
    rows = np.flatnonzero((cells.cells != first.cells).any(axis=1))
    if rows.size:
        return f"{word} differ from the first frame (first at {word[:-1]} {int(rows[0])})"
    return None


def check_vertex_count(n: int, name: str, first: MeshData, first_name: str) -> None:
    """Raise :class:`InputError` naming ``name`` when it has another vertex count."""
    if n != first.topology.n_vertices:
        raise InputError(f"has {n} vertices, {first_name} has {first.topology.n_vertices}", name)


def check_cells(topology: Topology, name: str, first: MeshData, first_name: str) -> None:
    """Raise :class:`InputError` naming ``name`` when its cells differ from ``first``'s."""
    check_vertex_count(topology.n_vertices, name, first, first_name)
    why = cells_difference(topology, first.topology)
    if why:
        raise InputError(why.replace("the first frame", first_name), name)


def with_path(err: InputError, name: str) -> InputError:
    """``err`` re-targeted at ``name`` when it carries no path (e.g. from :class:`Topology`)."""
    return err if err.path else InputError(err.message, name)


class CacheSource(ArraySource):
    """An :class:`~vcm.formats.sequence.ArraySource` (typically over a ``np.memmap``) whose
    frames are named ``"<path> (frame i)"``, so errors about a frame name the file."""

    def __init__(self, positions: np.ndarray, path: str | os.PathLike[str]) -> None:
        super().__init__(positions)
        self.path = os.fspath(path)

    def frame_name(self, index: int) -> str:
        return f"{self.path} (frame {index})"


def write_positions(f, seq: MeshSequence, dtype: str, desc: str, progress: bool = False) -> None:
    """Stream every frame's positions into ``f`` as ``dtype`` (``"<f4"``, ``">f4"``), chunk by
    chunk, so a cache larger than memory can be written."""
    from vcm.formats.progress import bar as progress_bar

    with progress_bar(seq.n_frames, "frame", desc, progress) as bar:
        for _, block in seq.chunks():
            f.write(np.ascontiguousarray(block, dtype).tobytes())
            bar.update(len(block))


def check_file(path: str | os.PathLike[str]) -> None:
    """InputError unless ``path`` is an existing, non-empty regular file."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise InputError("no such file", p)
    if os.path.isdir(p):
        raise InputError("is a directory, expected a file", p)
    if os.path.getsize(p) == 0:
        raise InputError("empty file", p)
