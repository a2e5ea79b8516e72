"""Model-free streams: spatio-temporal prediction, the topology section, stream version 3
(and version 1 still read), on triangle, quad/polygon, tetrahedral, multi-part and edge
meshes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import grid_faces, wave_sequence

from vcm.codec import CodecParams, compress, open_stream, spatial
from vcm.codec.delta import DeltaCodec
from vcm.codec.pca import PCAModel
from vcm.codec.stream import READABLE_VERSIONS
from vcm.codec.topology_section import decode_topology, encode_topology
from vcm.errors import StreamError
from vcm.formats import CellKind, Topology

V1_STREAM = Path(__file__).parent / "data" / "v1-wave-pca6.vcm"


@pytest.fixture(scope="module")
def seq() -> np.ndarray:
    return wave_sequence()


@pytest.fixture(scope="module")
def topo() -> Topology:
    return Topology(24 * 16, CellKind.TRIANGLE, grid_faces())


def _bounded(tmp_path, x, topology, e, **kw):
    p = tmp_path / "s.vcm"
    rep = compress(x, None, p, CodecParams(max_error=e, **kw), topology=topology, keep_reconstruction=True)
    return p, rep


def test_round_trip_bound_and_no_model_needed(seq, topo, tmp_path):
    e = 1e-3
    p, rep = _bounded(tmp_path, seq, topo, e, chunk_frames=32)
    r = open_stream(p)
    assert not r.has_model and r.header.version == 4
    assert r.topology().hash() == topo.hash()
    out = r.read()  # no decoder: the stream holds its mesh
    assert np.abs(out.astype(np.float64) - seq).max() <= e
    np.testing.assert_array_equal(out, rep.positions)  # decoder == encoder, bit for bit
    assert set(r.info()["chunk_coding"]) <= {"kernel-grid", "kernel-loop"}


def test_spatial_beats_temporal_delta(seq, topo, tmp_path):
    e = 5e-4
    _, rep = _bounded(tmp_path, seq, topo, e)
    delta = DeltaCodec(bits=int(np.ceil(np.log2((seq.max() - seq.min()) / (2 * e)))) + 1)
    assert rep.bytes < len(delta.compress(seq))


def test_range_read_touches_only_needed_chunks(seq, topo, tmp_path):
    p, rep = _bounded(tmp_path, seq, topo, 1e-3, chunk_frames=16)
    r = open_stream(p)
    part = r.read(None, 40, 50)
    np.testing.assert_array_equal(part, rep.positions[40:50])
    assert r.chunks_read == [2, 3]


@pytest.mark.parametrize("kind", ["quad", "polygon", "tetra", "edge", "parts"])
def test_other_cell_kinds(kind, tmp_path):
    rng = np.random.default_rng(1)
    nx, ny = 9, 7
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    quads = np.stack([a, b, c, d], -1).reshape(-1, 4)
    V = nx * ny
    if kind == "quad":
        t = Topology(V, CellKind.QUAD, quads)
    elif kind == "polygon":
        tris = np.concatenate([quads[:10, [0, 1, 2]], quads[:10, [0, 2, 3]]])
        flat = np.concatenate([quads[10:].reshape(-1), tris.reshape(-1)])
        sizes = np.r_[np.full(len(quads) - 10, 4), np.full(len(tris), 3)]
        t = Topology(V, CellKind.POLYGON, flat, sizes)
    elif kind == "tetra":
        tets = np.stack([a, b, c, d], -1).reshape(-1, 4)  # degenerate but valid connectivity
        t = Topology(V, CellKind.TETRA, tets)
    elif kind == "edge":
        t = Topology(V, CellKind.EDGE, np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1))
    else:  # two parts plus an unreferenced vertex
        t = Topology(V + 1, CellKind.QUAD, np.r_[quads[:20], quads[-20:]])
        V += 1
    u = np.linspace(0, 1, V)
    frames = np.stack([np.stack([u, np.sin(u * 5 + 0.1 * k), np.cos(u * 3 - 0.2 * k)], -1) for k in range(20)])
    frames = (frames + rng.normal(0, 1e-3, frames.shape)).astype(np.float32)
    p, rep = _bounded(tmp_path, frames, t, 2e-3, chunk_frames=8)
    r = open_stream(p)
    out = r.read()
    assert np.abs(out.astype(np.float64) - frames).max() <= 2e-3
    np.testing.assert_array_equal(out, rep.positions)
    assert r.topology().hash() == t.hash()


def test_traversal_groups_are_independent_and_causal(topo):
    trav = spatial.traversal_for(topo)
    group_of = np.empty(topo.n_vertices, int)
    for i, g in enumerate(trav.groups):
        group_of[g] = i
    e = topo.edges()
    assert np.all(group_of[e[:, 0]] != group_of[e[:, 1]])  # no edge inside a group
    # Every vertex but the one seed of this connected grid has a decoded neighbour.
    assert (trav.n_mean == 0).sum() == 1
    # Parallelogram rules only use vertices decoded before.
    coo = trav.para.tocoo()
    assert np.all(group_of[coo.col] < group_of[coo.row])


def test_topology_section_round_trip_and_damage():
    flat = np.array([0, 1, 2, 3, 2, 3, 4, 1, 4, 5], np.int32)
    t = Topology(6, CellKind.POLYGON, flat, np.array([4, 3, 3], np.int32))
    blob = encode_topology(t)
    assert decode_topology(blob, 6, t.hash_bytes(), "x").hash() == t.hash()
    with pytest.raises(StreamError):
        decode_topology(blob, 7, t.hash_bytes(), "x")
    with pytest.raises(StreamError):
        decode_topology(blob, 6, bytes(32), "x")  # another mesh's hash
    for cut in range(1, len(blob)):
        with pytest.raises(StreamError):
            decode_topology(blob[:cut], 6, t.hash_bytes(), "x")


def test_model_stream_picks_the_smaller_coding_per_chunk(seq, topo, tmp_path):
    from vcm.codec.model import CallableModel

    pca = PCAModel.fit(seq, 8)
    model = CallableModel(pca.encode, pca.decode, pca.latent_shape, pca.model_hash, topo.hash_bytes())
    p = tmp_path / "m.vcm"
    params = CodecParams(max_error=5e-4, step=1e-3)
    rep = compress(seq, model, p, params, topology=topo, keep_reconstruction=True)
    r = open_stream(p)
    out = r.read(pca.decode, topology=topo)
    assert np.abs(out.astype(np.float64) - seq).max() <= 5e-4
    np.testing.assert_array_equal(out, rep.positions)
    assert r.topology() is None  # an external model carries the mesh
    codings = r.info()["chunk_coding"]
    assert sum(codings.values()) == r.header.n_chunks and "?" not in "".join(codings)
    # The choice is the smaller one: the same stream without latents is not smaller.
    _, alone = _bounded(tmp_path, seq, topo, 5e-4)
    assert rep.bytes <= alone.bytes + 200


def test_version_1_stream_still_decodes():
    seq = wave_sequence()[:40]
    pca = PCAModel.fit(seq, 6)
    r = open_stream(V1_STREAM)
    assert r.header.version == 1
    out = r.read(pca.decode)
    assert np.abs(out.astype(np.float64) - seq).max() <= 2e-3


def test_unknown_version_is_refused(tmp_path):
    data = bytearray(V1_STREAM.read_bytes())
    unknown = max(READABLE_VERSIONS) + 1
    data[8] = unknown
    with pytest.raises(StreamError, match=f"version {unknown}"):
        open_stream(bytes(data))


def test_corrupt_spatial_chunks_fail_cleanly(seq, topo, tmp_path):
    p, _ = _bounded(tmp_path, seq[:24], topo, 1e-3)
    data = p.read_bytes()
    rng = np.random.default_rng(3)
    refused = 0
    for _ in range(40):
        bad = bytearray(data)
        i = int(rng.integers(0, len(bad)))
        bad[i] ^= 1 << int(rng.integers(0, 8))
        try:
            out = open_stream(bytes(bad)).read()
        except StreamError:
            refused += 1
            continue
        # A flip the CRCs cannot see does not exist: any decode that succeeds is exact.
        assert np.abs(out.astype(np.float64) - seq[:24]).max() <= 1e-3
    # Flips inside CRC-covered bytes must be caught: most of the 40 are refused.
    assert refused >= 30
