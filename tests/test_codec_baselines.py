"""Baselines (Draco, PCA, temporal delta), the entropy coder and the benchmark runner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import DATA, grid_faces, wave_sequence

from vcm.codec import entropy
from vcm.codec.bench import AutoencoderCodec, markdown_table, plot_rd, run_bench
from vcm.codec.delta import DeltaCodec
from vcm.codec.draco import DracoCodec
from vcm.codec.pca import PCACodec, PCAModel
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology


@pytest.fixture(scope="module")
def seq() -> np.ndarray:
    return wave_sequence(n_frames=30)


def _frame_step(frames: np.ndarray, bits: int) -> np.ndarray:
    ext = (frames.max(axis=1) - frames.min(axis=1)).max(axis=-1)
    return ext / ((1 << bits) - 1)


@pytest.mark.parametrize("preserve_order", [False, True])
@pytest.mark.parametrize("bits", [8, 11, 14])
def test_draco_error_through_mapping(seq, preserve_order, bits):
    c = DracoCodec(grid_faces(), bits=bits, preserve_order=preserve_order)
    data = c.compress(seq)
    out = c.decompress(data)  # default mode: points mapped back to input order, checked equal
    assert out.shape == seq.shape and not np.isnan(out).any()
    # Draco dequantises in float32: allow a few ulps on top of half a step.
    bound = 0.5 * _frame_step(seq, bits)[:, None, None] + 4 * np.spacing(np.abs(seq).max())
    assert np.all(np.abs(out - seq) <= bound)


def test_draco_default_reorders_and_ordered_is_bigger(seq):
    d = DracoCodec(grid_faces(), bits=11)
    o = DracoCodec(grid_faces(), bits=11, preserve_order=True)
    raw = d._frames(d.compress(seq))[0]
    assert not np.array_equal(raw, o.decompress(o.compress(seq[:1]))[0])  # really reordered
    assert len(o.compress(seq)) > len(d.compress(seq))


def test_draco_point_cloud_for_tets():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (3, 200, 3)).astype(np.float32)
    tets = np.array([[0, 1, 2, 3], [4, 5, 6, 7]], np.int32)
    c = DracoCodec.for_topology(Topology(200, CellKind.TETRA, tets), bits=12)
    assert c.faces is None
    out = c.decompress(c.compress(pts))
    assert np.all(np.abs(out - pts) <= 0.5 * _frame_step(pts, 12)[:, None, None] * 1.001)


@pytest.mark.parametrize("bits", [8, 11])
@pytest.mark.parametrize("grid", ["cube", "axis"])
def test_delta_round_trip(seq, bits, grid):
    c = DeltaCodec(bits, chunk_frames=12, grid=grid)
    out = c.decompress(c.compress(seq))
    ext = seq.max(axis=(0, 1)) - seq.min(axis=(0, 1))
    step = (np.full(3, ext.max()) if grid == "cube" else ext) / ((1 << bits) - 1)
    assert np.all(np.abs(out - seq) <= 0.5 * step * (1 + 1e-4) + 1e-7)
    assert set(c.last_modes) <= {"delta", "order2"}
    with pytest.raises(StreamError):
        c.decompress(c.compress(seq)[:-3])


def test_pca_codec_round_trip(seq):
    c = PCACodec(8, step=1e-3).fit(seq[:20])
    data = c.compress(seq[20:])
    out = c.decompress(data)
    floor = np.linalg.norm(c.model.decode(c.model.encode(seq[20:])) - seq[20:], axis=-1).mean()
    assert np.linalg.norm(out - seq[20:], axis=-1).mean() < floor + 1e-3
    assert c.side_bytes == 8 * seq.shape[1] * 3 * 2 + seq.shape[1] * 3 * 4
    t = PCACodec(8, mean_error=5e-3).fit(seq[:20])
    err = np.linalg.norm(t.decompress(t.compress(seq[20:])) - seq[20:], axis=-1).mean()
    assert err <= 5e-3 * 1.1


def test_pca_model_shapes(seq):
    m = PCAModel.fit(seq, 5)
    z = m.encode(seq)
    assert z.shape == (30, 1, 5) and z.dtype == np.float32
    assert m.decode(z).shape == seq.shape
    assert m.encode(seq[:0]).shape == (0, 1, 5)


@pytest.mark.parametrize("method", entropy.ALL_METHODS)
def test_entropy_methods_round_trip(method):
    rng = np.random.default_rng(3)
    x = np.rint(rng.laplace(0, 4, (50, 3, 7))).astype(np.int64)
    ctx = np.broadcast_to(np.arange(7), x.shape)
    blob = entropy.encode_ints(x, ctx, 7, methods=(method,), segment=21)
    d = entropy.IntBlockDecoder(entropy.ByteReader(blob), x.size, 7)
    got = np.concatenate([d.next(21, ctx[t]) for t in range(50)])
    d.finish()
    np.testing.assert_array_equal(got, x.reshape(-1))


def test_entropy_edge_cases():
    for x in (
        np.zeros(0, int),
        np.full(100, 5),
        np.array([0, 1 << 20, -(1 << 20)]),
        np.random.default_rng(0).integers(-(1 << 30), 1 << 30, 3000),
    ):
        blob = entropy.encode_ints(x)
        np.testing.assert_array_equal(entropy.decode_ints(entropy.ByteReader(blob), x.size), x)
    # Laplace/Gaussian rate near the empirical entropy on Laplacian data.
    x = np.rint(np.random.default_rng(1).laplace(0, 6, 200_000)).astype(np.int64)
    _, cnt = np.unique(x, return_counts=True)
    p = cnt / cnt.sum()
    h = -(p * np.log2(p)).sum()
    bits = 8 * len(entropy.encode_ints(x, methods=(entropy.METHOD_LAPLACE,))) / x.size
    assert bits < h + 0.1


def test_bench_runner(tmp_path, seq):
    m = PCAModel.fit(seq[:20], 6)
    codecs = [
        DracoCodec(grid_faces(), bits=10),
        DeltaCodec(10),
        PCACodec(6, step=1e-3),
        AutoencoderCodec(m.encode, m.decode, m.latent_shape, m.side_bytes, "AE(PCA)", mean_error=4e-3),
    ]
    rows = run_bench(seq[20:], seq[:20], None, codecs, dataset="wave")
    assert [r.codec for r in rows] == ["Draco default", "Delta", "PCA", "AE(PCA)"]
    assert rows[2].setting.startswith("K=6")
    for r in rows:
        assert r.bpvf > 0 and r.mean_error > 0 and r.encode_fps > 0
        # Side bytes spread over 1,000 frames: exactly the stream rate plus that share.
        expect = 8.0 * (r.bytes + r.side_bytes * r.frames / 1000) / (r.frames * r.vertices)
        assert r.bpvf_amortised == pytest.approx(expect)
        assert (r.bpvf_amortised > r.bpvf) == (r.side_bytes > 0)
    assert rows[3].mean_error <= 4e-3 * 1.1
    table = markdown_table(rows)
    assert table.count("\n") == len(rows) + 2 and "AE(PCA)" in table
    plot_rd(rows, tmp_path / "rd.png")
    assert (tmp_path / "rd.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_draco_near_reference_on_samba():
    """Harness sanity check against quoted figures (samba, Draco 8 bits: 9.5 bpvf, 0.16 %)."""
    path = DATA / "samba" / "frames.tar.xz"
    if not path.exists():
        pytest.skip("shared data not available")
    from vcm.formats import read_sequence

    seq = read_sequence([path])
    v, topo = seq.read(0, 1)[0], seq.topology
    c = DracoCodec(topo.triangles(), bits=8)
    data = c.compress(v[None])
    out = c.decompress(data)
    bpvf = 8 * len(data) / len(v)
    pct = 100 * np.linalg.norm(out[0] - v, axis=-1).mean() / np.linalg.norm(np.ptp(v, axis=0))
    assert 7.5 < bpvf < 11.5 and 0.12 < pct < 0.2, (bpvf, pct)


# --------------------------------------------------------------------------- SZ3 / ZFP


def _hpc(name: str, **kw):
    from vcm.codec import hpc_baselines as hpc

    pytest.importorskip({"SZ3": "pysz", "ZFP": "zfpy"}[name])
    return (hpc.SZ3Codec if name == "SZ3" else hpc.ZFPCodec)(**kw)


@pytest.mark.parametrize("name", ["SZ3", "ZFP"])
def test_hpc_round_trip_within_bound(seq, name):
    from vcm.codec.hpc_baselines import LAYOUTS

    bound = 1e-3
    c = _hpc(name, max_error=bound)
    data = c.compress(seq)
    out = c.decompress(data)
    assert out.shape == seq.shape and out.dtype == np.float32
    err = np.abs(out.astype(np.float64) - seq).max()
    assert err <= bound and err == pytest.approx(c.last_max_error, rel=0, abs=0)
    layout, _, option = c.last_choice.partition(" ")
    assert layout in LAYOUTS
    n_options = 2 if name == "SZ3" else 1
    assert len(c.last_candidates) == 3 * n_options
    assert option in (("LORENZO_REG", "INTERP_LORENZO") if name == "SZ3" else ("",))
    # The smallest candidate is kept, and the stream is that payload plus the container.
    assert len(data) - min(c.last_candidates.values()) == 36
    assert 8 * len(data) / seq[..., 0].size < 48  # under half of raw float32 (96 bits/vertex)


@pytest.mark.parametrize("name", ["SZ3", "ZFP"])
@pytest.mark.parametrize("layout", ["[T,V,3]", "[3,T,V]", "[V,3,T]"])
def test_hpc_each_layout_round_trips(seq, name, layout):
    c = _hpc(name, max_error=5e-4, layouts=(layout,))
    out = c.decompress(c.compress(seq))
    assert c.last_choice.startswith(layout)
    assert np.abs(out.astype(np.float64) - seq).max() <= 5e-4


def test_zfp_calibrated_is_smaller_and_within_bound(seq):
    plain = _hpc("ZFP", max_error=1e-3)
    cal = _hpc("ZFP", max_error=1e-3, calibrate=True)
    a, b = plain.compress(seq), cal.compress(seq)
    assert plain.last_max_error < 0.5e-3  # fixed accuracy over-delivers at tolerance E
    assert len(b) < len(a) and cal.last_param_scale >= 2
    assert np.abs(cal.decompress(b).astype(np.float64) - seq).max() <= 1e-3


def test_bounded_codec_tightens_until_within_bound(seq):
    from vcm.codec.hpc_baselines import BoundedFloatCodec

    class Overshoot(BoundedFloatCodec):
        """Rounds to a grid 2 % coarser than its parameter asks (a bound it misses)."""

        name, magic, options = "test", b"TEST", ("",)

        def _encode(self, a, option, param):
            step = np.float32(2.04 * param)
            return np.rint(a / step).astype(np.int32).tobytes() + np.float32(step).tobytes()

        def _decode(self, payload, shape, option, param):
            step = np.frombuffer(payload[-4:], np.float32)[0]
            return (np.frombuffer(payload[:-4], np.int32).reshape(shape) * step).astype(np.float32)

    c = Overshoot(1e-3)
    out = c.decompress(c.compress(seq))
    assert c.last_param_scale < 1
    assert np.abs(out.astype(np.float64) - seq).max() <= 1e-3


@pytest.mark.parametrize("name", ["SZ3", "ZFP"])
def test_hpc_corrupt_streams_raise(seq, name):
    c = _hpc(name, max_error=1e-3)
    data = c.compress(seq[:6])
    ref = c.decompress(data)
    rng = np.random.default_rng(5)
    for cut in list(range(0, 40)) + list(rng.integers(40, len(data), 30)):
        with pytest.raises(StreamError):
            c.decompress(data[:cut])
    np.testing.assert_array_equal(c.decompress(data), ref)
    for _ in range(100):  # header and payload are both under the CRC
        bad = bytearray(data)
        for j in rng.choice(len(bad), int(rng.integers(1, 4)), replace=False):
            bad[j] ^= 1 << int(rng.integers(0, 8))
        with pytest.raises(StreamError):
            c.decompress(bytes(bad))
    other = _hpc("ZFP" if name == "SZ3" else "SZ3", max_error=1e-3)
    with pytest.raises(StreamError, match="not a"):
        other.decompress(data)


def test_hpc_rejects_bad_arguments():
    pytest.importorskip("pysz")
    from vcm.codec.hpc_baselines import SZ3Codec

    for kw in ({"max_error": 0}, {"max_error": float("nan")}, {"max_error": 1e-3, "layouts": ("[3,V,T]",)},
               {"max_error": 1e-3, "options": ("INTERP",)}):
        with pytest.raises(ValueError):
            SZ3Codec(**kw)


def test_bench_bound_and_hpc_rows(seq, monkeypatch):
    from vcm.codec import bench
    from vcm.codec import hpc_baselines as hpc

    bound = bench.draco_frame_max_error(seq, 11)
    draco = DracoCodec(grid_faces(), bits=11)
    derr = np.abs(draco.decompress(draco.compress(seq)) - seq).max()
    assert 0.9 * bound < derr <= bound * (1 + 1e-5)  # it is Draco's bound, and tight
    bits = bench.delta_bits_for(seq, bound)
    d = DeltaCodec(bits)
    assert np.abs(d.decompress(d.compress(seq)) - seq).max() <= bound * (1 + 1e-5)
    ext = float((seq.max(axis=(0, 1)) - seq.min(axis=(0, 1))).max())
    assert 0.5 * ext / ((1 << (bits - 1)) - 1) > bound  # one bit fewer would not do

    notes: list[str] = []
    codecs = bench.hpc_codecs(bound, notes)
    names = [c.name for c in codecs]
    assert names == [n for n in ("SZ3", "ZFP") if n not in hpc.missing()]
    if codecs:
        rows = run_bench(seq, None, None, codecs)
        for r, c in zip(rows, codecs, strict=True):
            assert r.max_error <= bound and c.last_choice in r.setting
    monkeypatch.setattr(hpc, "missing", lambda: {"SZ3": "SZ3 skipped: pysz not installed"})
    notes = []
    assert "SZ3" not in [c.name for c in bench.hpc_codecs(bound, notes)]
    assert notes == ["SZ3 skipped: pysz not installed"]


def test_bench_sequence_has_hpc_rows(tmp_path, seq):
    from vcm.codec import hpc_baselines as hpc
    from vcm.codec.bench import bench_sequence, draco_frame_max_error, split_frames

    topo = Topology(seq.shape[1], CellKind.TRIANGLE, grid_faces())
    md = bench_sequence(seq, topo, output_prefix=tmp_path / "b", quick=True, title="wave")
    rows = {r["codec"]: r for r in json.loads((tmp_path / "b.json").read_text())["rows"]}
    for name in ("SZ3", "ZFP"):
        if name in hpc.missing():
            assert f"{name} skipped" in md
            continue
        bound = draco_frame_max_error(split_frames(seq)[1], 11)
        assert rows[name]["max_error"] <= bound
        if name == "SZ3":  # SZ3 spends the bound (ZFP over-delivers), so it really is E
            assert rows[name]["max_error"] > 0.5 * bound
        assert any(lay in rows[name]["setting"] for lay in hpc.LAYOUTS)
