"""Issue 9, streams and outputs: decoding caps checked before allocation (item 3) and nothing
a user has overwritten or deleted (item 7). Each test crafts its hostile input itself."""

from __future__ import annotations

import os
import resource
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_user_error, run

from vcm.codec import CodecParams, compress, open_stream
from vcm.codec.stream import _HEAD_FIXED, MAX_CHUNK_VALUES
from vcm.errors import StreamError
from vcm.formats import CellKind, Topology, write_sequence
from vcm.formats.sequence import MeshSequence


def _grid(nx: int = 6, ny: int = 5) -> Topology:
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    return Topology(nx * ny, CellKind.QUAD, np.stack([a, b, c, d], -1).reshape(-1, 4))


@pytest.fixture()
def cache(tmp_path: Path) -> Path:
    t = _grid()
    u = np.linspace(0, 1, t.n_vertices)
    x = np.stack([np.stack([u, np.sin(3 * u + 0.2 * k), u * u], -1) for k in range(36)]).astype(np.float32)
    p = tmp_path / "cloth.npz"
    write_sequence(MeshSequence.from_arrays(x, t), p)
    return p


def _rewrite_header(data: bytes, **fields) -> bytes:
    """Change header fields and fix the header CRC, as a careful attacker would."""
    names = ["magic", "version", "flags", "hsize", "topo", "model", "n_frames", "n_vertices", "L", "C",
             "chunk_frames", "n_chunks", "temporal", "coder", "reserved", "max_error", "frame_rate"]
    values = dict(zip(names, _HEAD_FIXED.unpack_from(data, 0), strict=True))
    values.update(fields)
    head = _HEAD_FIXED.pack(*[values[n] for n in names])
    hsize = values["hsize"]
    body = head + data[_HEAD_FIXED.size : hsize - 4]
    return body + struct.pack("<I", zlib.crc32(body)) + data[hsize:]


def test_header_declaring_huge_chunks_is_refused_before_allocating(cache: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.vcm"
    compress(np.load(cache)["positions"], None, out, CodecParams(max_error=1e-3),
             topology=_grid())
    data = out.read_bytes()
    for fields in ({"chunk_frames": 1 << 16, "n_vertices": 1 << 24}, {"n_vertices": MAX_CHUNK_VALUES},
                   {"chunk_frames": MAX_CHUNK_VALUES // (3 * 30) + 1}):
        bad = _rewrite_header(data, **fields)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with pytest.raises(StreamError):
            open_stream(bad).read()
        grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        assert grown_mb < 200


def test_topology_section_cannot_declare_a_huge_mesh(cache: Path, tmp_path: Path) -> None:
    from vcm.codec.topology_section import MAX_INDICES, decode_topology

    payload = struct.pack("<BIII", 1, 30, MAX_INDICES, MAX_INDICES + 3) + bytes([4]) + struct.pack("<i", 0)
    with pytest.raises(StreamError, match="disagrees"):
        decode_topology(payload, 30, bytes(32), "x.vcm")


def test_output_that_is_an_input_is_refused(cache: Path, tmp_path: Path) -> None:
    before = cache.read_bytes()
    assert_user_error(["compress", cache, "-o", cache], "also an input")
    link = tmp_path / "link.npz"
    os.symlink(cache, link)
    assert_user_error(["compress", cache, "-o", link], "also an input")
    assert cache.read_bytes() == before


def test_decompress_never_deletes_what_it_did_not_write(cache: Path, tmp_path: Path) -> None:
    frames = tmp_path / "frames"
    code, _, err = run("convert", cache, "-o", frames)
    assert code == 0, err
    originals = {n: (frames / n).read_bytes() for n in os.listdir(frames)}
    assert len(originals) == 36
    code, _, err = run("compress", cache, "-o", tmp_path / "s.vcm")
    assert code == 0, err
    assert_user_error(["decompress", tmp_path / "s.vcm", "-o", frames, "--frames", "0:5"], "not empty",
                      "--force")
    assert {n: (frames / n).read_bytes() for n in os.listdir(frames)} == originals
    code, _, err = run("decompress", tmp_path / "s.vcm", "-o", frames, "--frames", "0:5", "--force")
    assert code == 0, err
    names = sorted(os.listdir(frames))
    assert len(names) == 36  # five rewritten, none deleted
    assert all((frames / n).read_bytes() == originals[n] for n in names[5:])


def test_errors_name_the_users_path_and_stale_parts_are_cleaned(cache: Path, tmp_path: Path) -> None:
    target = tmp_path / "out.vcm"
    target.mkdir()
    line = assert_user_error(["compress", cache, "-o", target], "out.vcm")
    assert ".part" not in line
    target.rmdir()
    dead = tmp_path / f".out.vcm.{2**22 + 12345}.vcm-abc.part"  # pid beyond pid_max: not running
    dead.write_bytes(b"partial")
    code, _, err = run("compress", cache, "-o", target)
    assert code == 0, err
    assert not dead.exists() and open_stream(target).header.n_frames == 36


def _fix_chunk_crc(data: bytearray, offset: int, size: int) -> None:
    head = zlib.crc32(bytes(data[offset + 4 : offset + 16]))
    struct.pack_into("<I", data, offset + 16, zlib.crc32(bytes(data[offset + 20 : offset + size]), head))


@pytest.mark.parametrize("e", [1e-3, 0.0])
def test_hostile_kernel_blocks_are_refused_in_one_line(cache: Path, tmp_path: Path, e: float) -> None:
    # Version 4: the range-coded block of a chunk cut short, or its length field pointing past
    # the chunk, or its weight byte unknown, or its axis substream lengths (the block's first 8
    # bytes) past the block or short of it, with the chunk CRC recomputed: a StreamError, no crash.
    out = tmp_path / "s.vcm"
    compress(np.load(cache)["positions"], None, out, CodecParams(max_error=e, chunk_frames=12),
             topology=_grid())
    data = out.read_bytes()
    r = open_stream(data)
    # 6: lossless v2's float-domain prediction (same layout up to the size field, docs/format.md 3.3.6)
    assert r.header.version in ((4,) if e else (4, 6)) and r.header.lossless == (e == 0)
    entry = r.chunk_index[1]
    payload = entry.offset + 20
    size_at = payload + 2 + (4 if e == 0 else 11)  # kind, mode, [step], tau/phi, w0, w1 (+sigma)
    mapped = e == 0 and data[payload + 5] & 2  # lossless v2's axis mappings (format.md 3.3.6)
    size_at += 9 if mapped else 0
    (size,) = struct.unpack_from("<I", data, size_at)
    end = entry.offset + entry.size  # a mapped block ends with its exception list and remainder bits
    assert size_at + 4 + size == end or (mapped and size_at + 4 + size < end)
    lx, ly = struct.unpack_from("<II", data, size_at + 4)
    for change in ("short", "long", "weight", "bytes", "x-long", "y-long", "x-short", "both-huge"):
        bad = bytearray(data)
        if change == "short":
            struct.pack_into("<I", bad, size_at, size - 1)
        elif change == "long":
            struct.pack_into("<I", bad, size_at, size + 1000)
        elif change == "weight":
            bad[size_at - 2] = 7
        elif change != "bytes":
            new = {"x-long": (size, ly), "y-long": (lx, size), "x-short": (lx - 1, ly),
                   "both-huge": (0xFFFFFFFF, 0xFFFFFFFF)}[change]
            struct.pack_into("<II", bad, size_at + 4, *new)
        else:
            for i in range(size_at + 4, entry.offset + entry.size, 3):
                bad[i] ^= 0x5A
        _fix_chunk_crc(bad, entry.offset, entry.size)
        with pytest.raises(StreamError) as exc:
            open_stream(bytes(bad)).read()
        assert "\n" not in str(exc.value)
    # max_error 0 without the LOSSLESS flag (a version-2-style header) is refused.
    if e == 0:
        with pytest.raises(StreamError, match="error bound"):
            open_stream(_rewrite_header(data, flags=r.header.flags & ~(1 << 4)))


# ------------------------------------------------------------------ version 5: reference chunks
def _refstream(cuts, chunk_frames=None, max_error=1e-3) -> bytes:
    from helpers import grid_topology, wave_sequence
    from test_codec_references import handmade

    return handmade(wave_sequence(32, 12, 8), grid_topology(12, 8), cuts, max_error, chunk_frames)


def _patch_payload(data: bytes, i: int, at: int, new: bytes) -> bytes:
    """Overwrite bytes of chunk ``i``'s payload and fix its CRC (a careful attacker)."""
    r = open_stream(data)
    e = r.chunk_index[i]
    rec = bytearray(data[e.offset : e.offset + e.size])
    rec[20 + at : 20 + at + len(new)] = new
    rec[16:20] = struct.pack("<I", zlib.crc32(bytes(rec[20:]), zlib.crc32(bytes(rec[4:16]))))
    return data[: e.offset] + bytes(rec) + data[e.offset + e.size :]


def _hostile_refs() -> dict[str, bytes]:
    from vcm.codec.chunk import REF_HELD, REF_LAG, Reference

    held, lag8 = Reference(REF_HELD), Reference(REF_LAG, 8)
    good = _refstream([(0, 8, None), (8, 16, lag8), (16, 24, lag8)], chunk_frames=32)
    return {
        # the first chunk has no earlier frame to reference
        "chunk 0 references": _refstream([(0, 8, held), (8, 16, None)]),
        # a lag under the chunk's length reads its own (or later) frames: a cycle
        "references frames at or after": _patch_payload(good, 1, 2, struct.pack("<H", 4)),
        # frame 16 - 16 = 0 is in the previous key group (chunk 1 is a key chunk)
        "before its key chunk": _refstream([(0, 8, None), (8, 16, None), (16, 24, Reference(REF_LAG, 16))],
                                           chunk_frames=32),
        # the largest lag the field holds: far before the stream starts
        "before its key chunk ": _patch_payload(good, 2, 2, struct.pack("<H", 65535)),
        # a group longer than chunk_frames (the decoder's memory cap)
        "spans more than": _refstream([(0, 8, None), (8, 16, held), (16, 24, held)], chunk_frames=8),
        "unknown reference kind": _patch_payload(good, 1, 1, b"\x07"),
    }


@pytest.mark.parametrize("case", list(_hostile_refs()))
def test_hostile_references_are_refused_before_decoding(case: str) -> None:
    data = _hostile_refs()[case]
    s = open_stream(data)
    with pytest.raises(StreamError, match=case.strip()):
        s.read()
    assert s.chunks_read == []  # refused from the references alone, before any chunk was decoded


def test_reference_bit_in_a_version_4_stream_is_refused() -> None:
    from vcm.codec.chunk import REF_LAG, Reference

    data = _rewrite_header(_refstream([(0, 8, None), (8, 16, Reference(REF_LAG, 8))]), version=4)
    with pytest.raises(StreamError, match="unknown coding"):
        open_stream(data).read()


def test_hostile_references_one_line_in_the_cli(tmp_path: Path) -> None:
    for k, (case, data) in enumerate(_hostile_refs().items()):
        p = tmp_path / f"h{k}.vcm"
        p.write_bytes(data)
        assert_user_error(["decompress", p, "-o", tmp_path / f"out{k}"], case.strip(), str(p))
        assert not (tmp_path / f"out{k}").exists() or not any((tmp_path / f"out{k}").iterdir())
