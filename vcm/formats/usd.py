"""Pixar USD stages (``.usd``, ``.usda``, ``.usdc``) through ``usd-core`` (``pxr``, optional).

Reading takes one ``UsdGeomMesh`` of the stage:

- frames are the time samples of its ``points`` attribute, one frame per sample, read lazily
  (a chunk at a time, like the other cache sources); a mesh whose ``points`` has no time
  samples is one frame (its default value);
- cells are ``faceVertexCounts`` / ``faceVertexIndices``: all triangles → TRIANGLE, all
  quads → QUAD, mixed → POLYGON. Indices are kept in file order (``orientation`` is not
  applied, so a ``leftHanded`` mesh keeps its winding);
- the frame rate is ``timeCodesPerSecond`` (or ``framesPerSecond`` when only that is
  authored) divided by the spacing of the samples when they are evenly spaced; ``None``
  when the stage authors neither or the samples are uneven;
- which mesh: ``prim`` (``read_sequence(paths, prim=...)``, the CLI's ``--prim /path``);
  without it the one mesh whose ``points`` is animated, else the only mesh; several
  candidates are an error listing them.

Points are read as authored, in the mesh's own space (transforms are not applied).
Everything is checked as untrusted input: face counts at least 3 and summing to the index
count, indices within the points, the same point count at every time code (the differing
one is named), NaN/Inf refused, an unresolvable sublayer or reference refused. vcm's own
allocations are one chunk of frames; parsing the file itself is pxr's (a ``.usda`` is
parsed whole when opened, a ``.usdc`` reads each sample on demand).

Writing defines one mesh ``/Mesh`` (the default prim, ``subdivisionScheme = "none"``) with
the sequence's faces and one ``points`` (and ``extent``) time sample per frame at time codes
``0 .. T-1``; ``timeCodesPerSecond`` and ``framesPerSecond`` are the frame rate when the
sequence has one (nothing is authored otherwise, so it reads back as ``None``). ``.usda`` is
written as text, ``.usd`` and ``.usdc`` as crate (binary). The layer is built in memory and
exported to a temporary file renamed over the output on success.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import struct
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vcm.errors import InputError
from vcm.formats.atomic import atomic_write
from vcm.formats.registry import SequenceFormat, check_file, register, with_path
from vcm.formats.sequence import FrameSource, MeshSequence
from vcm.formats.topology import CellKind, Topology

#: Prim path of the mesh the writer defines.
WRITE_PRIM = "/Mesh"
#: Meshes named in a "which one?" error before "and N more".
_LISTED = 8
#: Cell kinds a UsdGeomMesh stores.
_MESH_KINDS = (CellKind.TRIANGLE, CellKind.QUAD, CellKind.POLYGON)

def _pxr(path: str | os.PathLike[str]) -> Any:
    # Crate files are read with pread, not mmap: a corrupt file's offsets then cost no
    # "failed call to posix_madvise" lines on stderr (measured read cost: a few ms per 100
    # frames). pxr reads the setting when it first opens a crate file; a user's own wins.
    os.environ.setdefault("USDC_USE_PREAD", "1")
    try:
        import pxr.Sdf
        import pxr.Tf
        import pxr.Usd
        import pxr.UsdGeom
        import pxr.Vt
    except ImportError:
        raise InputError("USD files need the usd-core package: pip install usd-core",
                         path) from None
    return pxr


_INTERNAL = re.compile(r"pxrInternal_\w+?__pxrReserved__::")
_CONTEXT = re.compile(r"\s*\((?:instantiating stage|in stage) [^)]*\)\s*$")


def _clean(message: str, path: str) -> str:
    """One line of a pxr diagnostic: no C++ namespaces, no repeated file path."""
    text = _INTERNAL.sub("", message).strip()
    text = _CONTEXT.sub("", text)
    for p in (os.path.abspath(path), path):
        if text.startswith(p + ":"):
            text = "line " + text[len(p) + 1:].lstrip()
    return " ".join(text.split())


def _first_error(errors: Iterable[Any]) -> str:
    """The commentary of the first of pxr's ``Tf.Error`` objects (a ``Tf.ErrorException``'s
    ``args``, or a trap's errors)."""
    for e in errors:
        try:
            text = str(getattr(e, "commentary", e))
        except UnicodeDecodeError:
            # pxr quotes the offending bytes, and boost.python cannot decode them.
            return "malformed file (pxr's message about it is not valid UTF-8)"
        if text.strip():
            return text
    return "unknown error"


@contextlib.contextmanager
def _usd_errors(path: str, what: str = "cannot read USD") -> Iterator[None]:
    """pxr errors (raised or posted) become one :class:`InputError` naming ``path``; pxr
    warnings are kept off stderr (composition problems are checked separately), and so is what
    its bindings print on Python's ``sys.stderr`` (a corrupt crate value made ``Attribute.Get``
    print "TypeError: No to_python (by-value) converter found for C++ type: ..." beside the
    one-line error; found by fuzz_readers)."""
    pxr = _pxr(path)
    trap_type = getattr(pxr.Tf, "DiagnosticTrap", None)  # usd-core >= 24.11
    with (trap_type() if trap_type else contextlib.nullcontext()) as trap, \
            contextlib.redirect_stderr(io.StringIO()):
        try:
            yield
            errors = trap.GetErrors() if trap is not None else []
            if errors:
                raise InputError(f"{what}: {_clean(_first_error(errors), path)}", path)
        except pxr.Tf.ErrorException as err:
            raise InputError(f"{what}: {_clean(_first_error(err.args), path)}", path) from None
        finally:
            if trap is not None:
                trap.Clear()


# --------------------------------------------------------------------------- reading
#: A crate (binary) layer's first bytes, and its bootstrap: magic, version, u64 offset of the
#: table of contents, reserved words (pxr/usd/sdf/crateFile.h).
_CRATE_MAGIC = b"PXR-USDC"
_CRATE_BOOTSTRAP = 88
#: A table-of-contents entry: a 16-byte name, i64 start, i64 size.
_CRATE_SECTION = struct.Struct("<16sqq")


def _check_crate(path: str) -> None:
    """A crate file's table of contents against the file, before pxr reads it: the table and
    every section inside the file. pxr sizes its buffers by these fields (a 1,868-byte file whose
    table was shifted by three bytes made it allocate 3.7 GB, 8 s, before its own out-of-bounds
    error). Text layers are pxr's parser's; what sections hold is checked by pxr."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(_CRATE_BOOTSTRAP)
        if head[:8] != _CRATE_MAGIC:
            return
        if len(head) < _CRATE_BOOTSTRAP:
            raise InputError("cannot read USD: truncated crate file (no complete bootstrap)", path)
        (toc,) = struct.unpack_from("<q", head, 16)
        if not _CRATE_BOOTSTRAP <= toc <= size - 8:
            raise InputError(f"cannot read USD: corrupt crate file: table of contents at offset {toc}, "
                             f"outside the file's {size} bytes", path)
        f.seek(toc)
        (n,) = struct.unpack("<Q", f.read(8))
        if n > (size - toc - 8) // _CRATE_SECTION.size:
            raise InputError(f"cannot read USD: corrupt crate file: {n} sections in a table of "
                             f"{size - toc - 8} bytes", path)
        table = f.read(_CRATE_SECTION.size * n)
    for i in range(n):
        name, start, length = _CRATE_SECTION.unpack_from(table, _CRATE_SECTION.size * i)
        if start < 0 or length < 0 or start > size or length > size - start:
            label = name.split(b"\0", 1)[0].decode("ascii", "replace")
            raise InputError(f"cannot read USD: corrupt crate file: section {label!r} ({length} bytes "
                             f"at offset {start}) outside the file's {size} bytes", path)


def _open_stage(path: str) -> Any:
    pxr = _pxr(path)
    with _usd_errors(path):
        # Sdf shares an open layer between stages: a file rewritten since it was opened
        # here would otherwise read as its old content (Reload is a no-op when unchanged).
        layer = pxr.Sdf.Layer.Find(path)
        if layer is not None:
            layer.Reload()
        stage = pxr.Usd.Stage.Open(path, pxr.Usd.Stage.LoadAll)
    if stage is None:
        raise InputError("cannot open as a USD stage", path)
    errors = stage.GetCompositionErrors() if hasattr(stage, "GetCompositionErrors") else []
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise InputError(f"cannot compose the stage: {_clean(str(errors[0]), path)}{more}", path)
    return stage


def _listing(paths: list[str]) -> str:
    shown = ", ".join(paths[:_LISTED])
    return shown + (f" and {len(paths) - _LISTED} more" if len(paths) > _LISTED else "")


def _choose_mesh(stage: Any, prim: str | None, path: str) -> Any:
    """The UsdGeomMesh to read (see the module docstring for the rule)."""
    pxr = _pxr(path)
    meshes = [p for p in stage.Traverse() if p.IsA(pxr.UsdGeom.Mesh)]
    names = [str(p.GetPath()) for p in meshes]
    if prim is not None:
        if not pxr.Sdf.Path.IsValidPathString(prim) or not pxr.Sdf.Path(prim).IsAbsolutePath():
            raise InputError(f"--prim {prim!r} is not an absolute prim path like /World/Mesh",
                             path)
        found = stage.GetPrimAtPath(prim)
        if not found or not found.IsA(pxr.UsdGeom.Mesh):
            listing = f"meshes: {_listing(names)}" if names else "the stage has no meshes"
            if not found:
                raise InputError(f"no prim at {prim} ({listing})", path)
            raise InputError(f"{prim} is {found.GetTypeName() or 'an untyped prim'}, not a "
                             f"Mesh ({listing})", path)
        return pxr.UsdGeom.Mesh(found)
    if not meshes:
        raise InputError("the stage has no UsdGeomMesh", path)
    animated = [p for p in meshes if pxr.UsdGeom.Mesh(p).GetPointsAttr().GetNumTimeSamples()]
    if len(animated) == 1 or len(meshes) == 1:
        return pxr.UsdGeom.Mesh(animated[0] if animated else meshes[0])
    if animated:
        listed = [str(p.GetPath()) for p in animated]
        raise InputError(f"{len(animated)} animated meshes ({_listing(listed)}); choose one "
                         f"with --prim", path)
    raise InputError(f"{len(meshes)} meshes, none animated ({_listing(names)}); choose one "
                     f"with --prim", path)


def _int_array(attr: Any, time: Any, name: str) -> np.ndarray:
    value = attr.Get(time)
    if value is None:
        raise InputError(f"mesh has no {attr.GetName()}", name)
    a = np.asarray(value)
    if a.ndim != 1 or a.dtype.kind not in "iu":
        raise InputError(f"{attr.GetName()} must be an int[] array, got "
                         f"{type(value).__name__}", name)
    return a.astype(np.int64)


def _points(attr: Any, time: Any, name: str) -> np.ndarray:
    value = attr.Get(time)
    if value is None:
        raise InputError("mesh has no points value", name)
    a = np.asarray(value)
    if a.ndim != 2 or a.shape[1] != 3 or a.dtype.kind != "f":
        raise InputError(f"points must be an array of 3-vectors, got {type(value).__name__}",
                         name)
    return a


def _faces(mesh: Any, time: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``faceVertexCounts`` and ``faceVertexIndices`` at ``time``, checked for consistency."""
    counts = _int_array(mesh.GetFaceVertexCountsAttr(), time, name)
    indices = _int_array(mesh.GetFaceVertexIndicesAttr(), time, name)
    if counts.size == 0:
        raise InputError("mesh has no faces (faceVertexCounts is empty)", name)
    small = np.flatnonzero(counts < 3)
    if small.size:
        i = int(small[0])
        raise InputError(f"face {i} has {int(counts[i])} vertices (faces need at least 3)", name)
    total = int(counts.sum())
    if total != indices.size:
        raise InputError(f"faceVertexCounts add up to {total} but faceVertexIndices has "
                         f"{indices.size} entries", name)
    return counts, indices


def _topology(counts: np.ndarray, indices: np.ndarray, n_points: int, name: str) -> Topology:
    bad = np.flatnonzero((indices < 0) | (indices >= n_points))
    if bad.size:
        raise InputError(f"faceVertexIndices[{int(bad[0])}] refers to point "
                         f"{int(indices[bad[0]])} but the mesh has {n_points} points", name)
    sizes = np.unique(counts)
    try:
        if sizes.size == 1 and int(sizes[0]) in (3, 4):
            kind = CellKind.TRIANGLE if sizes[0] == 3 else CellKind.QUAD
            return Topology(n_points, kind, indices.reshape(-1, int(sizes[0])))
        return Topology(n_points, CellKind.POLYGON, indices, counts)
    except InputError as err:
        raise with_path(err, name) from None


def _frame_rate(stage: Any, times: list[float]) -> float | None:
    layer = stage.GetRootLayer()
    if not (layer.HasTimeCodesPerSecond() or layer.HasFramesPerSecond()):
        return None
    tcps = float(stage.GetTimeCodesPerSecond())  # falls back to framesPerSecond
    if not (np.isfinite(tcps) and tcps > 0):
        return None
    if len(times) < 2:
        return tcps
    t = np.asarray(times, np.float64)
    step = (t[-1] - t[0]) / (len(t) - 1)
    if not step > 0 or not np.allclose(np.diff(t), step, rtol=1e-6, atol=0):
        return None
    return float(round(tcps / step, 6))


def _label(path: str, prim: str, time: Any) -> str:
    """How messages name one frame: ``cache.usd (/World/Cloth at time 12)``."""
    return f"{path} ({prim})" if time.IsDefault() else f"{path} ({prim} at time {time.GetValue():g})"


class UsdSource(FrameSource):
    """The ``points`` time samples of one UsdGeomMesh, read on demand; every frame is checked
    against the first (point count, and the faces when they are time-sampled too)."""

    parses = True  # each sample goes through USD's value resolution

    def __init__(self, path: str, stage: Any, mesh: Any, times: list[Any], first: np.ndarray,
                 faces: tuple[np.ndarray, np.ndarray]) -> None:
        self.path = path
        self.prim = str(mesh.GetPath())
        self._stage = stage  # keeps the layers open for the attributes below
        self._mesh = mesh
        self._points = mesh.GetPointsAttr()
        self._times = times
        self._first = first
        self._faces = faces
        self._animated_faces = (mesh.GetFaceVertexCountsAttr().ValueMightBeTimeVarying()
                                or mesh.GetFaceVertexIndicesAttr().ValueMightBeTimeVarying())
        self.n_frames = len(times)
        self.n_vertices = int(first.shape[0])

    def frame_name(self, index: int) -> str:
        return _label(self.path, self.prim, self._times[index])

    def _time(self, index: int) -> str:
        t = self._times[index]
        return "the default value" if t.IsDefault() else f"time {t.GetValue():g}"

    def read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, self.n_vertices, 3), np.float32)
        with _usd_errors(self.path):
            for i in range(start, stop):
                if i == 0:
                    out[0] = self._first
                    continue
                name = self.frame_name(i)
                pos = _points(self._points, self._times[i], name)
                if pos.shape[0] != self.n_vertices:
                    raise InputError(f"has {pos.shape[0]} points, {self._time(0)} has "
                                     f"{self.n_vertices}", name)
                if self._animated_faces:
                    counts, indices = _faces(self._mesh, self._times[i], name)
                    if not (np.array_equal(counts, self._faces[0])
                            and np.array_equal(indices, self._faces[1])):
                        raise InputError(f"faces differ from those at {self._time(0)} "
                                         "(vcm needs one topology for every frame)", name)
                out[i - start] = pos
        return out


def read(path: Path, topology: Topology | None = None, prim: str | None = None) -> MeshSequence:
    """Read one mesh of a USD stage as a lazy sequence (see the module docstring).

    Args:
        path: a ``.usd``, ``.usda`` or ``.usdc`` file.
        topology: cells from ``--topology FILE``, checked against the mesh's own.
        prim: the mesh's prim path (``"/World/Cloth"``); None: chosen automatically.
    """
    p = os.fspath(path)
    check_file(p)
    pxr = _pxr(p)
    _check_crate(p)
    stage = _open_stage(p)
    with _usd_errors(p):
        mesh = _choose_mesh(stage, prim, p)
        attr = mesh.GetPointsAttr()
        samples = attr.GetTimeSamples()
        times = [pxr.Usd.TimeCode(t) for t in samples] or [pxr.Usd.TimeCode.Default()]
        first_name = _label(p, str(mesh.GetPath()), times[0])
        first = _points(attr, times[0], first_name)
        faces = _faces(mesh, times[0], first_name)
        topo = _topology(*faces, first.shape[0], first_name)
        rate = _frame_rate(stage, samples)
    if topology is not None and not topology.same_as(topo):
        raise InputError(f"the cells of {mesh.GetPath()} differ from the --topology file's", p)
    source = UsdSource(p, stage, mesh, times, first, faces)
    return MeshSequence(topo, source, frame_rate=rate, name=p)


# --------------------------------------------------------------------------- writing
def _export(layer: Any, path: Path, fmt: str) -> None:
    """Save ``layer`` to ``path`` through :func:`atomic_write`."""
    if fmt == "usda":
        with atomic_write(path) as f:
            f.write(layer.ExportToString().encode("utf-8"))
        return
    # Sdf writes crate files by name only: export next to the output, then copy it in.
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".vcm-", dir=parent) as tmp:
        staged = os.path.join(tmp, "layer.usdc")
        if not layer.Export(staged, comment="written by vcm"):
            raise InputError("cannot write USD", path)
        with open(staged, "rb") as src, atomic_write(path) as f:
            shutil.copyfileobj(src, f, 1 << 22)


def write(seq: MeshSequence, path: Path, progress: bool = False) -> list[Path]:
    """Write ``seq`` as one animated UsdGeomMesh (see the module docstring), atomically."""
    from vcm.formats.progress import bar as progress_bar

    path = Path(path)
    topo = seq.topology
    if topo.kind not in _MESH_KINDS:
        raise InputError(f"USD meshes cannot store {topo.kind.value} cells (use one of: npz, "
                         f"vtu, msh)", path)
    pxr = _pxr(path)
    Usd, UsdGeom, Vt = pxr.Usd, pxr.UsdGeom, pxr.Vt
    counts = topo.sizes if topo.sizes is not None else \
        np.full(topo.n_cells, topo.kind.corners, np.int32)
    fmt = "usda" if path.suffix.lower() == ".usda" else "usdc"
    with _usd_errors(os.fspath(path), "cannot write USD"):
        layer = pxr.Sdf.Layer.CreateAnonymous(f"vcm.{fmt}")
        stage = Usd.Stage.Open(layer)
        mesh = UsdGeom.Mesh.Define(stage, WRITE_PRIM)
        stage.SetDefaultPrim(mesh.GetPrim())
        # The schema's fallback is catmullClark: a cache would be shown subdivided.
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(counts,
                                                                                   np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(topo.cells.reshape(-1)))
        points, extent = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
        with progress_bar(seq.n_frames, "frame", path.name, progress) as bar:
            for start, block in seq.chunks():
                for j, view in enumerate(block):
                    # A copy: Vt takes only native 'f' buffers, and a block may be a memmap
                    # view (buffer format '=f').
                    frame = np.array(view, np.float32)
                    t = Usd.TimeCode(start + j)
                    points.Set(Vt.Vec3fArray.FromNumpy(frame), t)
                    extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([frame.min(0), frame.max(0)])),
                               t)
                bar.update(len(block))
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(max(seq.n_frames - 1, 0))
        if seq.frame_rate is not None and seq.frame_rate > 0:
            stage.SetTimeCodesPerSecond(float(seq.frame_rate))
            stage.SetFramesPerSecond(float(seq.frame_rate))
        _export(layer, path, fmt)
    return [path]


FORMAT = SequenceFormat(
    name="usd",
    extensions=(".usd", ".usda", ".usdc"),
    read=read,
    write=write,
    description="Pixar USD stage: one UsdGeomMesh's points time samples (needs usd-core)",
)
register(FORMAT)
