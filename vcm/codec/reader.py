"""Reading ``.vcm`` streams: :class:`StreamReader` (header, index, chunks on demand), :func:`open_stream`.

The container (:class:`vcm.codec.stream.Container`) validates the header and index; each
chunk's payload is decoded by :func:`vcm.codec.chunk.decode_chunk`, the next chunks ahead in
threads when asked, and yielded in order.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from vcm.codec import spatial
from vcm.codec.chunk import KIND_LATENTS, ChunkLayout, Decode, chunk_kind_name, decode_chunk, parse_chunk
from vcm.codec.model import digest
from vcm.codec.parallel import kernel_cores, ordered_map
from vcm.codec.params import chunks_in_flight, resolve_threads
from vcm.codec.quantize import PRED_NAMES
from vcm.codec.stream import CHUNK_HEAD_SIZE, FLAG_NAMES, Container
from vcm.codec.topology_section import decode_topology
from vcm.errors import InputError, StreamError, TopologyMismatchError
from vcm.formats.topology import Topology


class StreamReader(Container):
    """An opened ``.vcm`` stream: validated header and index; decodes chunks on demand."""

    @property
    def has_model(self) -> bool:
        """Whether chunks may carry latents (False: decodes without any model)."""
        return self.header.latent_shape != (0, 0)

    def topology(self) -> Topology | None:
        """The mesh stored in the stream's topology section (None when it has none)."""
        if self.topology_section is None:
            return None
        if not hasattr(self, "_topology"):
            self._topology = decode_topology(
                self.topology_section, self.header.n_vertices, self.header.topology_hash, self.path or "stream"
            )
        return self._topology

    def check(
        self,
        topology_hash: bytes | str | None = None,
        model_hash: bytes | str | None = None,
        latent_shape: tuple[int, int] | None = None,
    ) -> None:
        """Raise :class:`TopologyMismatchError` if the stream is for another mesh or model
        (``latent_shape``: the model's, which the header must repeat)."""
        h = self.header
        if topology_hash is not None and digest(topology_hash, "topology_hash") != h.topology_hash:
            raise TopologyMismatchError("stream was made for a different mesh topology", self.path)
        if model_hash is not None and self.has_model and digest(model_hash, "model_hash") != h.model_hash:
            raise TopologyMismatchError("stream was made with a different model", self.path)
        if latent_shape is not None and self.has_model and tuple(latent_shape) != h.latent_shape:
            raise StreamError(f"stream header declares latents {h.latent_shape}, its model has "
                              f"{tuple(latent_shape)} (corrupt)", self.path)

    def _chunks_for(self, start: int, stop: int) -> list[int]:
        if start >= stop:
            return []
        return [
            i
            for i, e in enumerate(self.chunk_index)
            if e.first_frame < stop and e.first_frame + e.n_frames > start
        ]

    def _range(self, start: int, stop: int | None) -> tuple[int, int]:
        n = self.header.n_frames
        stop = n if stop is None else stop
        if not 0 <= start <= stop <= n:
            raise InputError(f"frame range {start}:{stop} outside 0:{n}", self.path)
        return start, stop

    def _layout(self) -> ChunkLayout:
        h = self.header
        return ChunkLayout(h.version, h.n_vertices, h.latent_shape, h.step, h.bounded, h.max_error, self.path)

    def _parse(self, i: int) -> tuple:
        """Chunk ``i``: (reader at its residual, kind byte, latents or None, recon CRC)."""
        return parse_chunk(self.read_chunk(i), self._layout(), i, self.chunk_index[i].n_frames)

    def latents(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Decoded (dequantised) latents per chunk; needs no decoder (NaN where a chunk has none)."""
        start, stop = self._range(start, stop)
        L, C = self.header.latent_shape
        for i in self._chunks_for(start, stop):
            e = self.chunk_index[i]
            _, _, lat, _ = self._parse(i)
            if lat is None:
                lat = np.full((e.n_frames, L, C), np.nan, np.float32)
            a, b = max(start, e.first_frame), min(stop, e.first_frame + e.n_frames)
            yield a, lat[a - e.first_frame : b - e.first_frame]

    def frames(
        self,
        decode: Decode | None = None,
        start: int = 0,
        stop: int | None = None,
        *,
        topology: Topology | None = None,
        on_mismatch: str = "raise",
        threads: int | None = None,
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Decoded positions, one block per chunk, for frames ``start:stop``.

        Only the chunks overlapping the range are read. The decoder always sees whole chunks
        (exactly the batches the encoder decoded), so its output is reproducible.

        Args:
            decode: the model's decoder (must match the stream's model); not needed for a
                stream made without a model.
            topology: the mesh, for streams without a topology section (the model's).
            on_mismatch: in error-bounded streams, what to do when the decoder's
                reconstruction differs from the encoder's (other machine or runtime):
                ``"raise"`` (default) a :class:`StreamError`; ``"warn"`` decode anyway, the
                bound then holds up to the reconstruction difference (error <= E + |delta|).
            threads: chunks decoded at once, ahead of the one yielded (None: every core this
                process may use); the frames do not depend on it.
        """
        start, stop = self._range(start, stop)
        n_threads = resolve_threads(threads)
        h = self.header
        trav = None
        if h.bounded and h.version >= 2:
            topo = self.topology() or topology
            if topo is not None:
                if topo.hash_bytes() != h.topology_hash:
                    raise TopologyMismatchError("stream was made for a different mesh topology", self.path)
                trav = spatial.traversal_for(topo)
        layout = self._layout()
        wanted = self._chunks_for(start, stop)

        def payloads() -> Iterator[tuple[int, bytes]]:
            for i in wanted:  # read in the caller's thread: the file is not shared with workers
                yield i, self.read_chunk(i)

        def decode_one(item: tuple[int, bytes]) -> tuple[int, np.ndarray]:
            i, payload = item
            n = self.chunk_index[i].n_frames
            return i, decode_chunk(payload, layout, i, n, decode, trav, on_mismatch)

        ahead = chunks_in_flight(n_threads, h.chunk_frames, h.n_vertices)
        with kernel_cores(threads):
            for i, out in ordered_map(decode_one, payloads(), n_threads, ahead):
                e = self.chunk_index[i]
                a, b = max(start, e.first_frame), min(stop, e.first_frame + e.n_frames)
                yield a, out[a - e.first_frame : b - e.first_frame]

    def read(self, decode: Decode | None = None, start: int = 0, stop: int | None = None, **kw) -> np.ndarray:
        """All frames ``start:stop`` as one ``[n, V, 3]`` float32 array (``kw``: see :meth:`frames`)."""
        parts = [b for _, b in self.frames(decode, start, stop, **kw)]
        if not parts:
            return np.zeros((0, self.header.n_vertices, 3), np.float32)
        return np.concatenate(parts)

    def chunk_codings(self) -> list[str]:
        """What each chunk used, e.g. ``"latents(delta)+spatial"`` or ``"spatial"``."""
        out = []
        for e in self.chunk_index:
            if self.header.version == 1:
                b = self._read(e.offset + CHUNK_HEAD_SIZE, 1)
                name = f"latents({PRED_NAMES.get(b[0], '?')})" if b else "?"
                out.append(name + ("+residual" if self.header.bounded else ""))
                continue
            b = self._read(e.offset + CHUNK_HEAD_SIZE, 2)
            if not b:
                out.append("?")
                continue
            kind = b[0]
            name = chunk_kind_name(kind)
            if kind & KIND_LATENTS and len(b) > 1:
                name = name.replace("latents", f"latents({PRED_NAMES.get(b[1], '?')})", 1)
            out.append(name)
        return out

    def info(self) -> dict:
        """Summary for ``vcm info``: header fields, sizes, rate and per-chunk coding."""
        h = self.header
        codings: dict[str, int] = {}
        for name in self.chunk_codings():
            codings[name] = codings.get(name, 0) + 1
        nv = max(h.n_frames * h.n_vertices, 1)
        step = None
        if h.step.size:
            step = float(h.step[0]) if np.all(h.step == h.step[0]) else h.step.tolist()
        return {
            "path": self.path,
            "format": f"vcm stream v{h.version}",
            "flags": [n for bit, n in FLAG_NAMES if h.flags & bit],
            "topology_hash": h.topology_hash.hex(),
            "model_hash": h.model_hash.hex() if self.has_model else None,
            "frames": h.n_frames,
            "vertices": h.n_vertices,
            "latent_shape": list(h.latent_shape),
            "chunk_frames": h.chunk_frames,
            "chunks": h.n_chunks,
            "bytes": self.size,
            "bpvf": 8.0 * self.size / nv,
            "frame_rate": h.frame_rate,
            "step": step,
            "temporal_requested": h.temporal,
            "chunk_coding": codings,
            "max_error": h.max_error,
            "embedded_model_bytes": len(self.embedded_model) if self.embedded_model else 0,
            "topology_bytes": len(self.topology_section) if self.topology_section else 0,
        }


def open_stream(path: str | os.PathLike[str] | bytes) -> StreamReader:
    """Open and validate a ``.vcm`` stream (path or bytes); raises :class:`StreamError`."""
    return StreamReader(path)
