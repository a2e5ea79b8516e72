"""Frame sets: one mesh file per frame, parsed lazily and as strictly as the first.

The helpers every multi-file source shares (directories and globs in
:mod:`vcm.formats.sequence_io`, archive members in :mod:`vcm.formats.tar_frames`): the
loader that checks a later frame against the first, the lazy :class:`MeshSequence` over
them, and the frame-file names and encoders used when writing.
"""

from __future__ import annotations

import os
import re
import string
from collections.abc import Iterator, Sequence

import numpy as np

from vcm.errors import InputError
from vcm.formats.registry import FrameFormat, MeshData, check_cells, check_file
from vcm.formats.sequence import FileListSource, MeshSequence
from vcm.formats.topology import Topology


class FrameLoader:
    """``load(path) -> [V, 3]`` for a :class:`FileListSource`: positions of a later frame,
    checked against the first frame (vertex count and cells) as it is read. :meth:`parse`
    does the same for bytes already in hand (archive members)."""

    def __init__(self, fmt: FrameFormat, first: MeshData, first_name: str) -> None:
        self.fmt = fmt
        self.first = first
        self.first_name = first_name

    def __call__(self, path: str) -> np.ndarray:
        if self.fmt.read_file is not None:
            check_file(path)
            frame = self.fmt.read_file(path)
            check_cells(frame.topology, path, self.first, self.first_name)
            return frame.positions
        return self.parse(read_bytes(path), path)

    def parse(self, data: bytes, name: str) -> np.ndarray:
        """Positions of the frame in ``data`` (``name`` is for messages)."""
        if not data.strip():
            raise InputError("empty file", name)
        return self.fmt.parse_positions(data, name, self.first, self.first_name)


def read_bytes(path: str) -> bytes:
    """A file's bytes; InputError naming it when missing, empty or unreadable."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except IsADirectoryError:
        raise InputError("is a directory, expected a file", path) from None
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", path) from None
    if not data.strip():
        raise InputError("empty file", path)
    return data


def parse_first(fmt: FrameFormat, name: str, data: bytes | None = None) -> MeshData:
    """Fully parse one frame, from ``data`` or (when ``None``) from the file ``name``."""
    if data is None:
        if fmt.read_file is not None:
            check_file(name)
            return fmt.read_file(name)
        data = read_bytes(name)
    if not data.strip():
        raise InputError("empty file", name)
    return fmt.parse(data, name)


def frame_set(names: Sequence[str], fmt: FrameFormat, first: MeshData, loader: FrameLoader,
              topology: Topology | None = None, source: FileListSource | None = None,
              display: str = "") -> MeshSequence:
    """A lazy sequence over frame files whose first frame ``first`` is already parsed."""
    names = list(names)
    if topology is not None and not topology.same_as(first.topology):
        raise InputError("cells differ from the --topology file's", names[0])
    n = first.topology.n_vertices
    if source is None:
        source = FileListSource(names, n, loader, first=first.positions)
    t = len(names)
    # Per-vertex attributes are taken from the first frame (colours rarely animate) and
    # broadcast over frames without copying.
    attrs = {k: np.broadcast_to(v[None], (t,) + v.shape) for k, v in first.attributes.items()}
    return MeshSequence(first.topology, source, frame_rate=None, frame_names=names,
                        attributes=attrs, name=display or names[0])


#: Longest file name a pattern may give (what common file systems store).
_MAX_NAME = 255
#: Largest frame number a file name may carry (``--first-frame`` plus the frame count).
MAX_FRAME_NUMBER = 10**9


def check_frame_pattern(pattern: str) -> None:
    """Raise :class:`InputError` unless ``pattern`` is a file name (no folder) whose only
    replacement field is ``{frame}`` with an integer format, e.g. ``shot_{frame:04d}.obj``."""
    bad = f"--name {pattern!r}"
    if not pattern or os.sep in pattern or "/" in pattern or pattern in (".", ".."):
        raise InputError(f"{bad} must be a file name without a folder, e.g. 'shot_{{frame:04d}}.obj'")
    try:
        fields = [(f, spec or "") for _, f, spec, _ in string.Formatter().parse(pattern) if f is not None]
    except ValueError as err:
        raise InputError(f"{bad}: {err}") from None
    if not fields or any(f != "frame" for f, _ in fields):
        raise InputError(f"{bad} needs the frame number as {{frame}} (e.g. {{frame:04d}}) and no "
                         "other field")
    # A width is checked before anything is formatted: {frame:999999999d} would be a 1 GB name.
    if any(int(n) > _MAX_NAME for _, spec in fields for n in re.findall(r"\d+", spec)):
        raise InputError(f"{bad}: a file name is at most {_MAX_NAME} characters")
    try:
        name = pattern.format(frame=1)
    except (ValueError, TypeError) as err:
        raise InputError(f"{bad}: {err}") from None
    if len(name) > _MAX_NAME:
        raise InputError(f"{bad}: a file name is at most {_MAX_NAME} characters")


_NUMBERED = re.compile(r"(\d+)\.[A-Za-z0-9]+\]?$")


def first_frame_number(names: Sequence[str]) -> int | None:
    """The number the first of ``names`` carries when every name is a numbered frame file
    (``1.obj``, ``shot_0101.obj``, ``a.tar.xz[frames/7.obj]``) and the numbers run on without a
    gap (so frame ``i`` is ``first + i``); else None."""
    numbers = []
    for name in names:
        m = _NUMBERED.search(str(name))
        if m is None:
            return None
        numbers.append(int(m.group(1)))
    if not numbers or numbers != list(range(numbers[0], numbers[0] + len(numbers))):
        return None
    return numbers[0] if numbers[0] <= MAX_FRAME_NUMBER - len(numbers) else None


def frame_file_names(n_frames: int, ext: str, first_frame: int = 1,
                     pattern: str | None = None) -> list[str]:
    """The file names of frames ``0 .. n_frames-1``, numbered from ``first_frame``.

    Default: ``frame_00001<ext>`` ... (at least five digits, all the same width). With
    ``pattern`` (``"shot_{frame:04d}.obj"``, checked by :func:`check_frame_pattern`; its own
    extension, not ``ext``): ``pattern.format(frame=first_frame + i)``. Raises
    :class:`InputError` for numbers outside ``0 .. MAX_FRAME_NUMBER`` or a pattern that gives
    two frames one name.
    """
    if not 0 <= first_frame <= MAX_FRAME_NUMBER - n_frames:
        raise InputError(f"frame numbers must be in 0..{MAX_FRAME_NUMBER}, got a first frame of "
                         f"{first_frame} for {n_frames} frames")
    numbers = range(first_frame, first_frame + n_frames)
    if pattern is None:
        width = max(5, len(str(first_frame + n_frames - 1)))
        return [f"frame_{n:0{width}d}{ext}" for n in numbers]
    check_frame_pattern(pattern)
    names = [pattern.format(frame=n) for n in numbers]
    if len(set(names)) != len(names):
        raise InputError(f"--name {pattern!r} gives several frames the same file name")
    return names


def _frame_attributes(seq: MeshSequence, t: int) -> dict[str, np.ndarray]:
    out = {}
    for k, a in seq.attributes.items():
        a = np.asarray(a)
        if a.ndim == 3 and a.shape[0] in (1, seq.n_frames):
            out[k] = a[t if a.shape[0] > 1 else 0]
    return out


def iter_encoded_frames(seq: MeshSequence, fmt: FrameFormat, progress: bool = False,
                        desc: str = "") -> Iterator[tuple[int, bytes]]:
    """Yield ``(index, bytes)`` for every frame of ``seq`` encoded as ``fmt``, streaming by
    chunks (with a tqdm bar when ``progress``)."""
    from vcm.formats.progress import bar as progress_bar

    if fmt.make_encoder is None:
        raise InputError(f"no writer for {fmt.name}")
    encode = fmt.make_encoder(seq.topology)
    # An encoder may also take a whole block of frames without attributes (``encode.frames``,
    # the same bytes as frame by frame): text formats format many frames per numpy call.
    frames = None if seq.attributes else getattr(encode, "frames", None)
    with progress_bar(seq.n_frames, "frame", desc, progress) as bar:
        for start, block in seq.chunks():
            if frames is not None:
                for j, data in enumerate(frames(block)):
                    yield start + j, data
                    bar.update(1)
                continue
            for j in range(len(block)):
                yield start + j, encode(block[j], _frame_attributes(seq, start + j))
                bar.update(1)


