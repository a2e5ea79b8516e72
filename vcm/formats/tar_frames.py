"""A tar archive (``.tar``, ``.tar.gz``/``.tgz``, ``.tar.xz``/``.txz``, ``.tar.bz2``) of
per-frame mesh files is a frame set, read with :mod:`tarfile` without unpacking.

The members with a one-mesh extension (all of one format) are the frames, sorted naturally
by member name; frames are named ``"<archive>[<member>]"`` in messages. An archive with a
member that is a link, a device, has an absolute name or a ``..`` component, or claims more
than :data:`MAX_MEMBER_BYTES` is refused (docs/security.md).

Why the read path is not a plain :class:`~vcm.formats.sequence.FileListSource`: a
compressed tar can only be read forwards (seeking back restarts decompression), and archives
are usually stored in *lexicographic* order (``1, 10, 100, 101, ..., 2``) while frames are
read in natural order. Reading member by member would decompress the archive once per frame.
:class:`ArchiveSource` instead fetches each requested chunk in archive order, in one forward
pass, and keeps the raw bytes of members it passes on the way that later chunks will need
(bounded by :data:`CACHE_BUDGET`) until they are read. The opening scan, which must pass
every header and so decompresses the whole archive, keeps the frames' bytes the same way
(within the same budget): an archive up to that size is decompressed once, not twice.
Frames are parsed and checked only when read, so a bad frame raises only when that frame is
read.
"""

from __future__ import annotations

import io
import lzma
import os
import re
import tarfile
import zlib
from pathlib import Path

import numpy as np

from vcm.errors import InputError
from vcm.formats.frames import FrameLoader, frame_set, iter_encoded_frames, parse_first
from vcm.formats.registry import (
    FrameFormat,
    SequenceFormat,
    by_name,
    check_file,
    find,
    frame_extensions,
    natural_sorted,
    register,
)
from vcm.formats.sequence import FileListSource, MeshSequence
from vcm.formats.topology import CellKind, Topology

#: Bytes of not-yet-read members kept while passing them (beyond it, later chunks re-scan).
CACHE_BUDGET = 256 * 2**20

#: Largest archive member vcm accepts (1 GiB, checked at its header, before any of its bytes
#: are read): a frame is read into memory whole, and in a compressed archive a member can
#: claim, and inflate to, far more than the archive's size. A 1,000,000-vertex OBJ frame is
#: about 60 MB.
MAX_MEMBER_BYTES = 2**30

_DRIVE = re.compile(r"[A-Za-z]:[\\/]")  # "C:\\x.obj": absolute on Windows

_ERRORS = (tarfile.TarError, OSError, EOFError, lzma.LZMAError, zlib.error)


def _why(err: BaseException) -> str:
    """The first line of an exception's text (messages must stay one line)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _mode(path: str, write: bool = False) -> str:
    name = os.path.basename(path).lower()
    for ext, comp in ((".tar.gz", "gz"), (".tgz", "gz"), (".tar.xz", "xz"), (".txz", "xz"),
                      (".tar.bz2", "bz2")):
        if name.endswith(ext):
            return ("w:" if write else "r:") + comp
    return "w" if write else "r:"


class ArchiveSource(FileListSource):
    """Frames from the members of one tar archive (see the module docstring)."""

    def __init__(self, archive: str, members: list[tarfile.TarInfo], names: list[str],
                 loader: FrameLoader, first: np.ndarray,
                 cache_budget: int | None = None, cached: dict[int, bytes] | None = None) -> None:
        super().__init__(names, int(first.shape[0]), loader, first=first)
        self.archive = archive
        self.members = members
        self._archive_order = sorted(range(len(members)), key=lambda i: members[i].offset)
        self._rank = {i: r for r, i in enumerate(self._archive_order)}
        # Raw bytes of members not yet read, by index (``cached``: those the opening scan kept).
        self._cache: dict[int, bytes] = dict(cached or {})
        self._budget = CACHE_BUDGET if cache_budget is None else int(cache_budget)
        self._tar: tarfile.TarFile | None = None

    def _open(self) -> tarfile.TarFile:
        if self._tar is None:
            try:
                self._tar = tarfile.open(self.archive, _mode(self.archive))
            except _ERRORS as err:
                raise InputError(f"cannot read archive: {_why(err)}", self.archive) from None
        return self._tar

    def close(self) -> None:
        """Close the archive (it is reopened on the next read)."""
        if self._tar is not None:
            self._tar.close()
            self._tar = None

    def __del__(self) -> None:
        self.close()

    def _member_bytes(self, i: int) -> bytes:
        try:
            f = self._open().extractfile(self.members[i])
            if f is None:
                raise InputError("is not a regular file", self.paths[i])
            return f.read()
        except _ERRORS as err:
            self.close()
            raise InputError(f"cannot read archive member: {_why(err)}", self.paths[i]) \
                from None

    def _fill(self, need: list[int], start: int) -> None:
        need_set = set(need)
        ranks = [self._rank[i] for i in need]
        lo, hi = min(ranks), max(ranks)
        spare = self._budget - sum(len(b) for b in self._cache.values())
        for r in range(lo, hi + 1):
            i = self._archive_order[r]
            if i in self._cache or i < start or (i == 0 and self._first is not None):
                continue
            if i not in need_set:
                # Passed on the way anyway: keep its bytes for a later chunk if there is room.
                if self.members[i].size > spare:
                    continue
                spare -= self.members[i].size
            self._cache[i] = self._member_bytes(i)

    def read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, self.n_vertices, 3), np.float32)
        need = [i for i in range(start, stop)
                if i not in self._cache and not (i == 0 and self._first is not None)]
        if need:
            self._fill(need, start)
        for i in range(start, stop):
            if i == 0 and self._first is not None:
                out[0] = self._first
                continue
            out[i - start] = self._load.parse(self._cache.pop(i), self.paths[i])
        if stop >= self.n_frames:
            self.close()  # read to the end: nothing more is coming, do not hold the file
        return out


def check_member(path: str, m: tarfile.TarInfo) -> None:
    """InputError naming member ``m`` of archive ``path`` unless it is a directory or a
    regular file of at most :data:`MAX_MEMBER_BYTES` with a relative name inside the
    archive (no ``..``). vcm extracts nothing to disk, but a name that would escape a
    directory, or a link or device, cannot be a frame: such an archive is refused whole
    rather than read with frames silently skipped."""
    where = f"{path}[{m.name[:200]}]"
    parts = m.name.replace("\\", "/").split("/")
    if m.name.startswith(("/", "\\")) or _DRIVE.match(m.name):
        raise InputError("archive member has an absolute name", where)
    if ".." in parts:
        raise InputError("archive member name has a '..' component", where)
    if m.issym() or m.islnk():
        raise InputError(f"archive member is a {'symbolic' if m.issym() else 'hard'} link "
                         f"(to {m.linkname[:200]!r}); frames must be regular files", where)
    if not (m.isfile() or m.isdir()):
        raise InputError("archive member is a device or special file; frames must be "
                         "regular files", where)
    if m.size > MAX_MEMBER_BYTES:
        raise InputError(f"archive member claims {m.size} bytes, more than the "
                         f"{MAX_MEMBER_BYTES} vcm reads for one frame", where)


def _frame_members(path: str, tar: tarfile.TarFile, kept: dict[str, bytes] | None = None,
                   budget: int = 0) -> tuple[FrameFormat, list[tarfile.TarInfo]]:
    """The frame format and its members in natural order. With ``kept``, the bytes of frame
    members are kept there while the scan passes them, up to ``budget`` bytes in all: a
    compressed archive's scan decompresses every member anyway, and reading them again
    later would decompress the whole archive a second time."""
    by_fmt: dict[str, list[tarfile.TarInfo]] = {}
    fmts: dict[str, FrameFormat] = {}
    # Iterated, not getmembers(): each header is checked as it is reached, before the
    # scan decompresses its member's bytes (a compressed bomb is refused at its header).
    for m in tar:
        check_member(path, m)
        if not m.isfile() or os.path.basename(m.name).startswith("._"):
            continue  # directories, macOS resource forks
        fmt = find(m.name)
        if isinstance(fmt, FrameFormat):
            by_fmt.setdefault(fmt.name, []).append(m)
            fmts[fmt.name] = fmt
            if kept is not None and m.size <= budget:
                f = tar.extractfile(m)
                if f is not None:
                    kept[m.name] = f.read()
                    budget -= m.size
    if not by_fmt:
        raise InputError("archive holds no mesh files (known frame extensions: "
                         f"{', '.join(frame_extensions())})", path)
    if len(by_fmt) > 1:
        raise InputError(f"archive mixes frame formats ({', '.join(sorted(by_fmt))}); "
                         "expected one", path)
    (name, members), = by_fmt.items()
    return fmts[name], natural_sorted_members(members)


def natural_sorted_members(members: list[tarfile.TarInfo]) -> list[tarfile.TarInfo]:
    """Members sorted naturally by name (``frames/2.obj`` before ``frames/10.obj``)."""
    order = {m.name: m for m in members}
    return [order[n] for n in natural_sorted(order)]


def read(path: Path, topology: Topology | None = None) -> MeshSequence:
    """Open a tar archive of frame files as a lazy sequence."""
    p = os.fspath(path)
    check_file(p)
    kept: dict[str, bytes] = {}
    try:
        with tarfile.open(p, _mode(p)) as tar:
            fmt, members = _frame_members(p, tar, kept, CACHE_BUDGET)
            first_data = kept.pop(members[0].name, None)
            if first_data is None:
                first_data = tar.extractfile(members[0]).read()
    except _ERRORS as err:
        raise InputError(f"cannot read archive: {_why(err)}", p) from None
    names = [f"{p}[{m.name}]" for m in members]
    first = parse_first(fmt, names[0], first_data)
    loader = FrameLoader(fmt, first, members[0].name)
    cached = {i: kept.pop(m.name) for i, m in enumerate(members) if m.name in kept}
    source = ArchiveSource(p, members, names, loader, first.positions, cached=cached)
    return frame_set(names, fmt, first, loader, topology, source=source, display=p)


def write(seq: MeshSequence, path: Path, progress: bool = False) -> list[Path]:
    """Write ``seq`` as a tar archive of ``frames/frame_00001.obj`` ... (``.vtu`` for tets),
    compressed by the archive's extension; atomic."""
    from vcm.formats.atomic import atomic_write
    from vcm.formats.frames import frame_file_names

    path = Path(path)
    mode = _mode(os.fspath(path), write=True)
    fmt = by_name("vtu" if seq.topology.kind is CellKind.TETRA else "obj")
    names = frame_file_names(seq.n_frames, fmt.extensions[0])
    with atomic_write(path) as raw, tarfile.open(fileobj=raw, mode=mode) as tar:
        for i, data in iter_encoded_frames(seq, fmt, progress, desc=path.name):
            info = tarfile.TarInfo(f"frames/{names[i]}")
            info.size = len(data)
            info.mode = 0o644
            tar.addfile(info, io.BytesIO(data))
    return [path]


FORMAT = SequenceFormat(
    name="tar",
    extensions=(".tar", ".tar.gz", ".tgz", ".tar.xz", ".txz", ".tar.bz2"),
    read=read,
    write=write,
    description="tar archive of per-frame mesh files (read without unpacking)",
)
register(FORMAT)
