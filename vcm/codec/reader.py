"""Reading ``.vcm`` streams: :class:`StreamReader` (header, index, chunks on demand), :func:`open_stream`.

The container (:class:`vcm.codec.stream.Container`) validates the header and index; each
chunk's payload is decoded by :func:`vcm.codec.chunk.decode_chunk`, the next chunks ahead in
threads when asked, and yielded in order.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from vcm.codec import lossless, spatial
from vcm.codec.chunk import (
    KIND_LATENTS,
    KIND_REFERENCE,
    REFERENCE_VERSION,
    ChunkLayout,
    Decode,
    Reference,
    chunk_kind_name,
    decode_chunk,
    parse_chunk,
    read_reference,
)
from vcm.codec.entropy import ByteReader
from vcm.codec.memo import BoundedMemo
from vcm.codec.model import digest
from vcm.codec.parallel import kernel_cores, ordered_map
from vcm.codec.params import chunks_in_flight, resolve_threads
from vcm.codec.quantize import PRED_NAMES
from vcm.codec.stream import CHUNK_HEAD_SIZE, FLAG_NAMES, Container
from vcm.codec.topology_section import decode_topology
from vcm.errors import InputError, StreamError, TopologyMismatchError
from vcm.formats.topology import Topology

#: Topology sections decoded lately in this process, by their exact bytes (with the vertex count
#: and hash the header gives): decoding one is serial and comes before any chunk (3-13 ms CPU on
#: the shared sets, 4-15 % of a warm decode); the same section decodes to the same mesh, so a
#: stream of a mesh read before skips it. Only sections of at most this many bytes are kept, and
#: meshes of at most 256 MiB of cells in all (a decoded mesh is far larger than its section).
TOPOLOGY_MEMO_MAX_BYTES = 1 << 22
_TOPOLOGY_MEMO: BoundedMemo[Topology] = BoundedMemo(
    8, 1 << 28, 1 << 28, lambda t: t.cells.nbytes + (0 if t.sizes is None else t.sizes.nbytes))


def _decoded_topology(section: bytes, n_vertices: int, topology_hash: bytes, what: str) -> Topology:
    """``decode_topology(...)`` of a section, from the memo where these bytes were decoded before;
    the caller gets its own copy of the cell arrays (it may change them)."""
    key = (section, int(n_vertices), bytes(topology_hash))
    topo = _TOPOLOGY_MEMO.get(key)
    if topo is None:
        topo = decode_topology(section, n_vertices, topology_hash, what)
        if len(section) <= TOPOLOGY_MEMO_MAX_BYTES:
            _TOPOLOGY_MEMO.put(key, topo)
    sizes = None if topo.sizes is None else topo.sizes.copy()
    return Topology(topo.n_vertices, topo.kind, topo.cells.copy(), sizes)


def _check_finite(block: np.ndarray, index: int, path: str | None) -> None:
    """Refuse a chunk whose decoded positions are not all finite: no encoder writes one (its
    input is finite), but a forged step or grid can reach infinity (``float32(rec + q * s)``
    with s near a forged E) and a lossless block any bit pattern, NaN included. Two
    reductions, no temporary array (NaN propagates through min and max)."""
    if block.size and not (np.isfinite(block.min()) and np.isfinite(block.max())):
        raise StreamError(f"chunk {index} decodes to positions that are not finite (corrupt)", path)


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
            self._topology = _decoded_topology(
                bytes(self.topology_section), self.header.n_vertices, self.header.topology_hash,
                self.path or "stream")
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
        """Chunk ``i``: (reader at its residual, kind byte, latents or None, recon CRC, reference)."""
        return parse_chunk(self.read_chunk(i), self._layout(), i, self.chunk_index[i].n_frames)

    def reference(self, i: int) -> Reference | None:
        """Chunk ``i``'s reference (None: a key chunk), read from its first payload bytes before
        the chunk's CRC is checked; decoding checks it again against the verified payload."""
        if self.header.version < REFERENCE_VERSION:
            return None
        cache = self.__dict__.setdefault("_refs", {})
        if i not in cache:
            e = self.chunk_index[i]
            head = self._read(e.offset + CHUNK_HEAD_SIZE, min(4, e.size - CHUNK_HEAD_SIZE))
            ref = None
            if head and head[0] & KIND_REFERENCE:
                ref = read_reference(ByteReader(head[1:], what=f"{self.path or 'stream'}: chunk {i}"),
                                     i, e.n_frames, self.path)
            cache[i] = ref
        return cache[i]

    def _verified_reference(self, i: int, payload: bytes) -> Reference | None:
        """The reference in chunk ``i``'s CRC-checked payload (None: a key chunk)."""
        if not payload or not payload[0] & KIND_REFERENCE:
            return None
        what = f"{self.path or 'stream'}: chunk {i}"
        return read_reference(ByteReader(payload[1:], what=what), i, self.chunk_index[i].n_frames, self.path)

    def key_of(self, i: int) -> int:
        """The key chunk of chunk ``i``'s group (docs/format.md 3.3.5): the nearest chunk at or
        before it without a reference. Checks the group rules on the way: chunk 0 is a key, a
        group spans at most ``chunk_frames`` frames, every reference stays inside its group."""
        k = i
        while self.reference(k) is not None:
            if k == 0:
                raise StreamError("chunk 0 references earlier frames (corrupt)", self.path)
            k -= 1
            e = self.chunk_index[i]
            if e.first_frame + e.n_frames - self.chunk_index[k].first_frame > self.header.chunk_frames:
                raise StreamError(f"chunk {i}'s key group spans more than {self.header.chunk_frames} "
                                  "frames (corrupt)", self.path)
        key_first = self.chunk_index[k].first_frame
        for j in range(k + 1, i + 1):
            self._check_group_member(j, key_first, k)
        return k

    def _check_group_member(self, j: int, key_first: int, key: int | None = None) -> None:
        """Reference chunk ``j``'s group rules against its key chunk's first frame: it reads no
        frame before the key chunk, and the group up to it spans at most ``chunk_frames``."""
        e, ref = self.chunk_index[j], self.reference(j)
        if ref is None or ref.reach(e.first_frame, e.n_frames) < key_first:
            key_name = "" if key is None else f" {key}"
            raise StreamError(f"chunk {j} references frames before its key chunk{key_name} (corrupt)",
                              self.path)
        if e.first_frame + e.n_frames - key_first > self.header.chunk_frames:
            raise StreamError(f"chunk {j}'s key group spans more than {self.header.chunk_frames} "
                              "frames (corrupt)", self.path)

    def _groups(self, wanted: list[int]) -> list[list[int]]:
        """The chunks to decode for ``wanted``, in key groups: each group from its key chunk to
        the last wanted chunk in it (a stream without references: one chunk per group)."""
        if not wanted:
            return []
        if self.header.version < REFERENCE_VERSION:
            return [[i] for i in wanted]
        groups: list[list[int]] = []
        first = self.key_of(wanted[0])  # checks the rules from the key chunk to wanted[0]
        key_first = self.chunk_index[first].first_frame
        for i in range(first, wanted[-1] + 1):
            e, ref = self.chunk_index[i], self.reference(i)
            if ref is None or not groups:
                groups.append([])
                key_first = e.first_frame
            elif i > wanted[0]:  # the same rules as key_of, one chunk at a time (linear)
                self._check_group_member(i, key_first)
            groups[-1].append(i)
        return groups

    def latents(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Decoded (dequantised) latents per chunk; needs no decoder (NaN where a chunk has none)."""
        start, stop = self._range(start, stop)
        L, C = self.header.latent_shape
        for i in self._chunks_for(start, stop):
            e = self.chunk_index[i]
            _, _, lat, _, _ = self._parse(i)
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

        Only the chunks overlapping the range are read, and in a version-5 stream the chunks
        of their key groups before them (a reference chunk needs its group's earlier frames;
        key groups decode in parallel, a group's chunks in order). The decoder always sees
        whole chunks (exactly the batches the encoder decoded), so its output is reproducible.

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
        groups = self._groups(wanted)

        def payloads() -> Iterator[list[tuple[int, bytes]]]:
            for g in groups:  # read in the caller's thread: the file is not shared with workers
                yield [(i, self.read_chunk(i)) for i in g]

        def decode_group(items: list[tuple[int, bytes]]) -> list[tuple[int, np.ndarray]]:
            # The group's decoded frames (at most chunk_frames of them, the header's cap) are
            # what its reference chunks may read; nothing outside the group is kept.
            key_first = self.chunk_index[items[0][0]].first_frame
            done: list[np.ndarray] = []
            n_done = 0

            def history(frames: np.ndarray) -> np.ndarray:
                if frames.size and (frames.min() < key_first or frames.max() >= key_first + n_done):
                    raise StreamError("a chunk references frames outside its key group (corrupt)", self.path)
                allf = done[0] if len(done) == 1 else np.concatenate(done)
                done[:] = [allf]
                return allf[frames - key_first]

            out = []
            for i, payload in items:
                e = self.chunk_index[i]
                if h.version >= REFERENCE_VERSION and self._verified_reference(i, payload) != self.reference(i):
                    raise StreamError(f"chunk {i} changed while it was read (corrupt)", self.path)
                block = decode_chunk(payload, layout, i, e.n_frames, decode, trav, on_mismatch,
                                     first=e.first_frame, history=history)
                _check_finite(block, i, self.path)
                done.append(block)
                n_done += e.n_frames
                if i in wanted_set:
                    out.append((i, block))
            return out

        wanted_set = set(wanted)
        ahead = chunks_in_flight(n_threads, h.chunk_frames, h.n_vertices)
        with kernel_cores(threads):
            for group in ordered_map(decode_group, payloads(), n_threads, ahead):
                for i, out in group:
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
        for i, e in enumerate(self.chunk_index):
            if self.header.version == 1:
                b = self._read(e.offset + CHUNK_HEAD_SIZE, 1)
                name = f"latents({PRED_NAMES.get(b[0], '?')})" if b else "?"
                out.append(name + ("+residual" if self.header.bounded else ""))
                continue
            b = self._read(e.offset + CHUNK_HEAD_SIZE, min(16, e.size - CHUNK_HEAD_SIZE))
            if not b:
                out.append("?")
                continue
            kind = b[0]
            name = chunk_kind_name(kind)
            grids = lossless.describe_chunk(b)
            if grids:  # version 6: the axes' decimal grids
                name = f"lossless v2 ({grids})"
            # version 9: a key chunk's grid-first block (kind, r = 4, f64 step, τ) with RIGID_GRID
            if kind == (4 + 1) << 1 and len(b) > 10 and b[1] == 4 and b[10] == lossless.GRID_RIGID:
                name += " (rigid)"
            if kind & KIND_LATENTS and len(b) > 1:
                name = name.replace("latents", f"latents({PRED_NAMES.get(b[1], '?')})", 1)
            if kind & KIND_REFERENCE:
                try:
                    ref = self.reference(i)
                except StreamError:
                    ref = None
                name = name.replace("ref", ref.name if ref is not None else "ref?", 1)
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
            # Version 5: chunks coded over earlier decoded frames (held: the frame before the
            # chunk; lagN: frame t - N), and the key chunks that start their groups; version 7:
            # warp chunks (the frame before each frame, moved).
            "reference_chunks": sum(n for k, n in codings.items()
                                    if k.startswith(("held", "lag", "ref", "warp"))),
            "max_error": h.max_error,
            "embedded_model_bytes": len(self.embedded_model) if self.embedded_model else 0,
            "topology_bytes": len(self.topology_section) if self.topology_section else 0,
        }


def open_stream(path: str | os.PathLike[str] | bytes) -> StreamReader:
    """Open and validate a ``.vcm`` stream (path or bytes); raises :class:`StreamError`."""
    return StreamReader(path)
