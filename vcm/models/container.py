"""The ``.vcmm`` container: named, checksummed sections behind one header (the layout every
model bundle kind shares; docs/format-bundle.md is the normative description).

Byte layout (all little-endian)::

    0   4  magic b"VCMM"
    4   2  u16 format version (FORMAT_VERSION)
    6   2  u16 flags (bit 0: decoder only, bit 1: float16 weights, bit 2: compact)
    8   4  u32 section count n
    12  4  u32 CRC32 of bytes 0..11 followed by the section table
    16  72*n section table: name (24 bytes ASCII, NUL padded), u64 offset, u64 length,
           32-byte SHA-256 of the section bytes
    ... section bytes, each starting on an 8-byte boundary
"""

from __future__ import annotations

import hashlib
import os
import struct
import zlib
from collections.abc import Mapping, Sequence

from vcm.errors import InputError, StreamError

MAGIC = b"VCMM"
#: The newest container version this reader knows. Version 2 (docs/format-bundle.md §4) has the
#: layout of version 1; it marks kinds a version-1 reader must refuse (piecewise-rigid models).
#: Writers of the older kinds still write 1, so their bytes and model hashes are unchanged.
FORMAT_VERSION = 2
FLAG_DECODER_ONLY = 1
FLAG_FLOAT16 = 2
#: Weights stored as 8- or 12-bit integers with per-tensor scales (``Cast`` + ``Mul`` in the
#: graph), and the ``encoder``/``decoder`` sections zlib-compressed (``ModelBundle.compact``).
FLAG_COMPACT = 4
_HEAD = struct.Struct("<4sHHII")
_ENTRY = struct.Struct("<24sQQ32s")
_ALIGN = 8

#: Flag bits this reader knows; a bundle with any other bit set is refused.
KNOWN_FLAGS = FLAG_DECODER_ONLY | FLAG_FLOAT16 | FLAG_COMPACT
#: A compact bundle's compressed sections may inflate to at most this many times their size.
MAX_INFLATE_RATIO = 64
#: Sections a compact bundle stores zlib-compressed.
COMPRESSED_SECTIONS = ("encoder", "decoder", "template", "cells", "sizes", "latent_vertices")

#: Largest ``.vcmm`` file read (the whole file is read into memory).
MAX_BUNDLE_BYTES = 4 << 30
#: Largest ``meta`` JSON section (parsed JSON takes several times its text in memory).
MAX_META_BYTES = 16 << 20

#: Sections every autoencoder bundle has; the others are optional.
REQUIRED = ("meta", "decoder", "template", "cells")


def pack_sections(sections: Mapping[str, bytes], flags: int = 0, version: int = 1) -> bytes:
    """Serialise named sections into the container layout (order preserved), as container
    format ``version`` (1 unless the kind needs a newer reader)."""
    if not 1 <= version <= FORMAT_VERSION:
        raise ValueError(f"container version {version} is not one this writer knows")
    names = list(sections)
    table_end = _HEAD.size + _ENTRY.size * len(names)
    offset = -(-table_end // _ALIGN) * _ALIGN
    entries, chunks = [], []
    for name in names:
        raw = name.encode("ascii")
        if not raw or len(raw) > 24:
            raise ValueError(f"section name {name!r} must be 1..24 ASCII bytes")
        data = bytes(sections[name])
        entries.append(_ENTRY.pack(raw, offset, len(data), hashlib.sha256(data).digest()))
        pad = -len(data) % _ALIGN
        chunks.append(data + b"\0" * pad)
        offset += len(data) + pad
    table = b"".join(entries)
    head = struct.pack("<4sHHI", MAGIC, version, flags, len(names))
    crc = zlib.crc32(head + table)
    out = head + struct.pack("<I", crc) + table
    out += b"\0" * (-len(out) % _ALIGN)
    return out + b"".join(chunks)


def unpack_sections(data: bytes, path: str | os.PathLike[str] | None = None,
                    required: Sequence[str] = REQUIRED) -> tuple[int, int, dict[str, bytes]]:
    """Parse and verify a container: ``(version, flags, {name: bytes})``.

    Raises:
        StreamError: bad magic, a format version newer than this reader, a damaged header or
            section (checksum), a truncated file.
    """
    where = "<bytes>" if path is None else path
    if len(data) < _HEAD.size:
        raise StreamError("not a vcm model bundle (file too short)", where)
    magic, version, flags, n, crc = _HEAD.unpack_from(data, 0)
    if magic != MAGIC:
        raise StreamError(f"not a vcm model bundle (magic {magic!r}, expected {MAGIC!r})", where)
    if version > FORMAT_VERSION:
        raise StreamError(f"model bundle format version {version} is newer than this vcm "
                          f"supports ({FORMAT_VERSION}); upgrade vcm", where)
    if version < 1:
        raise StreamError(f"invalid model bundle format version {version}", where)
    table_end = _HEAD.size + _ENTRY.size * n
    if len(data) < table_end:
        raise StreamError("model bundle is truncated (section table)", where)
    if zlib.crc32(data[:12] + data[_HEAD.size:table_end]) != crc:
        raise StreamError("model bundle header is damaged (CRC mismatch)", where)
    if flags & ~KNOWN_FLAGS:
        raise StreamError(f"model bundle has unknown flags 0x{flags:04x}", where)
    sections: dict[str, bytes] = {}
    for i in range(n):
        raw, off, length, digest = _ENTRY.unpack_from(data, _HEAD.size + i * _ENTRY.size)
        name = raw.rstrip(b"\0").decode("ascii", "replace")
        if off + length > len(data):
            raise StreamError(f"model bundle is truncated (section {name!r})", where)
        body = data[off:off + length]
        if hashlib.sha256(body).digest() != digest:
            raise StreamError(f"model bundle section {name!r} is damaged (SHA-256 mismatch)",
                              where)
        if name in sections:
            raise StreamError(f"model bundle has a duplicate section {name!r}", where)
        sections[name] = body
    missing = [s for s in required if s not in sections]
    if missing:
        raise StreamError(f"model bundle lacks section(s) {', '.join(missing)}", where)
    return version, flags, sections


def inflate(blob: bytes, what: str, where: str) -> bytes:
    """A compact bundle's zlib section, inflated to at most ``MAX_INFLATE_RATIO`` times its size."""
    cap = min(MAX_BUNDLE_BYTES, MAX_INFLATE_RATIO * max(len(blob), 1))
    try:
        d = zlib.decompressobj()
        out = d.decompress(blob, cap)
    except zlib.error as e:
        raise StreamError(f"compact model bundle section {what!r} is corrupt ({e})", where) from None
    if d.unconsumed_tail or not d.eof:
        raise StreamError(f"compact model bundle section {what!r} inflates past the cap or is "
                          "truncated", where)
    return out


def read_bundle_file(path: str | os.PathLike[str]) -> bytes:
    """A ``.vcmm`` file's bytes, refusing files over :data:`MAX_BUNDLE_BYTES` (``InputError``)."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > MAX_BUNDLE_BYTES:
                raise InputError(f"model bundle of {size} bytes exceeds the "
                                 f"{MAX_BUNDLE_BYTES}-byte cap", path)
            # read(n) would reserve n bytes up front: read what the file holds.
            data = f.read()
            if len(data) > MAX_BUNDLE_BYTES:
                raise InputError("model bundle grew past the "
                                 f"{MAX_BUNDLE_BYTES}-byte cap while being read", path)
    except OSError as exc:
        raise InputError(f"cannot read model bundle ({exc.strerror})", path) from exc
    return data
