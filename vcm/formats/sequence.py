"""The in-memory mesh-sequence type every reader returns and every writer takes.

A :class:`MeshSequence` is a :class:`~vcm.formats.topology.Topology` plus positions for T
frames. Positions come from a :class:`FrameSource`, so a cache of 10,000 frames need not be
in memory at once: :meth:`MeshSequence.chunks` yields ``[n, V, 3]`` float32 blocks, each
validated (finite values) before it is handed on.
"""

from __future__ import annotations

import mmap
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from vcm.errors import InputError
from vcm.formats.topology import Topology

#: Frames per chunk when a stage streams a sequence.
DEFAULT_CHUNK = 64
#: Most bytes of float32 positions one block of :meth:`MeshSequence.chunks` holds (at least one
#: frame): 64 frames of a million vertices would be 768 MB, held while the block is in use.
BLOCK_BUDGET_BYTES = 64 * 2**20
#: Most bytes of float32 positions :meth:`MeshSequence.bbox` keeps from a source that parses
#: its frames (a frame set): within it, the pass for the bounding box is the only parse, and
#: the coding pass that follows reads the kept array instead of parsing every frame again.
KEEP_PARSED_BYTES = 256 * 2**20


class FrameSource:
    """Random access to frame positions; subclasses implement :meth:`read`."""

    n_frames: int
    n_vertices: int
    #: Whether reading parses text or decompresses (so a second pass costs a first's).
    parses: bool = False

    def read(self, start: int, stop: int) -> np.ndarray:
        """Positions of frames ``start..stop-1`` as float32 ``[stop-start, V, 3]``."""
        raise NotImplementedError

    def frame_name(self, index: int) -> str:
        """Name used in error messages for frame ``index``."""
        return f"frame {index}"


class ArraySource(FrameSource):
    """Frames held in an array (a numpy array or a ``np.memmap`` of a cache file)."""

    def __init__(self, positions: np.ndarray, names: Sequence[str] | None = None) -> None:
        if positions.ndim != 3 or positions.shape[2] != 3:
            raise ValueError(f"positions must be [T, V, 3], got {positions.shape}")
        self.positions = positions
        self.n_frames, self.n_vertices = int(positions.shape[0]), int(positions.shape[1])
        self.names = list(names) if names is not None else None

    def read(self, start: int, stop: int) -> np.ndarray:
        block = self.positions[start:stop]
        if not isinstance(self.positions, np.memmap):
            return np.ascontiguousarray(block, dtype=np.float32)
        # A memory-mapped cache: a private copy, and the mapped pages let go. Pages of a file
        # mapping that were read count in the process's RSS until unmapped, so one pass over a
        # 372 MiB cache (the bounding box) kept 372 MiB resident for the whole command.
        out = np.array(block, dtype=np.float32, order="C")
        release_mapped(block)
        return out

    def frame_name(self, index: int) -> str:
        return self.names[index] if self.names else f"frame {index}"


def release_mapped(view: np.ndarray) -> None:
    """Tell the kernel the pages under ``view`` (a contiguous slice of a read-only
    ``np.memmap``) are not needed now (``MADV_DONTNEED``): they leave the RSS and are read from
    the file again if touched. No-op where the platform or the array does not allow it."""
    mm = getattr(view, "_mmap", None)
    advice = getattr(mmap, "MADV_DONTNEED", None)
    if mm is None or advice is None or not view.flags.c_contiguous or view.nbytes == 0:
        return
    try:
        whole = np.frombuffer(mm, np.uint8)
        first = view.__array_interface__["data"][0] - whole.__array_interface__["data"][0]
        del whole
        if not 0 <= first <= len(mm) - view.nbytes:
            return
        begin = first - first % mmap.PAGESIZE
        mm.madvise(advice, begin, first + view.nbytes - begin)
    except (ValueError, OSError, BufferError):
        return  # only an optimisation of memory: reading went fine either way


class FileListSource(FrameSource):
    """One file per frame, read on demand by ``load(path) -> [V, 3]`` positions."""

    parses = True

    def __init__(self, paths: Sequence[str], n_vertices: int,
                 load: Callable[[str], np.ndarray], first: np.ndarray | None = None) -> None:
        self.paths = list(paths)
        self.n_frames = len(self.paths)
        self.n_vertices = int(n_vertices)
        self._load = load
        self._first = first

    def read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, self.n_vertices, 3), np.float32)
        for i in range(start, stop):
            if i == 0 and self._first is not None:
                out[0] = self._first
                continue
            pos = self._load(self.paths[i])
            if pos.shape != (self.n_vertices, 3):
                raise InputError(
                    f"has {pos.shape[0]} vertices, the first frame ({self.paths[0]}) has "
                    f"{self.n_vertices}", self.paths[i])
            out[i - start] = pos
        return out

    def frame_name(self, index: int) -> str:
        return self.paths[index]


@dataclass
class MeshSequence:
    """A registered mesh sequence: one topology, T frames of positions.

    Attributes:
        topology: connectivity shared by all frames.
        source: where frame positions come from (see :class:`FrameSource`).
        frame_rate: frames per second where the source format has one, else ``None``.
        frame_names: a name per frame (file name, or ``"frame i"``).
        attributes: optional per-frame, per-vertex arrays ``name -> [T, V, k]`` (e.g. ``"rgb"``).
        name: where the sequence came from (a path or pattern), for messages.
    """

    topology: Topology
    source: FrameSource
    frame_rate: float | None = None
    frame_names: list[str] = field(default_factory=list)
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        if self.source.n_vertices != self.topology.n_vertices:
            raise InputError(
                f"positions have {self.source.n_vertices} vertices but the topology has "
                f"{self.topology.n_vertices}", self.name or None)
        if not self.frame_names:
            self.frame_names = [self.source.frame_name(i) for i in range(self.n_frames)]

    @classmethod
    def from_arrays(cls, positions: np.ndarray, topology: Topology, **kw) -> MeshSequence:
        """Wrap an in-memory ``[T, V, 3]`` array (validated on read)."""
        positions = np.asarray(positions, dtype=np.float32)
        if positions.ndim == 2:
            positions = positions[None]
        return cls(topology=topology, source=ArraySource(positions, kw.pop("frame_names", None)), **kw)

    # ------------------------------------------------------------------ access
    @property
    def n_frames(self) -> int:
        return self.source.n_frames

    @property
    def n_vertices(self) -> int:
        return self.topology.n_vertices

    def __len__(self) -> int:
        return self.n_frames

    def read(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Validated float32 positions of frames ``start..stop-1``."""
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        block = self.source.read(start, stop)
        bad = ~np.isfinite(block)
        if bad.any():
            t, v, _ = np.argwhere(bad)[0]
            raise InputError(
                f"non-finite position (NaN or Inf) at vertex {int(v)}",
                self.source.frame_name(start + int(t)))
        return block

    @property
    def positions(self) -> np.ndarray:
        """All frames as one ``[T, V, 3]`` array (loads everything; prefer :meth:`chunks`)."""
        return self.read(0, self.n_frames)

    def chunks(self, size: int = DEFAULT_CHUNK, start: int = 0,
               stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(first_frame_index, positions[n, V, 3])`` blocks of at most ``size`` frames,
        fewer for large meshes so a block stays within :data:`BLOCK_BUDGET_BYTES` (one frame at least)."""
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        size = max(1, min(int(size), BLOCK_BUDGET_BYTES // max(1, 12 * self.n_vertices)))
        for s in range(start, stop, size):
            yield s, self.read(s, min(s + size, stop))

    def info(self) -> dict[str, object]:
        """What ``vcm info`` prints (see :func:`vcm.formats.sequence_info`), beside
        ``StreamReader.info`` and ``ModelBundle.info``."""
        from vcm.formats.sequence_io import sequence_info  # sequence_io imports this module

        return sequence_info(self)

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box over all frames (streams through the chunks).

        A source that parses its frames (:attr:`FrameSource.parses`) and whose positions fit
        :data:`KEEP_PARSED_BYTES` is read whole instead and replaced by the array it gave, so
        the pass that follows (coding) does not parse every frame a second time."""
        if self.source.parses and 12 * self.n_frames * self.n_vertices <= KEEP_PARSED_BYTES:
            self.source = ArraySource(self.positions, self.frame_names)
        lo = np.full(3, np.inf, np.float64)
        hi = np.full(3, -np.inf, np.float64)
        for _, block in self.chunks():
            # One strided reduction per axis: numpy's reduction over the two leading axes of a
            # [n, V, 3] block is several times slower than over a flat strided view.
            flat = block.reshape(-1, 3)
            for axis in range(3):
                column = flat[:, axis]
                lo[axis] = min(lo[axis], float(column.min()))
                hi[axis] = max(hi[axis], float(column.max()))
        return lo, hi
