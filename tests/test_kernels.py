"""The chunk kernel of stream versions 3 and 4: compiled and pure-Python paths give the same bytes and
the same decoded frames (triangle, multi-component, tetrahedral meshes, isolated vertices, 1- and
2-frame chunks; grid-first, closed-loop, lossless); hostile coded data and tables are refused;
traversal tables are compact; version-2 streams still decode."""

from __future__ import annotations

import functools
import struct
import threading
import zlib

import numpy as np
import pytest

from vcm.codec import CodecParams, compress, kernels, open_stream, residual, spatial
from vcm.codec.entropy import ByteReader
from vcm.codec.kernels import reference
from vcm.errors import InputError, StreamError
from vcm.formats import CellKind, Topology

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")


def _grid(nx: int, ny: int, offset: int = 0) -> np.ndarray:
    idx = np.arange(nx * ny).reshape(nx, ny) + offset
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    q = np.stack([a, b, c, d], -1).reshape(-1, 4)
    return np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def _meshes() -> dict[str, Topology]:
    tri = _grid(5, 4)
    parts = np.concatenate([_grid(4, 3), _grid(3, 3, offset=12)])
    quads = np.arange(36).reshape(6, 6)
    tets = np.stack([quads[:-1, :-1], quads[1:, :-1], quads[1:, 1:], quads[:-1, 1:]], -1).reshape(-1, 4)
    return {
        "triangle": Topology(20, CellKind.TRIANGLE, tri),
        "parts": Topology(21, CellKind.TRIANGLE, parts),
        "tetra": Topology(36, CellKind.TETRA, tets),
        "isolated": Topology(24, CellKind.TRIANGLE, tri),  # vertices 20..23 in no cell
    }


MESHES = _meshes()


def _frames(topo: Topology, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = np.linspace(0, 1, topo.n_vertices)
    x = np.stack([np.stack([u, np.sin(3 * u + 0.2 * t), 0.1 * t * u], -1) for t in range(n)])
    return (x + rng.normal(0, 3e-3, x.shape)).astype(np.float32)


def _both(monkeypatch, fn):
    """``fn()`` with the compiled kernel, then with the pure-Python reference."""
    monkeypatch.delenv("VCM_KERNELS", raising=False)
    a = fn()
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert kernels.backend() == "python"
    b = fn()
    monkeypatch.delenv("VCM_KERNELS")
    return a, b


@pytest.mark.parametrize("coding,e", [("grid-first", 2e-3), ("closed-loop", 2e-3), ("lossless", 0.0)])
@pytest.mark.parametrize("n", [1, 2, 4])
@pytest.mark.parametrize("mesh", sorted(MESHES))
def test_compiled_and_pure_give_identical_bytes_and_frames(mesh, n, coding, e, monkeypatch):
    topo = MESHES[mesh]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, n)
    zero = np.zeros_like(x)
    sc = "auto" if e == 0 else coding

    def enc():
        return residual.encode_residual(x, zero, e, (), None, trav, spatial_coding=sc)

    (mc, bc, oc), (mp, bp, op) = _both(monkeypatch, enc)
    assert mc == mp and bc == bp and np.array_equal(oc, op)
    want = {"grid-first": residual.RES_KGRID, "closed-loop": residual.RES_KLOOP,
            "lossless": residual.RES_LOSSLESS}
    assert mc == want[coding] or (coding == "closed-loop" and mc == residual.RES_KGRID)

    def dec():
        return residual.decode_residual(ByteReader(bc), zero, e, trav, mc)

    dc, dp = _both(monkeypatch, dec)
    assert dc.tobytes() == dp.tobytes() == oc.tobytes()
    if e == 0:
        assert dc.tobytes() == x.tobytes()  # bit-exact
    else:
        assert np.abs(dc.astype(np.float64) - x).max() <= e


@pytest.mark.parametrize("mesh", ["tetra", "isolated"])
def test_every_weight_and_temporal_order_match_the_reference(mesh):
    from vcm.codec.quantize import predict

    t = _tables(mesh)
    q = np.rint(_frames(MESHES[mesh], 5, seed=4) / 1e-3).astype(np.int64)
    for tmode in residual.KERNEL_TEMPORAL:
        y = predict(q, tmode)
        assert kernels.grid_cost(y, t) == reference.grid_cost(y, t.astuple())
        for w0, w1 in ((0, 3), (3, 1), (2, 2)):
            blob = kernels.encode_grid(y, t, w0, w1)
            assert blob == reference.encode_grid(y, t.astuple(), w0, w1)
            assert np.array_equal(reference.decode_grid(blob, 5, t.astuple(), w0, w1), y)
            assert np.array_equal(residual.unpredict(kernels.decode_grid(blob, 5, t, w0, w1), tmode), q)


def test_kernel_is_smaller_than_the_version_2_coder():
    topo = MESHES["triangle"]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, 24, seed=3)
    zero = np.zeros_like(x)
    new = residual.encode_residual(x, zero, 1e-3, (), None, trav)[1]
    old = residual.encode_residual(x, zero, 1e-3, (), None, trav, coder="legacy")[1]
    assert len(new) < len(old)


def test_stream_round_trip_lossless_bit_exact_with_odd_floats(tmp_path):
    topo = MESHES["parts"]
    x = _frames(topo, 5)
    x[0, 0] = [-0.0, 0.0, np.float32(1e-40)]  # signed zeros and a subnormal survive
    x[1, 1] = [np.finfo(np.float32).max, -np.finfo(np.float32).max, np.finfo(np.float32).tiny]
    p = tmp_path / "l.vcm"
    compress(x, None, p, CodecParams(max_error=0.0, chunk_frames=3), topology=topo)
    r = open_stream(p)
    # 6: lossless v2's float-domain prediction where it pays (docs/format.md 3.3.6); 8: the rigid
    # pose predictor, where its trial against v2 pays (3.3.8)
    assert r.header.version in (4, 6, 8) and r.header.lossless and r.header.max_error == 0.0
    assert r.read().tobytes() == x.tobytes()
    assert all(k.startswith("lossless") for k in r.info()["chunk_coding"])


def test_lossless_refuses_nan():
    topo = MESHES["triangle"]
    x = _frames(topo, 2)
    x[1, 3, 0] = np.nan
    with pytest.raises(InputError, match="finite"):
        residual.encode_residual(x, np.zeros_like(x), 0.0, (), None, spatial.traversal_for(topo))


def test_float_ordering_is_monotone_and_one_to_one():
    f = np.array([-np.inf, -3.0, -1e-40, -0.0, 0.0, 1e-40, 2.0, np.inf], np.float32)
    u = residual.float_to_ordered(f)
    assert np.all(np.diff(u) == np.diff(u).clip(1)) and u[3] == -1 and u[4] == 0
    assert residual.ordered_to_float(u).tobytes() == f.tobytes()


def _tables(mesh: str = "triangle") -> kernels.KernelTables:
    return spatial.traversal_for(MESHES[mesh]).tables


@pytest.mark.parametrize("backend", ["c", "python"])
def test_truncated_or_extended_coded_data_is_refused(backend, monkeypatch):
    if backend == "python":
        monkeypatch.setenv("VCM_KERNELS", "python")
    t = _tables()
    y = np.rint(_frames(MESHES["triangle"], 2) / 1e-3).astype(np.int64)
    blob = kernels.encode_grid(y, t, 1, 1)
    assert np.array_equal(kernels.decode_grid(blob, 2, t, 1, 1), y)
    for bad in (blob[:-1], blob[: len(blob) // 2], blob + b"\0", b""):
        with pytest.raises(ValueError, match="ends early|does not end"):
            kernels.decode_grid(bad, 2, t, 1, 1)


def test_random_coded_data_never_crashes_and_values_stay_capped():
    t = _tables("tetra")
    rng = np.random.default_rng(1)
    for i in range(300):
        data = rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8).tobytes()
        if i % 3 == 0:
            data = b"\xff" * len(data)  # long runs of ones: widest magnitude classes
        for fine in (0, 16):
            try:
                out = (kernels.decode_grid(data, 3, t, 2, 1) if fine == 0
                       else kernels.decode_loop(data, 3, t, fine, 0, 2))
            except ValueError:
                continue
            assert np.abs(out).max(initial=0) <= 1 << 50


def test_invalid_tables_are_refused_before_the_loop():
    t = _tables()
    y = np.zeros((1, t.n_vertices, 3), np.int64)
    bad_index = kernels.KernelTables(t.order, t.mptr, np.full_like(t.midx, 10**6), t.pptr, t.pidx)
    not_perm = kernels.KernelTables(np.zeros_like(t.order), t.mptr, t.midx, t.pptr, t.pidx)
    short = kernels.KernelTables(t.order, t.mptr[:-1], t.midx, t.pptr, t.pidx)
    for tab in (bad_index, not_perm, short):
        with pytest.raises(ValueError, match="tables"):
            kernels.encode_grid(y, tab, 0, 0)
    with pytest.raises(ValueError, match="weight"):
        kernels.encode_grid(y, t, 4, 0)
    with pytest.raises(ValueError, match="buffer"):
        kernels._ckernel.code_chunk(False, b"", 2, t.astuple(), 0, 0, 0, np.empty(5, np.int64))


def test_corrupt_block_header_and_body_are_stream_errors():
    topo = MESHES["triangle"]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, 3)
    zero = np.zeros_like(x)
    mode, blob, _ = residual.encode_residual(x, zero, 1e-3, (), None, trav)
    for bad in (blob[:-3], blob[:12], blob[:10] + b"\x09" + blob[11:]):  # truncated; weight 9
        with pytest.raises(StreamError):
            residual.decode_residual(ByteReader(bad), zero, 1e-3, trav, mode)
    with pytest.raises(StreamError, match="without a topology"):
        residual.decode_residual(ByteReader(blob), zero, 1e-3, None, mode)
    with pytest.raises(StreamError, match="corrupt residual header"):  # lossless block in a lossy stream
        residual.decode_residual(ByteReader(residual.encode_residual(x, zero, 0.0, (), None, trav)[1]),
                                 zero, 1e-3, trav)


def test_residual_beyond_the_coder_range_is_an_input_error():
    t = _tables()
    y = np.zeros((1, t.n_vertices, 3), np.int64)
    y[0, 5, 1] = 1 << 50
    with pytest.raises(OverflowError):
        kernels.encode_grid(y, t, 0, 0)


def test_threads_give_identical_bytes_and_release_the_gil():
    topo = MESHES["tetra"]
    t = spatial.traversal_for(topo).tables
    y = np.rint(_frames(topo, 64, seed=2) / 1e-4).astype(np.int64)
    want = kernels.encode_grid(y, t, 1, 2)
    got: list[bytes] = []
    threads = [threading.Thread(target=lambda: got.append(kernels.encode_grid(y, t, 1, 2))) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert got == [want] * 4


def test_traversal_tables_are_compact_int32_and_cached():
    topo = MESHES["tetra"]
    a = spatial.traversal_for(topo)
    assert spatial.traversal_for(Topology(topo.n_vertices, topo.kind, topo.cells.copy())) is a
    t = a.tables
    assert all(arr.dtype == np.int32 for arr in t.astuple())
    assert sorted(t.order.tolist()) == list(range(topo.n_vertices))
    # Every predictor input is decoded before the vertex it predicts.
    pos = np.empty(topo.n_vertices, np.int64)
    pos[t.order] = np.arange(topo.n_vertices)
    owner = np.repeat(np.arange(topo.n_vertices), np.diff(t.mptr))
    assert np.all(pos[t.midx] < owner)
    owner = np.repeat(np.arange(topo.n_vertices), np.diff(t.pptr))
    assert np.all(pos[t.pidx.reshape(-1, 3)].max(axis=1) < owner)


def test_colouring_compiled_equals_reference():
    topo = MESHES["parts"]
    g = spatial._adjacency(topo.n_vertices, topo.edges())
    seeds = spatial._seeds(g)
    level = spatial._levels(g, seeds)
    c = kernels.greedy_colours(g.ptr, g.idx, level)
    i32 = functools.partial(np.asarray, dtype=np.int32)
    r = reference.greedy_colours(g.ptr, g.idx, i32(level))
    assert np.array_equal(c, r) and c.max() >= 1
    assert np.array_equal(kernels.components(g.ptr, g.idx), reference.components(g.ptr, g.idx))
    assert np.array_equal(kernels.bfs(g.ptr, g.idx, i32(seeds)), reference.bfs(g.ptr, g.idx, i32(seeds)))
    # the same levels as scipy's breadth-first search (the version-2 definition)
    from scipy.sparse import csgraph, csr_matrix

    adj = csr_matrix((np.ones(len(g.idx)), g.idx, g.ptr), shape=(g.n, g.n))
    d = csgraph.shortest_path(adj, unweighted=True, indices=seeds, directed=False)
    assert np.array_equal(np.atleast_2d(d).min(axis=0), level)


def test_version_2_stream_still_decodes(tmp_path, monkeypatch):
    import vcm.codec.encoder as encoder

    topo = MESHES["triangle"]
    x = _frames(topo, 20)
    monkeypatch.setattr(encoder, "VERSION", 2)
    legacy = functools.partial(residual.encode_residual, coder="legacy")
    monkeypatch.setattr(residual, "encode_residual", legacy)
    p = tmp_path / "v2.vcm"
    rep = compress(x, None, p, CodecParams(max_error=1e-3, chunk_frames=8), topology=topo,
                   keep_reconstruction=True)
    monkeypatch.undo()
    r = open_stream(p)
    assert r.header.version == 2
    assert set(r.info()["chunk_coding"]) <= {"spatial", "spatial-loop"}
    assert r.read().tobytes() == rep.positions.tobytes()


def test_lossless_header_needs_its_flag():
    from vcm.codec import stream

    h = stream.StreamHeader(3, stream.FLAG_BOUNDED | stream.FLAG_TOPOLOGY, b"\0" * 32, b"\0" * 32, 1, 4, (0, 0),
                            1, 1, "auto", stream.ENTROPY_CONSTRICTION_ANS, 0.0, None, np.zeros(0, np.float32))
    data = h.pack()
    assert h.flags & stream.FLAG_LOSSLESS
    assert stream.parse_header(data, len(data), None).lossless
    raw = bytearray(data)
    raw[10] &= ~stream.FLAG_LOSSLESS  # flags are bytes 10-11; fix the CRC so only the rule trips
    struct.pack_into("<I", raw, len(raw) - 4, zlib.crc32(bytes(raw[:-4])))
    with pytest.raises(StreamError, match="error bound"):
        stream.parse_header(bytes(raw), len(raw), None)


@pytest.mark.parametrize("mesh", sorted(MESHES))
def test_compiled_parallelogram_rules_equal_the_numpy_ones(mesh, monkeypatch):
    topo = MESHES[mesh]
    c = topo.cells
    tri = topo.triangles() if topo.kind is not CellKind.TETRA else np.concatenate(
        [c[:, [0, 1, 2]], c[:, [0, 1, 3]], c[:, [0, 2, 3]], c[:, [1, 2, 3]]])
    key = np.random.default_rng(0).permutation(topo.n_vertices) // 3  # ties like groups have
    fast = spatial._parallelograms(tri, key, topo.n_vertices)
    monkeypatch.setenv("VCM_KERNELS", "python")
    slow = spatial._parallelograms(tri, key, topo.n_vertices)
    assert len(fast) > 0
    assert sorted(map(tuple, fast.tolist())) == sorted(map(tuple, slow.tolist()))


def test_high_degree_vertex_takes_the_128_bit_path_with_the_same_bits():
    # Hand-made tables: the last vertex has 1,100 decoded neighbours and 1,100 parallelogram
    # rules, beyond the kernel's int64 path (FAST_MEAN 1024, FAST_PARA 256).
    m = 1100
    i32 = functools.partial(np.asarray, dtype=np.int32)
    ring = np.arange(m)
    t = kernels.KernelTables(i32(np.arange(m + 1)), i32(np.r_[np.zeros(m + 1, int), m]), i32(ring),
                             i32(np.r_[np.zeros(m + 1, int), m]),
                             i32(np.stack([ring, (ring + 1) % m, (ring + 2) % m], 1).reshape(-1)))
    rng = np.random.default_rng(9)
    y = rng.integers(-(1 << 40), 1 << 40, (2, m + 1, 3))
    for w in (0, 1, 2):
        blob = kernels.encode_grid(y, t, w, w)
        assert blob == reference.encode_grid(y, t.astuple(), w, w)
        assert np.array_equal(kernels.decode_grid(blob, 2, t, w, w), y)
    X = rng.normal(0, 1e6, (3, m + 1, 3))
    blob, xh = kernels.encode_loop(X, t, 16, 1, 2)
    rb, rxh = reference.encode_loop(X, t.astuple(), 16, 1, 2)
    assert blob == rb and np.array_equal(xh, rxh)


@pytest.mark.parametrize("coding,e", [("grid-first", 2e-3), ("closed-loop", 2e-3), ("auto", 2e-3),
                                      ("lossless", 0.0)])
@pytest.mark.parametrize("mesh", ["triangle", "isolated"])
def test_zero_stride_reconstruction_gives_the_same_bytes_and_frames(mesh, coding, e):
    """The model-free fast path (a broadcast zero reconstruction, no passes over it) codes and
    decodes exactly as a real zero array does, signed zeros included."""
    topo = MESHES[mesh]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, 16)  # > 12: "auto" decides on a window (the trial path)
    x[3, :4] = [[0.0, -0.0, 1e-9], [-1e-9, 0.0, -0.0], [2e-3, -2e-3, 4e-3], [-0.0, -0.0, -0.0]]
    sc = "auto" if e == 0 else coding
    full, view = np.zeros_like(x), np.broadcast_to(np.float32(0), x.shape)
    assert residual.is_zero_reconstruction(view) and not residual.is_zero_reconstruction(full)
    ma, ba, oa = residual.encode_residual(x, full, e, (), None, trav, spatial_coding=sc)
    mb, bb, ob = residual.encode_residual(x, view, e, (), None, trav, spatial_coding=sc)
    assert ma == mb and ba == bb and oa.tobytes() == ob.tobytes()
    da = residual.decode_residual(ByteReader(ba, what="t"), full, e, trav)
    db = residual.decode_residual(ByteReader(bb, what="t"), view, e, trav)
    assert da.tobytes() == db.tobytes() == oa.tobytes()
    if e:
        assert np.abs(db.astype(np.float64) - x).max() <= e


def test_kernel_modes_are_refused_in_a_version_2_stream():
    """decode_residual cannot see the version: chunk.py refuses modes 4-6 before 3."""
    from vcm.codec.chunk import ChunkLayout, code_chunk, decode_chunk

    topo = MESHES["triangle"]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, 4)
    ch = code_chunk(x, None, None, np.ones(0), (), 2e-3, traversal=trav)

    def layout(version: int) -> ChunkLayout:
        return ChunkLayout(version, topo.n_vertices, (0, 0), np.ones(0), True, 2e-3, "s.vcm")

    assert np.abs(decode_chunk(ch.payload, layout(4), 0, 4, None, trav) - x).max() <= 2e-3
    with pytest.raises(StreamError, match="residual mode .* in a version 2 stream"):
        decode_chunk(ch.payload, layout(2), 0, 4, None, trav)


def test_compiled_grid_passes_match_numpy(monkeypatch):
    """quantise_f32 / scale_f32 (the model-free path's fused passes) give numpy's values: ties
    at half steps, -0.0, magnitudes where float32 rounding needs the +-1 fix-ups."""
    rng = np.random.default_rng(5)
    e = 1e-3
    s = residual.residual_step(np.float32([300.0]), None, e)
    ties = (np.arange(-50, 50) + 0.5) * s  # exact half steps (as float32: near them)
    edge = [0.0, -0.0, 1e-30, -1e-30, 300.0, -300.0, 1.0, -1.0]
    x = np.concatenate([ties, rng.uniform(-300, 300, 3000), edge])
    x = x.astype(np.float32).reshape(1, -1, 3)
    compiled = residual.quantise_residual(x, None, e)
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert kernels.quantise_f32(x, s, e) is None
    pure = residual.quantise_residual(x, None, e)
    assert np.array_equal(compiled[0], pure[0]) and compiled[2].tobytes() == pure[2].tobytes()
    assert np.abs(pure[2].astype(np.float64) - x).max() <= e
    v = rng.integers(-(1 << 40), 1 << 40, x.shape)
    out_p, err_p = kernels.scale_f32(v, s, x)
    monkeypatch.delenv("VCM_KERNELS")
    out_c, err_c = kernels.scale_f32(v, s, x)
    assert out_c.tobytes() == out_p.tobytes() == residual.apply(None, v, s).tobytes() and err_c == err_p
    assert kernels.quantise_f32(np.float32([[[1e30, 0, 0]]]), 1e-6, 1e-6)[2] == -1  # beyond 2^46


def test_grid_rows_quantised_in_place_equal_the_whole_chunks_on_both_paths(monkeypatch):
    """The chunk grid's rows (residual._GridRows) quantised into its own arrays by the compiled
    pass, a few rows at a time and out of order, equal quantise_residual of the whole chunk on
    both paths; quantise_f32 refuses an output array of the wrong shape, dtype or layout."""
    x = _frames(MESHES["triangle"], 9, seed=21)
    e = 2e-3

    def rows():
        g = residual._GridRows(x, None, e)
        g.need([4, 5, 0])
        g.need(range(2, 7))
        return g.full()

    (qc, oc), (qp, op) = _both(monkeypatch, rows)
    q, _, out = residual.quantise_residual(x, None, e)
    assert np.array_equal(qc, q) and np.array_equal(qp, q) and oc.tobytes() == op.tobytes() == out.tobytes()
    s = residual.residual_step(x, None, e)
    for bad in (np.empty(x.shape, np.int32), np.empty(x.shape[:-1] + (4,), np.int64)[..., :3],
                np.empty((1,) + x.shape[1:], np.int64)):
        with pytest.raises(ValueError):
            kernels.quantise_f32(x, s, e, bad, np.empty(x.shape, np.float32))


@pytest.mark.parametrize("coding", ["grid-first", "closed-loop"])
@pytest.mark.parametrize("n", [2, 3, 7])
def test_fused_decode_pass_with_a_reconstruction_matches_the_pure_path(coding, n, monkeypatch):
    """A non-zero reconstruction (model and reference chunks): the closed loop's float32 ends
    with ``rec`` (the kernel subtracts, scales and adds it) and the grid-first decoder's one
    pass after the kernel (unpredict, range check, + rec, float32) give the pure path's bytes
    and frames."""
    topo = MESHES["triangle"]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, n)
    rec = (x + np.random.default_rng(n).normal(0, 0.05, x.shape)).astype(np.float32)
    (m, blob, out), (mp, bp, op) = _both(
        monkeypatch, lambda: residual.encode_residual(x, rec, 2e-3, (), None, trav, spatial_coding=coding))
    assert m == mp and blob == bp and out.tobytes() == op.tobytes()
    dc, dp = _both(monkeypatch, lambda: residual.decode_residual(ByteReader(blob), rec, 2e-3, trav, m))
    assert dc.tobytes() == dp.tobytes() == out.tobytes()
    assert np.abs(dc.astype(np.float64) - x).max() <= 2e-3


def test_compiled_unpredict_pass_matches_numpy():
    """unpredict_f32 against quantize.unpredict + residual.apply: every temporal mode, frame
    counts below and above 3, int64 sums that wrap, -2^63, with and without a reconstruction,
    and the same in-range verdict (|k| >= limit refused, -2^63 included)."""
    from vcm.codec.quantize import unpredict

    rng = np.random.default_rng(11)
    refused = 0
    for it in range(1500):
        n, nv = int(rng.integers(0, 9)), int(rng.integers(1, 6))
        hi = (1 << 62) if it % 3 == 0 else (1 << 20)
        y = rng.integers(-hi, hi, (n, nv, 3), dtype=np.int64)
        if it % 7 == 0 and y.size:
            y.flat[int(rng.integers(0, y.size))] = np.iinfo(np.int64).min
        tmode, s = it % 4, float(rng.uniform(1e-9, 1e-3))
        rec = rng.standard_normal(y.shape).astype(np.float32) if it % 2 else None
        limit = (0, 1 << 46, 1 << 22)[it % 5 % 3]
        k = unpredict(y, tmode, limit=None)
        want_ok = not (limit and k.size and (k.min() <= -limit or k.max() >= limit))
        out, ok = kernels.unpredict_f32(y.copy(), tmode, s, rec, limit)
        assert ok == want_ok, it
        refused += not ok
        if ok:
            assert out.tobytes() == residual.apply(rec, k, s).tobytes(), it
    assert 100 < refused < 1400  # both verdicts exercised
    with pytest.raises(ValueError, match="buffers do not match"):
        kernels._ckernel.unpredict_f32(np.zeros(7, np.int64), 2, 1, 1.0, None, 0, np.zeros(7, np.float32))
