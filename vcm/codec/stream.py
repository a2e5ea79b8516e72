"""The ``.vcm`` container: header, optional embedded model, chunks, chunk index, trailer.

Byte layout: docs/format.md (section 3). Everything is little-endian. The header, the embedded
model, every chunk and the index carry a CRC32 (``zlib.crc32``); every length and count is
checked against the file size before anything is allocated, so a truncated or damaged file
fails with a :class:`StreamError` naming it.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import IO

import numpy as np

from vcm.errors import StreamError

MAGIC = b"\x89VCM\r\n\x1a\n"
VERSION = 4
#: Versions this reader decodes (version 1: every chunk carries latents, no chunk kind byte;
#: version 3 adds the compiled kernel's residual modes 4-6 and lossless streams; version 4 codes
#: those modes' data as three axis substreams, docs/format.md 3.3.4; version 5, written only by
#: streams with reference chunks, adds them, docs/format.md 3.3.5; version 6, written only by
#: lossless streams with a mapped block, adds lossless v2's decimal grids, docs/format.md 3.3.6;
#: version 7, written only by streams with warp chunks, adds those, docs/format.md 3.3.7;
#: version 8, written only by lossless streams with a rigid pose block, adds it, docs/format.md 3.3.8;
#: version 9, written only by bounded streams with a rigid grid-first block, adds it, docs/format.md 3.3.9).
READABLE_VERSIONS = (1, 2, 3, 4, 5, 6, 7, 8, 9)
CHUNK_MAGIC = b"VCHK"
INDEX_MAGIC = b"VIDX"
MODEL_MAGIC = b"VMDL"
TOPOLOGY_MAGIC = b"VTOP"
END_MAGIC = b"VEND"

FLAG_BOUNDED = 1 << 0  #: error-bounded residual layer present (max_error > 0)
FLAG_EMBEDDED_MODEL = 1 << 1  #: a decoder model section follows the header
FLAG_TEMPORAL = 1 << 2  #: at least one chunk uses temporal prediction (informational)
FLAG_TOPOLOGY = 1 << 3  #: a topology section follows (version 2): decodable without a model
#: version 3: bit-exact float32 (with FLAG_BOUNDED and max_error 0; every chunk's residual is lossless)
FLAG_LOSSLESS = 1 << 4
KNOWN_FLAGS = FLAG_BOUNDED | FLAG_EMBEDDED_MODEL | FLAG_TEMPORAL | FLAG_TOPOLOGY | FLAG_LOSSLESS
FLAG_NAMES = ((FLAG_BOUNDED, "bounded"), (FLAG_EMBEDDED_MODEL, "embedded-model"),
              (FLAG_TEMPORAL, "temporal"), (FLAG_TOPOLOGY, "topology"), (FLAG_LOSSLESS, "lossless"))

TEMPORAL_CODES = {"off": 0, "on": 1, "order2": 2, "auto": 3}
TEMPORAL_NAMES = {v: k for k, v in TEMPORAL_CODES.items()}
ENTROPY_CONSTRICTION_ANS = 1

_HEAD_FIXED = struct.Struct("<8sHHI32s32sIIIIII BBH dd")  # then f32 step[C], u32 crc
_CHUNK_HEAD = struct.Struct("<4sIIII")  # magic, first, count, payload size, crc
_INDEX_ENTRY = struct.Struct("<QIII")  # offset, record size, first frame, frame count
_TRAILER = struct.Struct("<QI4s")  # index offset, crc32 of the 8 offset bytes, end magic
_C_OFFSET = 92  # byte offset of the latent channel count C in the header
#: Bytes of a chunk record before its payload, and of one chunk-index row.
CHUNK_HEAD_SIZE = _CHUNK_HEAD.size
INDEX_ENTRY_SIZE = _INDEX_ENTRY.size
#: Bytes of a stream that do not depend on its chunks: header (besides the 4*C step table),
#: index head and CRC, trailer; a model or topology section adds 16 bytes around its payload.
FIXED_BYTES = _HEAD_FIXED.size + 4 + 12 + _TRAILER.size
SECTION_OVERHEAD = 16

#: Caps checked before anything is allocated (docs/security.md). Decoding one chunk holds a
#: few int64/float64 arrays of frames x vertices x 3 values: 2^26 values bound that by about
#: 2 GB for a hostile header (writers keep real chunks far smaller, R's chunk budget).
MAX_CHUNK_VALUES = 1 << 26
MAX_VERTICES = MAX_CHUNK_VALUES // 3
_MAX_CHANNELS = 1 << 16


@dataclass
class StreamHeader:
    """Decoded fixed header of a ``.vcm`` stream (see docs/format.md (section 3))."""

    version: int
    flags: int
    topology_hash: bytes
    model_hash: bytes
    n_frames: int
    n_vertices: int
    latent_shape: tuple[int, int]
    chunk_frames: int
    n_chunks: int
    temporal: str
    entropy_coder: int
    max_error: float | None
    frame_rate: float | None
    step: np.ndarray = field(repr=False)

    @property
    def bounded(self) -> bool:
        return bool(self.flags & FLAG_BOUNDED)

    @property
    def lossless(self) -> bool:
        return bool(self.flags & FLAG_LOSSLESS)

    @property
    def has_embedded_model(self) -> bool:
        return bool(self.flags & FLAG_EMBEDDED_MODEL)

    def header_size(self) -> int:
        return _HEAD_FIXED.size + 4 * self.latent_shape[1] + 4

    def pack(self) -> bytes:
        """The header's bytes; an error-bounded header with ``max_error`` 0 is lossless
        (``FLAG_LOSSLESS`` set here, so writers need not)."""
        if self.flags & FLAG_BOUNDED and self.max_error == 0.0:
            self.flags |= FLAG_LOSSLESS
        L, C = self.latent_shape
        fixed = _HEAD_FIXED.pack(
            MAGIC,
            self.version,
            self.flags,
            self.header_size(),
            self.topology_hash,
            self.model_hash,
            self.n_frames,
            self.n_vertices,
            L,
            C,
            self.chunk_frames,
            self.n_chunks,
            TEMPORAL_CODES[self.temporal],
            self.entropy_coder,
            0,
            self.max_error or 0.0,
            self.frame_rate or 0.0,
        )
        body = fixed + np.asarray(self.step, "<f4").tobytes()
        return body + struct.pack("<I", zlib.crc32(body))


@dataclass
class ChunkEntry:
    """One chunk-index row: where the chunk record lies and which frames it holds."""

    offset: int
    size: int
    first_frame: int
    n_frames: int


def _err(path: str | None, msg: str) -> StreamError:
    return StreamError(msg, path)


def parse_header(data: bytes, file_size: int, path: str | None) -> StreamHeader:
    """Parse and validate the header at the start of ``data`` (the first bytes of the file)."""
    if len(data) < 8 or data[:8] != MAGIC:
        raise _err(path, "not a vcm stream (bad magic)")
    if len(data) < 12:
        raise _err(path, "truncated stream header")
    version, flags = struct.unpack_from("<HH", data, 8)
    if version not in READABLE_VERSIONS:
        raise _err(path, f"unsupported stream version {version} (this vcm reads versions "
                         f"{', '.join(map(str, READABLE_VERSIONS))}; a newer vcm wrote it?)")
    if len(data) < _HEAD_FIXED.size:
        raise _err(path, "truncated stream header")
    f = _HEAD_FIXED.unpack_from(data, 0)
    (
        _,
        _,
        _,
        hsize,
        topo,
        model,
        n_frames,
        n_vertices,
        L,
        C,
        chunk_frames,
        n_chunks,
        temporal,
        coder,
        reserved,
        max_error,
        frame_rate,
    ) = f
    if C > _MAX_CHANNELS or hsize != _HEAD_FIXED.size + 4 * C + 4:
        raise _err(path, "corrupt stream header (size field)")
    if hsize > file_size or hsize > len(data):
        raise _err(path, "truncated stream header")
    body = data[: hsize - 4]
    (crc,) = struct.unpack_from("<I", data, hsize - 4)
    if zlib.crc32(body) != crc:
        raise _err(path, "stream header CRC mismatch (corrupt file)")
    # Flags are checked after the CRC so a bit flip reads as corruption, a newer writer's
    # feature as "unknown flags".
    if flags & ~KNOWN_FLAGS:
        raise _err(path, f"stream uses unknown flags 0x{flags & ~KNOWN_FLAGS:04x} (newer vcm?)")
    if temporal not in TEMPORAL_NAMES or coder != ENTROPY_CONSTRICTION_ANS or reserved:
        raise _err(path, "stream header has unknown coding parameters (newer vcm?)")
    # Version 2 streams without a latent model have L = C = 0 (and a zero model hash).
    no_model = version >= 2 and L == 0 and C == 0
    if (not no_model and min(L, C) < 1) or min(n_vertices, chunk_frames) < 1 or n_chunks > n_frames:
        raise _err(path, "corrupt stream header (zero dimension)")
    if no_model and not flags & FLAG_BOUNDED:
        raise _err(path, "corrupt stream header (no model and no error-bounded layer)")
    if n_vertices > MAX_VERTICES or chunk_frames * max(L * C, n_vertices * 3) > MAX_CHUNK_VALUES:
        raise _err(path, f"stream chunks hold more than {MAX_CHUNK_VALUES} values (the decoding cap)")
    if version < 2 and flags & FLAG_TOPOLOGY:
        raise _err(path, "corrupt stream header (flags)")
    if (n_frames > 0) != (n_chunks > 0) or n_chunks * chunk_frames < n_frames:
        raise _err(path, "corrupt stream header (frame/chunk counts disagree)")
    bounded = bool(flags & FLAG_BOUNDED)
    lossless = bool(flags & FLAG_LOSSLESS)
    # max_error 0 only in lossless streams (version 3), which are also "bounded" (E = 0).
    bound_ok = (max_error == 0 and bounded and version >= 3) if lossless else bounded == (max_error > 0)
    if not bound_ok or not np.isfinite(max_error) or not np.isfinite(frame_rate):
        raise _err(path, "corrupt stream header (error bound)")
    step = np.frombuffer(data, "<f4", C, _HEAD_FIXED.size).astype(np.float32)
    if C and not (np.all(np.isfinite(step)) and np.all(step > 0)):
        raise _err(path, "corrupt stream header (quantisation steps)")
    return StreamHeader(
        version=version,
        flags=flags,
        topology_hash=bytes(topo),
        model_hash=bytes(model),
        n_frames=n_frames,
        n_vertices=n_vertices,
        latent_shape=(L, C),
        chunk_frames=chunk_frames,
        n_chunks=n_chunks,
        temporal=TEMPORAL_NAMES[temporal],
        entropy_coder=coder,
        max_error=float(max_error) if bounded else None,
        frame_rate=frame_rate if frame_rate > 0 else None,
        step=step,
    )


class StreamWriter:
    """Writes a stream to a seekable binary file; the header is rewritten by :meth:`finish`."""

    def __init__(
        self, f: IO[bytes], header: StreamHeader, embedded_model: bytes | None, topology: bytes | None = None
    ) -> None:
        self.f = f
        self.header = header
        self.start = f.tell()
        if embedded_model is not None:
            header.flags |= FLAG_EMBEDDED_MODEL
        if topology is not None:
            header.flags |= FLAG_TOPOLOGY
        f.write(header.pack())
        for magic, blob in ((MODEL_MAGIC, embedded_model), (TOPOLOGY_MAGIC, topology)):
            if blob is not None:
                f.write(magic + struct.pack("<Q", len(blob)) + blob + struct.pack("<I", zlib.crc32(blob)))
        self.entries: list[ChunkEntry] = []
        self.n_frames = 0

    def write_chunk(self, first_frame: int, n_frames: int, payload: bytes) -> int:
        """Append one chunk record; returns its size in bytes."""
        if first_frame != self.n_frames:
            raise ValueError("chunks must be written in frame order")
        fields = struct.pack("<III", first_frame, n_frames, len(payload))
        crc = zlib.crc32(payload, zlib.crc32(fields))
        rec = CHUNK_MAGIC + fields + struct.pack("<I", crc) + payload
        self.entries.append(ChunkEntry(self.f.tell() - self.start, len(rec), first_frame, n_frames))
        self.f.write(rec)
        self.n_frames += n_frames
        return len(rec)

    def finish(self, extra_flags: int = 0) -> int:
        """Write index and trailer, patch the header's counts; returns the total size."""
        index_offset = self.f.tell() - self.start
        body = (
            INDEX_MAGIC
            + struct.pack("<I", len(self.entries))
            + b"".join(_INDEX_ENTRY.pack(e.offset, e.size, e.first_frame, e.n_frames) for e in self.entries)
        )
        self.f.write(body + struct.pack("<I", zlib.crc32(body)))
        off = struct.pack("<Q", index_offset)
        self.f.write(_TRAILER.pack(index_offset, zlib.crc32(off), END_MAGIC))
        end = self.f.tell()
        self.header.n_frames = self.n_frames
        self.header.n_chunks = len(self.entries)
        self.header.flags |= extra_flags
        self.f.seek(self.start)
        self.f.write(self.header.pack())
        self.f.seek(end)
        return end - self.start


class Container:
    """Validated view of a stream file: header, embedded model, chunk index; reads chunks.

    Args:
        source: a path, or the stream's bytes.
    """

    def __init__(self, source: str | os.PathLike[str] | bytes) -> None:
        if isinstance(source, (bytes, bytearray, memoryview)):
            self.path: str | None = None
            self._data: bytes | None = bytes(source)
            self.size = len(self._data)
        else:
            self.path = os.fspath(source)
            self._data = None
            try:
                self.size = os.path.getsize(self.path)
            except OSError as e:
                raise StreamError(f"cannot open stream ({e.strerror})", self.path) from None
        #: Indices of chunks read so far (lets tests and tools check range reads).
        self.chunks_read: list[int] = []
        head = self._read(0, _HEAD_FIXED.size)
        if len(head) == _HEAD_FIXED.size and head[:8] == MAGIC:
            (c,) = struct.unpack_from("<I", head, _C_OFFSET)
            if c <= _MAX_CHANNELS:  # otherwise parse_header reports the bad size field
                head = self._read(0, min(self.size, _HEAD_FIXED.size + 4 * c + 4))
        self.header = parse_header(head, self.size, self.path)
        pos = self.header.header_size()
        self.embedded_model: bytes | None = None
        self.topology_section: bytes | None = None
        if self.header.has_embedded_model:
            self.embedded_model, pos = self._section(pos, MODEL_MAGIC, "embedded model")
        if self.header.flags & FLAG_TOPOLOGY:
            self.topology_section, pos = self._section(pos, TOPOLOGY_MAGIC, "topology")
        self.data_start = pos
        self.chunk_index = self._read_index()

    def _section(self, pos: int, magic: bytes, what: str) -> tuple[bytes, int]:
        """A ``magic, u64 length, payload, u32 crc`` section at ``pos``: (payload, next pos)."""
        m = self._read(pos, 12)
        if len(m) < 12 or m[:4] != magic:
            raise _err(self.path, f"{what} section missing or corrupt")
        (n,) = struct.unpack_from("<Q", m, 4)
        if n > self.size - pos - 16:
            raise _err(self.path, f"{what} section is truncated")
        blob = self._read(pos + 12, n + 4)
        (crc,) = struct.unpack_from("<I", blob, n)
        if zlib.crc32(blob[:n]) != crc:
            raise _err(self.path, f"{what} section CRC mismatch (corrupt file)")
        return bytes(blob[:n]), pos + 16 + n

    # ------------------------------------------------------------------ raw access
    def _read(self, offset: int, n: int) -> bytes:
        if self._data is not None:
            return self._data[offset : offset + n]
        try:
            with open(self.path, "rb") as f:
                f.seek(offset)
                return f.read(n)
        except OSError as e:
            raise StreamError(f"cannot read stream ({e.strerror})", self.path) from None

    def _read_index(self) -> list[ChunkEntry]:
        h = self.header
        if self.size < self.data_start + 12 + _TRAILER.size:
            raise _err(self.path, "stream is truncated (no chunk index)")
        t = self._read(self.size - _TRAILER.size, _TRAILER.size)
        index_offset, crc, end = _TRAILER.unpack(t)
        if end != END_MAGIC or zlib.crc32(t[:8]) != crc:
            raise _err(self.path, "stream is truncated or its trailer is corrupt")
        index_size = 12 + _INDEX_ENTRY.size * h.n_chunks
        if index_offset < self.data_start or index_offset + index_size + _TRAILER.size != self.size:
            raise _err(self.path, "chunk index offset does not match the file size (corrupt)")
        body = self._read(index_offset, index_size)
        if body[:4] != INDEX_MAGIC or struct.unpack_from("<I", body, 4)[0] != h.n_chunks:
            raise _err(self.path, "chunk index is corrupt")
        if zlib.crc32(body[:-4]) != struct.unpack_from("<I", body, index_size - 4)[0]:
            raise _err(self.path, "chunk index CRC mismatch (corrupt file)")
        entries = []
        expect_off, expect_frame = self.data_start, 0
        for i in range(h.n_chunks):
            e = ChunkEntry(*_INDEX_ENTRY.unpack_from(body, 8 + i * _INDEX_ENTRY.size))
            # Chunks tile the data region exactly and frames run 0..n-1 without gaps.
            if (
                e.offset != expect_off
                or e.size < _CHUNK_HEAD.size
                or e.first_frame != expect_frame
                or not 1 <= e.n_frames <= h.chunk_frames
            ):
                raise _err(self.path, f"chunk index entry {i} is inconsistent (corrupt)")
            expect_off += e.size
            expect_frame += e.n_frames
            entries.append(e)
        if expect_off != index_offset or expect_frame != h.n_frames:
            raise _err(self.path, "chunk index does not cover the stream (corrupt)")
        return entries

    def read_chunk(self, i: int) -> bytes:
        """Payload of chunk ``i`` after CRC and consistency checks."""
        e = self.chunk_index[i]
        rec = self._read(e.offset, e.size)
        self.chunks_read.append(i)
        if len(rec) != e.size:
            raise _err(self.path, f"chunk {i} is truncated")
        magic, first, count, psize, crc = _CHUNK_HEAD.unpack_from(rec, 0)
        payload = rec[_CHUNK_HEAD.size :]
        crc_ok = zlib.crc32(payload, zlib.crc32(rec[4:16])) == crc
        if magic != CHUNK_MAGIC or psize != len(payload) or not crc_ok:
            raise _err(self.path, f"chunk {i} CRC mismatch (corrupt file)")
        if first != e.first_frame or count != e.n_frames:
            raise _err(self.path, f"chunk {i} disagrees with the chunk index (corrupt)")
        return payload
