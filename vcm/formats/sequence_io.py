"""Public entry points: :func:`read_sequence`, :func:`write_sequence`, :func:`read_mesh`,
:func:`load_topology`.

Inputs are resolved by extension through :mod:`vcm.formats.registry`:

- several one-mesh files (OBJ, PLY, OFF, MSH, VTU, VTK), a directory of them, or a glob
  pattern: a *frame set*, sorted naturally (``2.obj`` before ``10.obj``). The first frame is
  parsed fully; later frames are read lazily, chunk by chunk, through a
  :class:`~vcm.formats.sequence.FileListSource`, each checked against the first (vertex
  count and cells) when it is read;
- one multi-frame file (NPZ, PC2, MDD; PC2/MDD take their cells from ``topology``);
- one archive (``.tar``, ``.tar.gz``, ``.tar.xz`` ...) of frame files.
"""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Sequence
from pathlib import Path

from vcm.errors import InputError
from vcm.formats.atomic import atomic_directory, atomic_write
from vcm.formats.frames import (
    FrameLoader,
    check_frame_pattern,
    frame_file_names,
    frame_set,
    iter_encoded_frames,
    parse_first,
    read_bytes,
)
from vcm.formats.registry import (
    FrameFormat,
    SequenceFormat,
    by_name,
    check_file,
    find,
    known_extensions,
    lookup,
    natural_sorted,
)
from vcm.formats.sequence import MeshSequence
from vcm.formats.topology import Topology

__all__ = ["FrameLoader", "frame_file_names", "frame_set", "iter_encoded_frames", "load_topology",
           "parse_first", "read_bytes", "read_mesh", "read_sequence", "sequence_info", "write_sequence"]

PathLike = str | os.PathLike[str]

_GLOB_CHARS = re.compile(r"[*?\[]")


def _frame_files(paths: Sequence[str], topology: Topology | None) -> MeshSequence:
    fmts = {}
    for p in paths:
        fmt = lookup(p)
        if isinstance(fmt, SequenceFormat):
            raise InputError(f"holds a whole sequence; give it on its own, not with "
                             f"{len(paths) - 1} other files", p)
        fmts.setdefault(fmt.name, p)
    if len(fmts) > 1:
        raise InputError(f"frames mix formats ({', '.join(fmts)}): {', '.join(fmts.values())}")
    fmt = lookup(paths[0])
    for p in paths:
        if not os.path.isfile(p):
            raise InputError("no such file" if not os.path.exists(p) else "not a file", p)
    first = parse_first(fmt, paths[0])
    loader = FrameLoader(fmt, first, paths[0])
    return frame_set(paths, fmt, first, loader, topology)


def _expand(paths: Sequence[PathLike]) -> list[str]:
    """Directories become their mesh files, glob patterns their matches; naturally sorted."""
    out: list[str] = []
    for raw in paths:
        p = os.fspath(raw)
        if os.path.isdir(p):
            # "._x.obj" are macOS resource forks, not meshes.
            names = [os.path.join(p, n) for n in os.listdir(p) if not n.startswith("._")]
            mesh = [n for n in names if os.path.isfile(n) and find(n) is not None]
            frames = [n for n in mesh if isinstance(find(n), FrameFormat)]
            if not frames and len(mesh) == 1:
                out.extend(mesh)  # a directory holding one .npz/.pc2/archive
                continue
            if not frames:
                raise InputError("directory has no mesh files (known extensions: "
                                 f"{', '.join(known_extensions())})", p)
            out.extend(natural_sorted(frames))
        elif not os.path.exists(p) and _GLOB_CHARS.search(p):
            matches = natural_sorted(glob.glob(p))
            if not matches:
                raise InputError("pattern matches no files", p)
            out.extend(matches)
        elif not os.path.exists(p):
            raise InputError("no such file", p)
        else:
            out.append(p)
    # Shell globs arrive in lexicographic order (10.obj before 2.obj): sort naturally.
    return natural_sorted(dict.fromkeys(out))


def load_topology(path: PathLike) -> Topology:
    """The connectivity stored in a mesh file (OBJ/PLY/OFF/MSH/VTU/VTK) or an NPZ, e.g. the
    ``--topology FILE`` a PC2/MDD cache needs."""
    p = os.fspath(path)
    if os.path.isdir(p):
        raise InputError("is a directory, expected a mesh file for the topology", p)
    check_file(p)
    fmt = lookup(p)
    if isinstance(fmt, FrameFormat):
        return parse_first(fmt, p).topology
    if fmt.needs_topology:
        raise InputError("stores no cells; give an OBJ/PLY/OFF/VTU/MSH file as the topology", p)
    return fmt.read(Path(p), None).topology


def read_sequence(paths: Sequence[PathLike] | PathLike,
                  topology: PathLike | Topology | None = None, prim: str | None = None) -> MeshSequence:
    """Open a mesh sequence.

    Args:
        paths: one-mesh files (a frame set, naturally sorted), a directory of them, a glob
            pattern, one multi-frame file (``.npz``, ``.pc2``, ``.mdd``) or one archive
            (``.tar``, ``.tar.gz``, ``.tar.xz``, ``.tar.bz2``) of frame files. A single
            str/Path is accepted too.
        topology: a mesh file (or a :class:`Topology`) giving the cells; required for PC2 and
            MDD, checked against the cells of formats that have their own.
        prim: for a USD stage, the mesh prim to read (``"/World/Cloth"``); None chooses the
            one animated mesh (see :mod:`vcm.formats.usd`). Other inputs have no prims.

    Returns:
        A :class:`MeshSequence`; frame sets and caches are read lazily, chunk by chunk.

    Raises:
        InputError: naming the offending file: missing, empty or unreadable files, unknown
            extensions, frames that disagree with the first (vertex count or cells, raised
            when that frame is read), cache size mismatches, out-of-range cell indices.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if not paths:
        raise InputError("no input files given")
    files = _expand(paths)
    topo = topology if isinstance(topology, Topology) or topology is None \
        else load_topology(topology)
    fmt = lookup(files[0]) if len(files) == 1 else None
    if prim is not None:
        if fmt is None or fmt.name != "usd":
            raise InputError(f"--prim {prim}: only USD stages hold prims", files[0])
        from vcm.formats import usd

        return usd.read(Path(files[0]), topo, prim=prim)
    if isinstance(fmt, SequenceFormat):
        return fmt.read(Path(files[0]), topo)
    return _frame_files(files, topo)


def sequence_info(seq: MeshSequence) -> dict[str, object]:
    """What ``vcm info`` prints for a sequence, as :meth:`StreamReader.info` does for a stream
    and ``ModelBundle.info`` for a model: counts, cell kind, components, boundary and
    non-manifold edges, bounding box (one pass over the frames), frame rate, attributes and
    the topology hash. JSON-ready (plain numbers, lists and strings)."""
    topo = seq.topology
    lo, hi = seq.bbox()
    return {
        "source": seq.name,
        "frames": seq.n_frames,
        "vertices": seq.n_vertices,
        "cells": topo.n_cells,
        "cell_kind": topo.kind.value,
        **topo.stats(),
        "bbox_min": [round(float(x), 6) for x in lo],
        "bbox_max": [round(float(x), 6) for x in hi],
        "bbox_diagonal": round(float(((hi - lo) ** 2).sum() ** 0.5), 6),
        "frame_rate": seq.frame_rate,
        "attributes": sorted(seq.attributes),
        "topology_hash": topo.hash(),
    }


def read_mesh(path: PathLike) -> MeshSequence:
    """Read one file of any supported format (a one-mesh file gives a 1-frame sequence)."""
    return read_sequence([path])


# ------------------------------------------------------------------------ writing
def _write_frame_dir(seq: MeshSequence, out: Path, fmt: FrameFormat, progress: bool,
                     first_frame: int = 1, name: str | None = None) -> list[Path]:
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a directory", out)
    ext = fmt.extensions[0]
    names = frame_file_names(seq.n_frames, ext, first_frame, name)
    frames = iter_encoded_frames(seq, fmt, progress, desc=out.name)
    # Only the files written here are moved in: files already in the folder (the CLI refuses a
    # non-empty folder unless --force) are never deleted.
    with atomic_directory(out) as tmp:
        for i, data in frames:
            with open(os.path.join(tmp, names[i]), "wb") as f:
                f.write(data)
    return [out / n for n in names]


def write_sequence(seq: MeshSequence, out: PathLike, fmt: str | None = None,
                   progress: bool = False, first_frame: int = 1, name: str | None = None) -> list[Path]:
    """Write ``seq``; returns the files written.

    Args:
        seq: the sequence (read chunk by chunk, never all at once).
        out: ``.npz``; ``.pc2``/``.mdd`` (plus the topology as ``<stem>.obj``, or ``.vtu``
            for tetrahedra, next to it); ``.tar``/``.tar.gz``/``.tar.xz`` (frame files in an
            archive); a directory (or a path without extension) for per-frame files
            ``frame_00001.obj`` ...; or a single ``.obj``/``.ply``/``.off``/``.vtu``/``.msh``
            file when ``seq`` has one frame.
        fmt: format name or extension overriding ``out``'s (``"obj"``, ``"ply"``, ``"off"``,
            ``"vtu"``, ``"msh"`` for a directory of frames; ``"npz"``, ``"pc2"``, ``"mdd"``).
        progress: show a tqdm progress bar.
        first_frame: the number the first frame's file carries in a directory of frames
            (``frame_00001.obj`` for 1; a decoded range ``10:20`` passes 11 so every file keeps
            its number in the whole sequence). Other outputs ignore it.
        name: the per-frame file name as a pattern with one ``{frame}`` field
            (``"shot_{frame:04d}.obj"``, Houdini's ``$F4`` and Blender's ``####``); its
            extension picks the format unless ``fmt`` does. Only for a directory of frames.

    Every file is written atomically; a directory of frames appears only once complete.
    Vertex order and cells (quads, polygons) are kept exactly.
    """
    dir_hint = os.fspath(out).endswith(("/", os.sep))  # "frames/" means a directory
    out = Path(out)
    if name is not None:
        check_frame_pattern(name)
        if not dir_hint and find(out) is not None and not out.is_dir():
            raise InputError("--name names the files of a folder of frames; this output is one file", out)
        named = find(name)
        if fmt is None and not isinstance(named, FrameFormat):
            raise InputError(f"--name {name!r} needs a per-frame extension (.obj, .ply, .off, .vtu ...)")
        if fmt is not None and named is not None and named is not by_name(fmt):
            raise InputError(f"--name {name!r} and --format {fmt} disagree")
        f = by_name(fmt) if fmt is not None else named
        if not isinstance(f, FrameFormat):
            raise InputError(f"--name needs a per-frame format, not {f.name}", out)
    elif fmt is not None:
        f = by_name(fmt)
    else:
        f = None if dir_hint else find(out)
        if f is None:
            if out.suffix and not out.is_dir() and not dir_hint:
                lookup(out)  # raises: unknown extension, listing the known ones
            f = by_name("obj")
    if isinstance(f, SequenceFormat):
        if f.write is None:
            raise InputError(f"no writer for {f.name}", out)
        return f.write(seq, out, progress)
    if f.writes_kinds is not None and seq.topology.kind.value not in f.writes_kinds:
        raise InputError(f"{f.name} cannot store {seq.topology.kind.value} cells "
                         f"(use one of: npz, vtu, msh)", out)
    if name is None and find(out) is f and not out.is_dir() and not dir_hint:
        if seq.n_frames != 1:
            raise InputError(f"{seq.n_frames} frames cannot go in one {out.suffix} file; give "
                             f"a directory (frames are written as frame_00001{out.suffix} ...)",
                             out)
        data = next(iter_encoded_frames(seq, f))[1]
        with atomic_write(out) as fh:
            fh.write(data)
        return [out]
    return _write_frame_dir(seq, out, f, progress, first_frame, name)
