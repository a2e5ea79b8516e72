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


# --------------------------------------- versions 6 and 7: lossless v2, warp chunks, method 5
def _fuzz_streams():
    """benchmarks/fuzz_streams.py as a module: its seeds, field parsers and stream rebuilder."""
    import importlib.util
    import sys

    if "fuzz_streams" in sys.modules:
        return sys.modules["fuzz_streams"]
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_streams.py"
    spec = importlib.util.spec_from_file_location("fuzz_streams", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def fz():
    return _fuzz_streams()


@pytest.fixture(scope="module")
def seeds(fz) -> dict[str, bytes]:
    return {name: data for name, (data, _) in fz.seeds().items()}


def _payloads(data: bytes) -> list[bytes]:
    r = open_stream(data)
    return [data[e.offset + 20 : e.offset + e.size] for e in r.chunk_index]


def _edit_warp(fz, data: bytes, edit) -> bytes:
    """``data`` with its warp chunk (chunk 1) split into fields, changed by ``edit`` and joined
    (chunk CRC, index and trailer valid)."""
    r = open_stream(data)
    payloads = _payloads(data)
    w = fz.WarpFields(payloads[1], r.header.n_vertices, r.chunk_index[1].n_frames)
    edit(w)
    payloads[1] = w.join()
    return fz.rebuild(data, payloads)


def _edit_lossless(fz, data: bytes, edit, chunk: int = 0) -> bytes:
    r = open_stream(data)
    payloads = _payloads(data)
    f = fz.LosslessFields(payloads[chunk], r.chunk_index[chunk].n_frames * r.header.n_vertices * 3)
    edit(f)
    payloads[chunk] = f.join()
    return fz.rebuild(data, payloads)


def _refused_everywhere(tmp_path: Path, data: bytes, *needles: str) -> None:
    """The stream is refused by the reader and by ``vcm decompress`` with one line naming the
    file (exit 2): no ``out.npz`` afterwards, nothing left beside it, and an existing output
    given with ``--force`` keeps its bytes; ``vcm info`` exits 0 or with one line."""
    with pytest.raises(StreamError) as exc:
        open_stream(data).read()
    assert "\n" not in str(exc.value)
    for needle in needles:
        assert needle in str(exc.value), (needle, str(exc.value))
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    for f in work.iterdir():
        f.unlink()
    bad, out = work / "bad.vcm", work / "out.npz"
    bad.write_bytes(data)
    assert_user_error(["decompress", bad, "-o", out], str(bad), *needles)
    assert sorted(os.listdir(work)) == ["bad.vcm"]
    out.write_bytes(b"the user's file")
    assert_user_error(["decompress", bad, "-o", out, "--force"], str(bad), *needles)
    assert out.read_bytes() == b"the user's file" and sorted(os.listdir(work)) == ["bad.vcm", "out.npz"]
    code, _, err = run("info", bad)
    assert code == 0 or (code == 2 and len(err.strip().splitlines()) == 1), err


def test_the_fuzz_seeds_hold_every_new_kind(seeds) -> None:
    # what benchmarks/fuzz_streams.py mutates: every lossless v2 kind, warp chunks of both first
    # modes, topology methods 3, 4 and 5 (a test that the seeds still are what the fuzz claims)
    from vcm.codec import lossless

    def fields(data):
        r = open_stream(data)
        return [(data[e.offset + 20], data[e.offset + 25], data[e.offset + 26 : e.offset + 35]) for e in
                r.chunk_index]

    versions = {name: open_stream(d).header.version for name, d in seeds.items()}
    assert {versions[n] for n in ("v6-fixed", "v6-digits", "v6-binary", "v6-float")} == {6}
    assert versions["v7-warp-grid"] == versions["v7-warp-loop"] == 7
    kinds = {name: {m[0] for _, sigma, maps in fields(seeds[name]) if sigma & lossless.MAPPED
                    for m in struct.iter_unpack("<BBb", maps)} for name in seeds if name.startswith("v6")}
    assert {lossless.MAP_FIXED} <= kinds["v6-fixed"] and {lossless.MAP_DIGITS} <= kinds["v6-digits"]
    assert lossless.MAP_BINARY in kinds["v6-binary"]
    assert any(sigma & lossless.FLOAT_TEMPORAL for _, sigma, _ in fields(seeds["v6-float"]))
    r = open_stream(seeds["v6-fixed"])
    f = _fuzz_streams().LosslessFields(_payloads(seeds["v6-fixed"])[0], r.chunk_index[0].n_frames * 360)
    assert len(f.pos_list) > 0  # an exception list
    codings = {c for n in ("v7-warp-grid", "v7-warp-loop")
               for c in open_stream(seeds[n]).info()["chunk_coding"]}
    assert {"warp+kernel-grid", "warp+kernel-loop"} <= codings
    methods = {open_stream(d).topology_section[1] for n, d in seeds.items() if n[:2] in ("v6", "v7")}
    assert methods == {3, 4, 5}


def test_warp_label_runs_past_the_vertices_are_refused(fz, seeds, tmp_path: Path) -> None:
    def past(w):
        w.lengths = w.lengths.copy()
        w.lengths[-1] += 1  # the runs sum to V + 1

    def short(w):
        w.lengths = w.lengths.copy()
        w.lengths[0] -= 1

    def negative(w):  # the sum kept, one run of length 0 (lengths - 1 = -1)
        w.lengths = w.lengths.copy()
        w.lengths[1] += w.lengths[0] + 1
        w.lengths[0] = -1

    data = seeds["v7-warp-grid"]
    for edit in (past, short, negative):
        _refused_everywhere(tmp_path, _edit_warp(fz, data, edit), "do not cover")

    def too_many(w):
        w.n_runs = open_stream(data).header.n_vertices + 1

    _refused_everywhere(tmp_path, _edit_warp(fz, data, too_many), "runs for")

    def label_k(w):
        w.labels = w.labels.copy()
        w.labels[0] = w.k

    _refused_everywhere(tmp_path, _edit_warp(fz, data, label_k), "label out of range")


def test_warp_segments_times_vertices_over_the_caps_is_refused() -> None:
    # K = 64 on a 65,792-vertex mesh: K·V = 4,210,688 > 2^22 (the weights' cap) is refused from
    # the warp header, before any label or weight is read; K = 63 passes that check.
    from helpers import grid_faces

    from vcm.codec import spatial, warp
    from vcm.codec.chunk import KIND_REFERENCE, REF_HELD, RES_SHIFT, code_chunk
    from vcm.codec.model import NO_MODEL_HASH
    from vcm.codec.stream import ENTROPY_CONSTRICTION_ANS, FLAG_BOUNDED, StreamHeader, StreamWriter
    from vcm.codec.topology_section import encode_topology_v2
    from vcm.formats import CellKind, Topology

    nx, ny = 257, 256
    topo = Topology(nx * ny, CellKind.TRIANGLE, grid_faces(nx, ny))
    V = topo.n_vertices
    assert 63 * V <= warp.MAX_WEIGHT_VALUES < 64 * V
    assert 2 * 63 * V <= warp.MAX_BLEND_WORK < 32 * 63 * V
    x0 = np.zeros((1, V, 3), np.float32)
    key = code_chunk(x0, None, None, np.ones(0), (), 1e-3, traversal=spatial.traversal_for(topo)).payload
    section = encode_topology_v2(topo)
    kind = KIND_REFERENCE | warp.KIND_WARP | ((4 + 1) << RES_SHIFT)

    def stream(k: int, passes: int = 2) -> bytes:
        import io

        header = StreamHeader(7, FLAG_BOUNDED, topo.hash_bytes(), NO_MODEL_HASH, 0, V, (0, 0), 2, 0, "auto",
                              ENTROPY_CONSTRICTION_ANS, 1e-3, None, np.ones(0, np.float32))
        f = io.BytesIO()
        w = StreamWriter(f, header, None, section)
        w.write_chunk(0, 1, key)
        field = struct.pack("<BBB3dddI", k, passes, 0, 0, 0, 0, 1e-3, 1e-3, 1)
        w.write_chunk(1, 1, bytes([kind, REF_HELD]) + field)
        w.finish()
        return f.getvalue()

    with pytest.raises(StreamError, match="64 segments"):
        open_stream(stream(64)).read()
    with pytest.raises(StreamError, match="truncated"):  # past the K check, out of bytes at the labels
        open_stream(stream(63)).read()
    with pytest.raises(StreamError, match="corrupt warp header"):  # P x K x V over 2^24: the blend's work
        open_stream(stream(63, 32)).read()


def test_warp_blends_that_overflow_are_refused(fz, seeds, tmp_path: Path) -> None:
    data = seeds["v7-warp-grid"]

    def move(step: float, value: int):
        def edit(w):
            w.floats[4] = step  # sigma_d
            s = w.s.copy()
            s[0, :, 3] = value  # every segment's x move of the first frame
            w.s = s
        return edit

    # float64 overflow (65536 · 1e300 = inf), float32 overflow of a finite blend (2^30 · 1e30),
    # and a linear part whose product overflows (sigma_A = 1e300, |q| = 2^30)
    for edit in (move(1e300, 1), move(1e30, 1 << 30), move(3.4e38, 1)):
        _refused_everywhere(tmp_path, _edit_warp(fz, data, edit), "moves vertices out of range")

    def linear(w):
        w.floats[3] = 1e300
        s = w.s.copy()
        s[0, 0, 0] = 1 << 30
        w.s = s

    _refused_everywhere(tmp_path, _edit_warp(fz, data, linear), "moves vertices out of range")
    for i, value in ((3, float("nan")), (4, float("inf")), (3, 0.0), (4, -1e-3), (0, float("-inf"))):
        def step(w, i=i, value=value):
            w.floats[i] = value
        _refused_everywhere(tmp_path, _edit_warp(fz, data, step), "non-finite centre or step")


def test_lossless_v2_exception_count_beyond_the_bytes_is_refused(fz, seeds, tmp_path: Path) -> None:
    data = seeds["v6-fixed"]
    for count in (1 << 20, 0xFFFFFFFF, 5):  # beyond the bytes left; beyond n·V·3; one more than listed
        def edit(f, count=count):
            f.x_count = count
        _refused_everywhere(tmp_path, _edit_lossless(fz, data, edit), "exception list")

    def nan(f):  # a NaN put back at a valid position
        f.bits[0] = 0x7FC00000

    _refused_everywhere(tmp_path, _edit_lossless(fz, data, nan), "non-finite")

    def outside(f):
        f.pos_list[-1] = f.total

    _refused_everywhere(tmp_path, _edit_lossless(fz, data, outside), "positions")


def test_lossless_v2_remainder_bits_of_the_wrong_length_are_refused(fz, seeds, tmp_path: Path) -> None:
    data = seeds["v6-binary"]

    def longer(f):
        f.rem.append(0)

    def shorter(f):
        f.rem.pop()

    def count_only(f):
        f.r_count = len(f.rem) - 1

    for edit in (longer, shorter):
        _refused_everywhere(tmp_path, _edit_lossless(fz, data, edit), "remainder bits (length)")
    _refused_everywhere(tmp_path, _edit_lossless(fz, data, count_only))

    def padding(f):
        f.rem[-1] |= 1

    # the seed's remainder bits end mid-byte, so its last bit is padding
    _refused_everywhere(tmp_path, _edit_lossless(fz, data, padding), "remainder bits (padding)")


def test_version_6_features_in_a_version_5_header_are_refused(seeds, tmp_path: Path) -> None:
    for name in ("v6-fixed", "v6-digits", "v6-binary", "v6-float"):
        for version in (3, 4, 5):
            _refused_everywhere(tmp_path, _rewrite_header(seeds[name], version=version), "v2")


def test_version_7_features_in_a_version_6_header_are_refused(seeds, tmp_path: Path) -> None:
    for name in ("v7-warp-grid", "v7-warp-loop"):
        for version in (5, 6):
            _refused_everywhere(tmp_path, _rewrite_header(seeds[name], version=version), "unknown coding")
    # and the warp bit without the reference bit, in a version-7 stream
    data = seeds["v7-warp-grid"]
    payloads = _payloads(data)
    payloads[1] = bytes([payloads[1][0] & ~0x10]) + payloads[1][1:]
    _refused_everywhere(tmp_path, _fuzz_streams().rebuild(data, payloads), "unknown coding")


def test_a_damaged_method_5_topology_section_is_one_line(fz, seeds, tmp_path: Path) -> None:
    import random

    data = seeds["v7-warp-loop"]
    r = open_stream(data)
    assert r.topology_section[1] == 5
    rng = random.Random(7)
    for _ in range(6):
        bad = fz.mutate(data, "topology", rng)
        _refused_everywhere(tmp_path, bad, "topology section")


def _forged_step(seeds) -> bytes:
    """The model-free seed with E = 1e300 in the header and chunk 0's step s = 1e300 (s <= 2E):
    float32(q · s) is infinite."""
    data = _rewrite_header(seeds["no-model"], max_error=1e300)
    payloads = _payloads(data)
    p = bytearray(payloads[0])
    struct.pack_into("<d", p, 2, 1e300)  # kind, mode, then the f64 step
    payloads[0] = bytes(p)
    return _fuzz_streams().rebuild(data, payloads)


def test_chunks_decoding_to_non_finite_positions_are_refused(fz, seeds, tmp_path: Path) -> None:
    # A forged bound and step (lossy), and NaN / infinity bit patterns in lossless blocks (a
    # version-4 block, a mapped bit-pattern axis, a binary axis' k = 0 remainder): no encoder
    # writes one (its input is finite); the reader refused none of them before.
    from vcm.codec import kernels, lossless, spatial
    from vcm.codec import residual as res

    _refused_everywhere(tmp_path, _forged_step(seeds), "not finite")
    data = seeds["v6-binary"]
    r = open_stream(data)
    n, V = r.chunk_index[0].n_frames, r.header.n_vertices
    trav = spatial.traversal_for(r.topology())
    nan_u = 0x7FC00000  # the ordered integer of +NaN's bit pattern (positive: the bits themselves)
    y = np.zeros((n, V, 3), np.int64)
    y[0, 3, 0] = nan_u
    grid = kernels.encode_grid(y, trav.tables, 0, 0, split=True)
    zero = kernels.encode_grid(np.zeros((n, V, 3), np.int64), trav.tables, 0, 0, split=True)
    kind = bytes([(res.RES_LOSSLESS + 1) << 1])

    def block(sigma: int, maps, body: bytes, tail: bytes = b"") -> bytes:
        head = struct.pack("<BBBBB", res.RES_LOSSLESS, 1, 0, 0, sigma) + lossless.pack_maps(maps)
        return kind + head + struct.pack("<I", len(body)) + body + tail

    rem = bytearray(n * V * 4)  # every value of the binary axis has k = 0: 32 bits each
    rem[:4] = struct.pack(">I", 0x7F800000)  # +infinity
    cases = {
        4: block(1, [], grid),  # version 4's lossless block
        6: block(1 | lossless.MAPPED, [(0, 0, 0), (1, 6, 0), (1, 6, 0)], grid, struct.pack("<I", 0)),
        66: block(1 | lossless.MAPPED, [(1, 6, 0), (3, lossless.Q_BIAS - 23, 0), (1, 6, 0)], zero,
                  struct.pack("<II", 0, len(rem)) + bytes(rem)),
    }
    for version, payload in cases.items():
        stream = _rewrite_header(data, version=min(version, 6))
        payloads = _payloads(stream)
        payloads[0] = payload
        _refused_everywhere(tmp_path, fz.rebuild(stream, payloads), "not finite")


def test_a_short_fuzz_pass_over_the_new_seeds(fz, seeds) -> None:
    # benchmarks/fuzz_streams.py runs the long one (docs/security.md): 12 inputs per kind and
    # new seed, each refused cleanly or decoded to finite frames of the right shape
    import random

    from vcm.errors import VcmError

    rng = random.Random(2026)
    outcomes = {"accepted": 0, "refused": 0}
    for name in ("v6-fixed", "v6-digits", "v6-binary", "v6-float", "v7-warp-grid", "v7-warp-loop"):
        data = seeds[name]
        targets = fz.field_targets(data)
        assert targets
        for kind in fz.KINDS:
            for _ in range(12):
                bad = fz.mutate(data, kind, rng, targets)
                try:
                    outcomes[fz.run_one(bad, None)] += 1
                except VcmError as e:
                    assert "\n" not in str(e)
                    outcomes["refused"] += 1
    assert outcomes["refused"] > 300 and outcomes["accepted"] > 0


# ---------------------------------------------- found by this fuzzing, in other owners' files
def test_hostile_blend_weights_stay_near_the_weights_cap() -> None:
    # Found by fuzzing (a 203 KB stream: 93 s CPU, 7.0 GB RSS): the spread of sparse weights held
    # O(nonzeros x degree) entries; dense weights now take the column sums, and the reader caps
    # K x V at 2^22 and P x K x V at 2^24 (docs/format.md 3.3.7).
    import tracemalloc

    from helpers import grid_faces

    from vcm.codec import warp
    from vcm.formats import CellKind, Topology

    n = 128
    topo = Topology(n * n, CellKind.TRIANGLE, grid_faces(n, n))
    k, passes = warp.MAX_SEGMENTS, warp.MAX_PASSES  # every field within the spec's limits
    labels = (np.arange(topo.n_vertices) % k).astype(np.uint8)  # each vertex its own run
    graph = warp.graph_from_edges(topo.n_vertices, topo.edges())
    tracemalloc.start()
    try:
        warp.blend_weights(labels, k, graph, passes)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    weights = k * topo.n_vertices * 8  # the int64 [V, K] array the K x V cap bounds
    assert peak < 8 * weights, f"{peak / 2**20:.0f} MiB for {weights / 2**20:.0f} MiB of weights"


def test_a_tiny_adaptive_section_claiming_many_corners_is_refused_quickly() -> None:
    import time

    from vcm.codec.topology_section import METHOD_ADAPTIVE_AGE, decode_topology

    n_idx = 3 << 20  # 3,145,728 corners, 1,048,576 triangles, on as many vertices
    payload = bytes([0x81, METHOD_ADAPTIVE_AGE]) + struct.pack("<III", n_idx, n_idx // 3, n_idx) + bytes(16)
    t = time.process_time()
    with pytest.raises(StreamError, match="topology section"):
        decode_topology(payload, n_idx, bytes(32), "x.vcm")
    assert time.process_time() - t < 0.1
