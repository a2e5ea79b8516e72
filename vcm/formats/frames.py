"""Frame sets: one mesh file per frame, parsed lazily and as strictly as the first.

The helpers every multi-file source shares (directories and globs in
:mod:`vcm.formats.sequence_io`, archive members in :mod:`vcm.formats.tar_frames`): the
loader that checks a later frame against the first, the lazy :class:`MeshSequence` over
them, and the frame-file names and encoders used when writing.
"""

from __future__ import annotations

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


def frame_file_names(n_frames: int, ext: str) -> list[str]:
    """``frame_00001<ext>`` ... (1-based, at least five digits, all the same width)."""
    width = max(5, len(str(n_frames)))
    return [f"frame_{i + 1:0{width}d}{ext}" for i in range(n_frames)]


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
    from tqdm import tqdm

    if fmt.make_encoder is None:
        raise InputError(f"no writer for {fmt.name}")
    encode = fmt.make_encoder(seq.topology)
    with tqdm(total=seq.n_frames, unit="frame", desc=desc, disable=not progress) as bar:
        for start, block in seq.chunks():
            for j in range(len(block)):
                yield start + j, encode(block[j], _frame_attributes(seq, start + j))
                bar.update(1)


