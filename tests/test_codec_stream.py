"""Latent codec and .vcm container: round trips, targets, temporal modes, range reads,
header accessors and robustness against truncation and bit flips."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from helpers import compress_with, wave_sequence

from vcm.codec import open_stream
from vcm.codec.memo import BoundedMemo
from vcm.codec.pca import PCAModel
from vcm.codec.step_search import DEFAULT_ERROR_MARGIN
from vcm.codec.stream import MAGIC
from vcm.errors import InputError, StreamError, TopologyMismatchError

TOPO = bytes(range(32))


@pytest.fixture(scope="module")
def seq() -> np.ndarray:
    return wave_sequence()


@pytest.fixture(scope="module")
def pca(seq) -> PCAModel:
    return PCAModel.fit(seq[:64], 12)


def _compress(seq, pca, path, **kw):
    kw.setdefault("chunk_frames", 32)
    return compress_with(
        seq,
        pca.encode,
        pca.decode,
        path,
        topology_hash=TOPO,
        model_hash=pca.model_hash,
        n_vertices=pca.n_vertices,
        latent_shape=pca.latent_shape,
        keep_reconstruction=True,
        **kw,
    )


def _mean_err(a, b) -> float:
    return float(np.linalg.norm(a.astype(np.float64) - b, axis=-1).mean())


def test_round_trip_at_step(seq, pca, tmp_path):
    p = tmp_path / "a.vcm"
    rep = _compress(seq, pca, p, step=1e-3)
    out = open_stream(p).read(pca.decode)
    assert out.shape == seq.shape and out.dtype == np.float32
    np.testing.assert_array_equal(out, rep.positions)
    # Quantisation of orthonormal-ish coefficients: error close to the unquantised floor.
    floor = _mean_err(pca.decode(pca.encode(seq)), seq)
    assert _mean_err(out, seq) < floor + 1e-3
    assert rep.frames == len(seq) and rep.bytes == p.stat().st_size
    assert rep.bpvf == pytest.approx(8 * rep.bytes / seq[..., 0].size)
    assert rep.mean_error == pytest.approx(_mean_err(out, seq), rel=1e-6)


@pytest.mark.parametrize("target", [3e-3, 1e-2])
def test_mean_error_target(seq, pca, tmp_path, target):
    _compress(seq, pca, tmp_path / "a.vcm", mean_error=target)
    out = open_stream(tmp_path / "a.vcm").read(pca.decode)
    err = _mean_err(out, seq)
    assert 0.8 * target <= err <= 1.1 * target, (err, target)


def test_mean_error_below_model_floor_refused(seq, pca, tmp_path):
    floor = _mean_err(pca.decode(pca.encode(seq)), seq)
    with pytest.raises(InputError, match="below the model"):
        _compress(seq, pca, tmp_path / "a.vcm", mean_error=floor / 10)
    assert not (tmp_path / "a.vcm").exists()  # atomic: nothing left behind


@pytest.mark.parametrize("target", [0.1, 0.3])
def test_rate_target(seq, pca, tmp_path, target):
    rep = _compress(seq, pca, tmp_path / "a.vcm", rate=target)
    # The search counts chunk payloads on a sample; the file adds header and index.
    assert 0.75 * target <= rep.bpvf <= 1.2 * target, (rep.bpvf, target)


@pytest.mark.parametrize("temporal", ["off", "on", "order2", "auto"])
def test_temporal_closed_loop(seq, pca, tmp_path, temporal):
    p = tmp_path / "a.vcm"
    rep = _compress(seq, pca, p, step=2e-3, temporal=temporal)
    r = open_stream(p)
    lat = np.concatenate([z for _, z in r.latents()])
    # Decoder latents are bit-identical to the encoder's decoded latents.
    assert lat.tobytes() == rep.latents.tobytes()
    np.testing.assert_array_equal(r.read(pca.decode), rep.positions)
    used = r.info()["chunk_coding"]
    if temporal == "off":
        assert used == {"latents(intra)": 3}
    elif temporal == "on":
        assert used == {"latents(delta)": 3}


def test_temporal_auto_not_worse(seq, pca, tmp_path):
    sizes = {
        t: _compress(seq, pca, tmp_path / f"{t}.vcm", step=2e-3, temporal=t).bytes
        for t in ("off", "on", "auto")
    }
    assert sizes["auto"] <= min(sizes["off"], sizes["on"])
    assert sizes["on"] < sizes["off"]  # smooth motion: prediction pays


def test_chunk_iterable_equals_array(seq, pca, tmp_path):
    a = _compress(seq, pca, tmp_path / "a.vcm", step=1e-3, chunk_frames=20)
    blocks = [(0, seq[:7]), (7, seq[7:50]), (50, seq[50:])]
    b = _compress(iter(blocks), pca, tmp_path / "b.vcm", step=1e-3, chunk_frames=20)
    assert (tmp_path / "a.vcm").read_bytes() == (tmp_path / "b.vcm").read_bytes()
    assert a.frames == b.frames == len(seq)
    # Targets on an iterable: the sample is the first chunks, buffered, not lost.
    c = _compress(iter(blocks), pca, tmp_path / "c.vcm", mean_error=5e-3, chunk_frames=20)
    assert open_stream(tmp_path / "c.vcm").header.n_frames == len(seq) == c.frames


def test_frame_range_reads_only_needed_chunks(seq, pca, tmp_path):
    p = tmp_path / "a.vcm"
    _compress(seq, pca, p, step=1e-3, chunk_frames=16, max_error=2e-3)
    full = open_stream(p).read(pca.decode)
    for start, stop in [(0, 5), (10, 40), (16, 32), (47, 96), (95, 96), (30, 30)]:
        r = open_stream(p)
        got = r.read(pca.decode, start, stop)
        np.testing.assert_array_equal(got, full[start:stop])
        expect = sorted({f // 16 for f in range(start, stop)})
        assert r.chunks_read == expect
    blocks = list(open_stream(p).frames(pca.decode, 10, 40))
    assert [s for s, _ in blocks] == [10, 16, 32]
    with pytest.raises(InputError):
        list(open_stream(p).frames(pca.decode, 50, 200))


def test_header_accessors_and_info(seq, pca, tmp_path):
    p = tmp_path / "a.vcm"
    _compress(seq, pca, p, step=1e-3, embedded_model=b"decoder-bytes" * 10, frame_rate=30.0)
    r = open_stream(p)
    h = r.header
    assert h.topology_hash == TOPO and h.model_hash == pca.model_hash
    assert (h.n_frames, h.n_vertices, h.latent_shape) == (len(seq), seq.shape[1], (1, 12))
    assert h.version == 4 and h.frame_rate == 30.0 and h.n_chunks == 3
    assert np.all(h.step == np.float32(1e-3))
    assert r.embedded_model == b"decoder-bytes" * 10
    info = r.info()
    assert info["topology_hash"] == TOPO.hex() and info["embedded_model_bytes"] == 130
    assert "embedded-model" in info["flags"]
    r.check(topology_hash=TOPO, model_hash=pca.model_hash)
    with pytest.raises(TopologyMismatchError):
        r.check(topology_hash=bytes(32))
    with pytest.raises(TopologyMismatchError):
        r.check(model_hash=bytes(32))
    other = PCAModel.fit(seq[:, :100], 4)  # decoder for another mesh
    with pytest.raises(TopologyMismatchError):
        open_stream(p).read(lambda z: other.decode(z[..., :4]))


def test_more_channels_than_chunk_frames(seq, tmp_path):
    big = PCAModel.fit(seq[:64], 40)
    p = tmp_path / "a.vcm"
    rep = compress_with(
        seq[:10],
        big.encode,
        big.decode,
        p,
        topology_hash=TOPO,
        model_hash=big.model_hash,
        n_vertices=big.n_vertices,
        latent_shape=big.latent_shape,
        step=1e-3,
        chunk_frames=3,
        keep_reconstruction=True,
    )
    r = open_stream(p)
    assert r.header.latent_shape == (1, 40) and r.header.n_chunks == 4
    np.testing.assert_array_equal(r.read(big.decode), rep.positions)


def _patch_header(data: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    hsize = struct.unpack_from("<I", b, 12)[0]
    struct.pack_into("<I", b, hsize - 4, zlib.crc32(bytes(b[: hsize - 4])))
    return bytes(b)


def test_unknown_version_and_flags_refused(seq, pca, tmp_path):
    p = tmp_path / "a.vcm"
    _compress(seq, pca, p, step=1e-3)
    data = p.read_bytes()
    bad = tmp_path / "v.vcm"
    bad.write_bytes(_patch_header(data, 8, "<H", 99))
    with pytest.raises(StreamError, match="version 99") as e:
        open_stream(bad)
    assert "v.vcm" in str(e.value)
    bad.write_bytes(_patch_header(data, 10, "<H", 0x8000))
    with pytest.raises(StreamError, match="unknown flags") as e:
        open_stream(bad)
    assert "v.vcm" in str(e.value)
    bad.write_bytes(b"PK\x03\x04" + data[4:])
    with pytest.raises(StreamError, match="not a vcm stream"):
        open_stream(bad)
    assert data[:8] == MAGIC


@pytest.fixture(scope="module")
def small_stream(tmp_path_factory):
    seq = wave_sequence(n_frames=24, nx=8, ny=6)
    pca = PCAModel.fit(seq, 6)
    p = tmp_path_factory.mktemp("s") / "s.vcm"
    compress_with(
        seq,
        pca.encode,
        pca.decode,
        p,
        topology_hash=TOPO,
        model_hash=pca.model_hash,
        n_vertices=seq.shape[1],
        latent_shape=pca.latent_shape,
        step=1e-3,
        max_error=1e-3,
        chunk_frames=8,
        embedded_model=b"m" * 40,
    )
    data = p.read_bytes()
    return data, pca, open_stream(data).read(pca.decode)


def _decode_or_error(data: bytes, pca) -> np.ndarray | None:
    try:
        return open_stream(data).read(pca.decode)
    except StreamError:
        return None


def test_truncation_always_clean(small_stream):
    data, pca, ref = small_stream
    for n in list(range(0, 200)) + list(range(200, len(data), 7)):
        assert _decode_or_error(data[:n], pca) is None, n
    np.testing.assert_array_equal(_decode_or_error(data, pca), ref)


def test_bit_flips_clean_or_exact(small_stream):
    data, pca, ref = small_stream
    rng = np.random.default_rng(1)
    for _ in range(400):
        b = bytearray(data)
        for pos in rng.integers(0, len(b), rng.integers(1, 4)):
            b[pos] ^= 1 << int(rng.integers(0, 8))
        out = _decode_or_error(bytes(b), pca)
        assert out is None or np.array_equal(out, ref)  # never silent garbage


def test_garbage_and_padding(small_stream, tmp_path):
    data, pca, _ = small_stream
    rng = np.random.default_rng(2)
    for n in (0, 10, 100, 5000):
        assert _decode_or_error(rng.integers(0, 256, n, dtype=np.uint8).tobytes(), pca) is None
    assert _decode_or_error(data + b"\0", pca) is None
    assert _decode_or_error(MAGIC + data[8:40], pca) is None
    with pytest.raises(StreamError, match="cannot open"):
        open_stream(tmp_path / "missing.vcm")


def test_default_target_adds_five_percent_to_model_error(seq, pca, tmp_path):
    """No step/target: the step is chosen so quantisation adds ~5 % to the model's error."""
    report = _compress(seq, pca, tmp_path / "a.vcm")
    floor = float(np.linalg.norm(pca.decode(pca.encode(seq)) - seq, axis=-1).mean())
    assert floor < report.mean_error <= DEFAULT_ERROR_MARGIN * floor * 1.03  # bisection tolerance


def test_bad_parameters(seq, pca, tmp_path):
    with pytest.raises(InputError):
        _compress(seq, pca, tmp_path / "a.vcm", step=1e-3, rate=1.0)
    with pytest.raises(InputError):
        _compress(seq, pca, tmp_path / "a.vcm", step=-1.0)
    with pytest.raises(InputError):
        _compress(seq, pca, tmp_path / "a.vcm", step=1e-3, temporal="maybe")
    bad = seq.copy()
    bad[40, 3, 1] = np.nan
    with pytest.raises(InputError, match="frame 40"):
        _compress(bad, pca, tmp_path / "a.vcm", step=1e-3)
    with pytest.raises(TopologyMismatchError):
        compress_with(
            seq,
            pca.encode,
            pca.decode,
            tmp_path / "a.vcm",
            topology_hash=TOPO,
            model_hash=pca.model_hash,
            n_vertices=seq.shape[1] + 1,
            latent_shape=pca.latent_shape,
            step=1e-3,
        )
    assert not (tmp_path / "a.vcm").exists()


def test_split_segments_follow_the_first_segments_spatial_coding(monkeypatch):
    """Where ``references="auto"`` cuts groups into 16-frame key chunks, each group's first
    segment picks grid-first or closed-loop itself and the later ones take its choice (no trial
    window coded both ways per short chunk): the same bytes at 1 and 2 threads, within E."""
    import io

    from helpers import grid_topology

    from vcm.codec import CodecParams, compress, encoder

    monkeypatch.setattr(encoder, "SPLIT_MARGIN", -1.0)  # accept the cut whatever the trial finds
    calls: list[tuple[int, str]] = []
    real = encoder.code_chunk

    def spy(block, *a, spatial_coding="auto", **k):
        calls.append((len(block), spatial_coding))
        return real(block, *a, spatial_coding=spatial_coding, **k)

    monkeypatch.setattr(encoder, "code_chunk", spy)
    topo = grid_topology(24, 16)
    x = wave_sequence(100, 24, 16)
    diag = float(np.linalg.norm(x.reshape(-1, 3).max(0) - x.reshape(-1, 3).min(0)))
    streams = []
    for threads in (1, 2):
        b = io.BytesIO()
        compress(x, None, b, CodecParams(max_error=0.02 * diag, threads=threads), topology=topo)
        streams.append(b.getvalue())
    assert streams[0] == streams[1]
    s = open_stream(streams[0])
    assert s.header.n_chunks == 7  # 64 + 36 frames in 16-frame segments: 4 + 3
    assert np.abs(s.read().astype(np.float64) - x).max() <= 0.02 * diag
    one_thread = calls[: len(calls) // 2]
    # The trial: first segment "auto", then its second segment and the 32-frame comparison
    # follow; group 0's last two and group 1's last two segments follow their first.
    assert [c for n, c in one_thread].count("auto") == 2
    assert all(c in ("grid-first", "closed-loop") for n, c in one_thread if c != "auto")
    assert len(one_thread) == 3 + 2 + 3


def test_topology_sections_are_memoised_per_mesh_both_ways(monkeypatch):
    """A mesh coded before skips its topology section's encoding (the same bytes), a section
    decoded before skips its decoding (the same mesh, in arrays of the caller's own); another
    mesh, or a damaged section, is coded or refused as always."""
    import io

    from helpers import grid_topology

    from vcm.codec import CodecParams, compress, encoder, reader

    calls = {"enc": 0, "dec": 0}
    real_enc, real_dec = encoder.encode_topology, reader.decode_topology

    def enc(t):
        calls["enc"] += 1
        return real_enc(t)

    def dec(*a):
        calls["dec"] += 1
        return real_dec(*a)

    monkeypatch.setattr(encoder, "encode_topology", enc)
    monkeypatch.setattr(reader, "decode_topology", dec)
    monkeypatch.setattr(encoder, "_TOPOLOGY_MEMO", BoundedMemo(8, 1 << 24, 1 << 22, len))
    monkeypatch.setattr(reader, "_TOPOLOGY_MEMO", BoundedMemo(8, 1 << 28, 1 << 28, lambda t: t.cells.nbytes))
    x = wave_sequence(6, 9, 7)
    streams = []
    for topo in (grid_topology(9, 7), grid_topology(9, 7), grid_topology(7, 9)):
        b = io.BytesIO()
        compress(x, None, b, CodecParams(max_error=1e-3, threads=1), topology=topo)
        streams.append(b.getvalue())
    assert streams[0] == streams[1] and calls["enc"] == 2  # the second of the same mesh: memoised
    meshes = [open_stream(s).topology() for s in (streams[0], streams[1], streams[2])]
    assert calls["dec"] == 2 and meshes[0].hash() == meshes[1].hash() != meshes[2].hash()
    meshes[0].cells[0, 0] = 5  # the caller's own copy
    assert open_stream(streams[0]).topology().hash() == meshes[1].hash()
    s = open_stream(streams[0])
    bad = bytearray(s.topology_section)
    bad[len(bad) // 2] ^= 0x10
    s.topology_section = bytes(bad)
    with pytest.raises(StreamError):
        s.topology()
