"""Baselines (Draco, PCA, temporal delta), the entropy coder and the benchmark runner."""

from __future__ import annotations

import numpy as np
import pytest
from test_codec_common import DATA, grid_faces, wave_sequence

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
        assert r.bpvf > 0 and r.mean_error >= 0 and r.encode_fps > 0
        assert r.bpvf_amortised >= r.bpvf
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
