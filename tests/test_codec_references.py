"""Stream version 5 (issue 19): chunks coded over frames decoded earlier in their key group
(held and lag references, docs/format.md 3.3.5), the encoder's cuts of a group, range reads
that start at the key chunk, and the same bytes on any thread count."""

from __future__ import annotations

import io

import numpy as np
import pytest
from helpers import grid_topology, wave_sequence

from vcm.codec import CodecParams, compress, open_stream
from vcm.codec.chunk import KIND_REFERENCE, REF_HELD, REF_LAG, Reference
from vcm.codec.encoder import find_lag, reference_plans

NX, NY = 24, 16
PERIOD = 12


@pytest.fixture(scope="module")
def topo():
    return grid_topology(NX, NY)


@pytest.fixture(scope="module")
def cyclic() -> np.ndarray:
    """A loop: 40 frames that replay the first PERIOD bit for bit (a walk cycle's capture)."""
    base = wave_sequence(PERIOD, NX, NY)
    return np.concatenate([base] * 4)[:40]


def _stream(x, topo, **kw) -> tuple[bytes, object]:
    b = io.BytesIO()
    kw.setdefault("threads", 1)
    rep = compress(x, None, b, CodecParams(**kw), topology=topo)
    return b.getvalue(), rep


def test_find_lag_sees_the_period_and_not_plain_motion(cyclic):
    assert find_lag(cyclic) == PERIOD
    assert find_lag(wave_sequence(40, NX, NY)) is None
    assert find_lag(np.repeat(cyclic[:1], 10, 0)) is None  # still frames: nothing to gain


def test_reference_plans_cut_the_group():
    x = np.concatenate([wave_sequence(PERIOD, NX, NY)] * 3)[:30]
    (lag,) = reference_plans(x, "lag", 16)
    assert lag == [(0, 12, None), (12, 24, Reference(REF_LAG, 12)), (24, 30, Reference(REF_LAG, 12))]
    (held,) = reference_plans(x, "held", 16)
    assert held == [(0, 16, None), (16, 30, Reference(REF_HELD))]
    assert reference_plans(x, "off", 16) == []


@pytest.mark.parametrize("max_error", [1e-3, 0.0])
def test_lag_chunks_round_trip_smaller(cyclic, topo, max_error):
    data, rep = _stream(cyclic, topo, max_error=max_error)
    off, _ = _stream(cyclic, topo, max_error=max_error, references="off")
    s = open_stream(data)
    # lossless: 6 where a key chunk is lossless v2 (docs/format.md 3.3.6)
    assert s.header.version in ((5,) if max_error else (5, 6))
    assert open_stream(off).header.version in ((4,) if max_error else (4, 6))
    assert len(data) < 0.6 * len(off)  # the replayed frames cost almost nothing
    kinds = s.info()["chunk_coding"]
    assert sum(n for k, n in kinds.items() if k.startswith(f"lag{PERIOD}+")) == 3
    assert s.info()["reference_chunks"] == 3
    y = s.read()
    if max_error:
        assert np.abs(y.astype(np.float64) - cyclic).max() <= max_error
    else:
        assert y.tobytes() == cyclic.tobytes()


def handmade(x: np.ndarray, topo, cuts, max_error: float, chunk_frames: int | None = None) -> bytes:
    """A version-5 stream cut by hand: ``cuts`` are (start, stop, reference or None), each
    reference chunk coded over the frames it names (as the encoder does, without its checks:
    the hostile tests give references a reader must refuse)."""
    from vcm.codec import spatial
    from vcm.codec.chunk import code_chunk, code_reference_chunk
    from vcm.codec.lossless import block_version
    from vcm.codec.model import NO_MODEL_HASH
    from vcm.codec.stream import ENTROPY_CONSTRICTION_ANS, FLAG_BOUNDED, StreamHeader, StreamWriter
    from vcm.codec.topology_section import encode_topology

    trav = spatial.traversal_for(topo)
    header = StreamHeader(5, FLAG_BOUNDED, topo.hash_bytes(), NO_MODEL_HASH, 0, topo.n_vertices, (0, 0),
                          chunk_frames or max(b - a for a, b, _ in cuts), 0, "auto",
                          ENTROPY_CONSTRICTION_ANS, max_error, None, np.ones(0, np.float32))
    f = io.BytesIO()
    w = StreamWriter(f, header, None, encode_topology(topo))
    decoded = np.zeros_like(x)
    for a, b, ref in cuts:
        if ref is None:
            ch = code_chunk(x[a:b], None, None, np.ones(0), (), max_error, traversal=trav)
        else:
            idx = np.clip(ref.base_frames(a, b - a), 0, len(x) - 1)
            ch = code_reference_chunk(x[a:b], decoded[idx], ref, max_error, trav)
        decoded[a:b] = ch.positions
        w.write_chunk(a, b - a, ch.payload)
        # a lossless key chunk on a decimal grid is a version-6 block (lossless v2), as in the encoder
        header.version = max(header.version, block_version(ch.payload[len(ch.payload) - ch.residual_bytes:]))
    w.finish()
    return f.getvalue()


@pytest.mark.parametrize("max_error", [2e-3, 0.0])
def test_held_chunks_round_trip(topo, max_error):
    x = wave_sequence(40, NX, NY)
    held = Reference(REF_HELD)
    data = handmade(x, topo, [(0, 8, None), (8, 16, held), (16, 30, held), (30, 40, held)], max_error,
                    chunk_frames=40)
    s = open_stream(data)
    assert [s.reference(i) for i in range(4)] == [None, held, held, held]
    assert s.info()["reference_chunks"] == 3
    y = s.read()
    if max_error:
        assert np.abs(y.astype(np.float64) - x).max() <= max_error
    else:
        assert y.tobytes() == x.tobytes()
    np.testing.assert_array_equal(open_stream(data).read(start=33, stop=34), y[33:34])
    # The encoder's own held cut decodes too, whichever cut it kept.
    enc, _ = _stream(x, topo, max_error=2e-3, references="held", segment_frames=8)
    assert np.abs(open_stream(enc).read().astype(np.float64) - x).max() <= 2e-3


def test_range_read_starts_at_the_key_chunk(cyclic, topo):
    data, _ = _stream(cyclic, topo, max_error=1e-3)
    full = open_stream(data).read()
    s = open_stream(data)
    part = s.read(start=30, stop=35)
    np.testing.assert_array_equal(part, full[30:35])
    assert s.chunks_read == [0, 1, 2]  # the key chunk and the lag chunk whose frames chunk 2 reads


def test_bytes_and_frames_do_not_depend_on_threads(cyclic, topo):
    x = np.concatenate([cyclic, cyclic[:30] + np.float32(0.01)])  # two key groups
    one, _ = _stream(x, topo, max_error=1e-3, chunk_frames=36, threads=1)
    two, _ = _stream(x, topo, max_error=1e-3, chunk_frames=36, threads=2)
    assert one == two
    s = open_stream(one)
    keys = [i for i in range(s.header.n_chunks) if s.reference(i) is None]
    assert len(keys) >= 2
    np.testing.assert_array_equal(s.read(threads=1), s.read(threads=2))


def test_streams_without_references_stay_version_4(topo):
    x = wave_sequence(40, NX, NY)
    data, _ = _stream(x, topo, max_error=1e-3)
    s = open_stream(data)
    assert s.header.version == 4
    assert all(not (s.read_chunk(i)[0] & KIND_REFERENCE) for i in range(s.header.n_chunks))


def test_split_trial_runs_only_at_coarse_bounds(topo, monkeypatch):
    """The trial for independent segments runs from 0.5 % of the diagonal up (finer bounds skip
    its cost); with a margin that always accepts, a coarse bound cuts the 64-frame group into
    four 16-frame key chunks (version 4: no references), a fine one keeps one chunk."""
    from vcm.codec import encoder

    monkeypatch.setattr(encoder, "SPLIT_MARGIN", -1.0)
    x = wave_sequence(64, NX, NY)
    diag = float(np.linalg.norm(x.reshape(-1, 3).max(0) - x.reshape(-1, 3).min(0)))
    for frac, chunks in ((0.02, 4), (0.001, 1)):
        data, _ = _stream(x, topo, max_error=frac * diag)
        s = open_stream(data)
        assert (s.header.n_chunks, s.header.version) == (chunks, 4)
        assert np.abs(s.read().astype(np.float64) - x).max() <= frac * diag
    off, _ = _stream(x, topo, max_error=0.02 * diag, references="off")
    assert open_stream(off).header.n_chunks == 1


def test_bad_reference_parameters(topo):
    from vcm.errors import InputError

    x = wave_sequence(8, NX, NY)
    with pytest.raises(InputError, match="references"):
        _stream(x, topo, max_error=1e-3, references="sometimes")
    with pytest.raises(InputError, match="segment_frames"):
        _stream(x, topo, max_error=1e-3, segment_frames=0)


def test_cli_decompress_a_range_of_a_version_5_stream(cyclic, topo, tmp_path):
    """`vcm decompress --frames a:b` and the pipeline's lazy sequence on a stream whose range
    starts in a lag chunk: the frames equal the full decode's, read from the key chunk."""
    from helpers import run

    from vcm.formats import read_sequence
    from vcm.pipeline.decoding import open_decoded

    data, _ = _stream(cyclic, topo, max_error=1e-3)
    p = tmp_path / "loop.vcm"
    p.write_bytes(data)
    full = open_stream(p).read()
    seq = open_decoded(p, start=26, stop=33)
    np.testing.assert_array_equal(np.concatenate([b for _, b in seq.chunks(4)]), full[26:33])
    code, _, err = run("decompress", p, "-o", tmp_path / "part.npz", "--frames", "26:33")
    assert code == 0, err
    np.testing.assert_array_equal(np.asarray(read_sequence([tmp_path / "part.npz"]).positions), full[26:33])


def test_model_streams_use_lag_chunks_too(cyclic, topo):
    """With a model and a bound, the key chunk carries latents (+ residual) and the lag chunks
    only a residual over the decoded frames; the model decodes the key chunk, the bound holds."""
    from vcm.codec.model import CallableModel
    from vcm.codec.pca import PCAModel

    pca = PCAModel.fit(cyclic, 4)
    model = CallableModel(pca.encode, pca.decode, pca.latent_shape, pca.model_hash, topo.hash_bytes())
    b = io.BytesIO()
    compress(cyclic, model, b, CodecParams(max_error=1e-3, step=1e-3, threads=1), topology=topo)
    s = open_stream(b.getvalue())
    assert s.header.version == 5 and s.info()["reference_chunks"] == 3
    assert np.abs(s.read(pca.decode, topology=topo).astype(np.float64) - cyclic).max() <= 1e-3
