"""Decompression and verification: a stream as a lazy :class:`~vcm.formats.MeshSequence`
(decoded chunk by chunk as a writer asks for it), written to files whose names carry each
frame's number in the sequence, or compared with its source."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vcm.codec import StreamReader, open_stream
from vcm.errors import InputError
from vcm.formats import FrameSource, MeshSequence, Topology, write_sequence
from vcm.pipeline.bounds import check_threads
from vcm.pipeline.models import resolve_model


class StreamSource(FrameSource):
    """Frames ``start:stop`` of a stream, decoded a chunk at a time as they are read (one
    chunk cached). Reading in order keeps one decoding pass going over the range, so a codec
    that decodes chunks ahead on several threads can."""

    def __init__(self, stream: StreamReader, decode: Any, topology: Topology, start: int, stop: int,
                 threads: int | None = None) -> None:
        self.stream, self.decode, self.topology = stream, decode, topology
        self.offset = start
        self.n_frames = stop - start
        self.n_vertices = stream.header.n_vertices
        self.threads = threads
        self._cache: tuple[int, np.ndarray] | None = None
        self._pass: Iterator[tuple[int, np.ndarray]] | None = None

    def _chunk_start(self, frame: int) -> int:
        for e in self.stream.chunk_index:
            if e.first_frame <= frame < e.first_frame + e.n_frames:
                return e.first_frame
        raise InputError(f"frame {frame} is not in the stream", self.stream.path)  # pragma: no cover

    def _chunk_of(self, frame: int) -> tuple[int, np.ndarray]:
        if self._cache is not None:
            a, block = self._cache
            if a <= frame < a + len(block):
                return self._cache
        a = self._chunk_start(frame)
        expected = self._cache[0] + len(self._cache[1]) if self._cache is not None else None
        if self._pass is None or expected != a:
            # A new pass from this chunk to the end of the range (chunks are whole: a is a chunk start).
            self._pass = self.stream.frames(self.decode, a, self.offset + self.n_frames, topology=self.topology,
                                            threads=self.threads)
        first, block = next(self._pass)
        self._cache = (first, block)
        return self._cache

    def read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, self.n_vertices, 3), np.float32)
        f = start
        while f < stop:
            a, block = self._chunk_of(self.offset + f)
            take = min(stop - f, a + len(block) - (self.offset + f))
            out[f - start : f - start + take] = block[self.offset + f - a : self.offset + f - a + take]
            f += take
        return out

    def frame_name(self, index: int) -> str:
        return f"frame {self.offset + index}"


def open_decoded(
    path: str | os.PathLike[str] | bytes, model: str | os.PathLike[str] | Any | None = None,
    start: int = 0, stop: int | None = None, threads: int | None = None,
) -> MeshSequence:
    """The stream's frames ``start:stop`` as a lazy sequence (decoded as they are read).

    ``path``: a ``.vcm`` file, or a stream's bytes. ``model``: a bundle path, a folder of
    bundles, a bundle already loaded, or None (the stream's own decoder, or none needed).
    """
    check_threads(threads)
    is_bytes = isinstance(path, (bytes, bytearray, memoryview))
    name = "<bytes>" if is_bytes else os.fspath(path)
    stream = open_stream(bytes(path) if is_bytes else path)
    bundle = model if model is not None and hasattr(model, "decoder_hash") else resolve_model(model, stream)
    topology = stream.topology()
    if bundle is not None:
        stream.check(topology_hash=bundle.topology_hash, model_hash=bundle.decoder_hash,
                     latent_shape=bundle.latent_shape)
        topology = topology or bundle.topology
    if topology is None:
        raise InputError("this stream stores no mesh: give the model bundle that made it with -m", name)
    n = stream.header.n_frames
    stop = n if stop is None else stop
    if not 0 <= start < stop <= n:
        raise InputError(f"frames {start}:{stop} are outside 0:{n}", name)
    decode = None if bundle is None else bundle.decode
    source = StreamSource(stream, decode, topology, start, stop, threads)
    return MeshSequence(topology=topology, source=source, frame_rate=stream.header.frame_rate, name=name)


def decompress_stream(
    path: str | os.PathLike[str], output: str | os.PathLike[str], *,
    model: str | os.PathLike[str] | None = None, start: int = 0, stop: int | None = None,
    fmt: str | None = None, first_frame: int = 1, name: str | None = None,
    threads: int | None = None, progress: bool = False,
) -> tuple[MeshSequence, list[Path]]:
    """Decode frames ``start:stop`` of ``path`` into ``output`` (see
    :func:`vcm.formats.write_sequence`); returns the decoded sequence and the files written.

    Per-frame files carry their frame's number in the whole sequence: frame ``i`` (from 0) is
    numbered ``first_frame + i``, so ``--frames 10:20`` writes ``frame_00011.obj`` ...
    ``frame_00020.obj``, the names a full decode gives those frames. ``name`` is a pattern
    such as ``"shot_{frame:04d}.obj"``.
    """
    seq = open_decoded(path, model, start, stop, threads)
    written = write_sequence(seq, output, fmt=fmt, progress=progress, first_frame=first_frame + start,
                             name=name)
    return seq, written


def verify_stream(path: str | os.PathLike[str] | bytes, source: MeshSequence,
                  model: str | os.PathLike[str] | Any | None = None, threads: int | None = None) -> float:
    """Decode the whole stream again and return the largest coordinate difference from
    ``source`` (which must have its frame and vertex counts)."""
    decoded = open_decoded(path, model, threads=threads)
    if decoded.n_frames != source.n_frames or decoded.n_vertices != source.n_vertices:
        raise InputError(f"the stream holds {decoded.n_frames} frames of {decoded.n_vertices} vertices, the "
                         f"source {source.n_frames} of {source.n_vertices}", decoded.name)
    worst = 0.0
    for start, block in source.chunks():
        dec = decoded.read(start, start + len(block))
        worst = max(worst, float(np.max(np.abs(dec.astype(np.float64) - block))) if block.size else 0.0)
    return worst
