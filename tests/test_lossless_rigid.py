"""The rigid pose predictor (stream version 8, docs/format.md §3.3.8): round trips bit for bit on a
synthetic articulated tube and the pose sets, the compiled pass = numpy, the version rule, and
hostile blocks refused (one line, exit 2 in the CLI)."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_user_error
from helpers import rigid_tube as _tube
from test_security_streams import _rewrite_header

from vcm.codec import CodecParams, compress, lossless, lossless_rigid, open_stream, spatial, stream
from vcm.codec import residual as res
from vcm.codec.entropy import ByteReader
from vcm.errors import StreamError
from vcm.formats import CellKind, Topology

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

X, TOPO = _tube()


def _code(x: np.ndarray, topo: Topology = TOPO, **kw) -> bytes:
    f = io.BytesIO()
    compress(x, None, f, CodecParams(max_error=0.0, **kw), topology=topo)
    return f.getvalue()


@pytest.fixture()
def pure(monkeypatch):
    """The numpy path of the rigid pass (the kernel stays compiled)."""
    monkeypatch.setattr(lossless_rigid, "_crigid", None)


def _block(x: np.ndarray = X, topo: Topology = TOPO) -> bytes:
    zero = np.broadcast_to(np.float32(0), x.shape)
    mode, blob, _ = res.encode_residual(x, zero, 0.0, traversal=spatial.traversal_for(topo))
    assert mode == res.RES_LOSSLESS and blob[4] & lossless.RIGID
    return blob


def _decode(blob: bytes, shape=X.shape, version: int = 8, topo: Topology = TOPO) -> np.ndarray:
    rec = np.broadcast_to(np.float32(0), shape)
    return res.decode_residual(ByteReader(blob), rec, 0.0, spatial.traversal_for(topo), res.RES_LOSSLESS,
                               stream_version=version)


def test_articulated_tube_round_trips_as_version_8(pure):
    data = _code(X)
    r = open_stream(data)
    assert r.header.version == 8 and r.header.version in stream.READABLE_VERSIONS
    assert r.read().tobytes() == X.tobytes()
    (name,) = r.info()["chunk_coding"]
    assert "rigid pose prediction (W " in name
    # the rigid block is smaller than today's lossless v2 block of the same chunk
    zero = np.broadcast_to(np.float32(0), X.shape)
    _, v2, _ = res.encode_residual(X, zero, 0.0, traversal=spatial.traversal_for(TOPO), stream_version=7)
    assert not v2[4] & lossless.RIGID and len(_block()) < len(v2)


def test_compiled_pass_gives_the_same_bytes_and_frames(monkeypatch):
    if lossless_rigid._crigid is None:
        pytest.skip("vcm.codec.kernels._crigid is not built")
    for x, topo in ((X, TOPO), _tube(9, 12, 6, seed=5)):
        compiled = _code(x, topo)
        assert open_stream(compiled).read().tobytes() == x.tobytes()
        with monkeypatch.context() as m:
            m.setattr(lossless_rigid, "_crigid", None)
            assert _code(x, topo) == compiled
            assert open_stream(compiled).read().tobytes() == x.tobytes()
        with monkeypatch.context() as m:
            m.setenv("VCM_KERNELS", "python")  # the documented switch forces the numpy pass too
            assert not lossless_rigid.compiled()


def test_rule_order_is_canonical_whichever_builder_listed_the_rules(monkeypatch):
    # The compiled and numpy traversal builders list a vertex's rules in different orders (the
    # kernel's integer sums do not see it); the rigid prediction's float sums run in the
    # format's order, so both traversals give one block.
    tri = TOPO.triangles()
    compiled = spatial.build_traversal(TOPO.n_vertices, spatial._unique_edges(TOPO), tri)
    monkeypatch.setenv("VCM_KERNELS", "python")
    numpy_built = spatial.build_traversal(TOPO.n_vertices, spatial._unique_edges(TOPO), tri)
    monkeypatch.delenv("VCM_KERNELS")
    a, b = lossless_rigid.rules_for(compiled), lossless_rigid.rules_for(numpy_built)
    for name in ("a", "b", "o", "r_owner", "m_nb", "m_owner"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.all(a.a < a.b)
    qs, k = lossless_rigid.binary_plan(X)
    ya = lossless_rigid.predict_residuals(X, k, qs, a, 16)
    assert np.array_equal(ya, lossless_rigid.predict_residuals(X, k, qs, b, 16))


@pytest.mark.parametrize("window", [1, 2, 0])
def test_every_window_round_trips(pure, window, monkeypatch):
    monkeypatch.setattr(lossless_rigid, "WINDOWS", (window,))
    blob = _block()
    assert blob[14] == window
    assert _decode(blob).tobytes() == X.tobytes()


def test_degenerate_triangles_and_vertices_without_rules_round_trip(pure):
    # coincident vertices (zero edges, zero normals: the delta fallback), a flat frame, and a
    # vertex with no triangle (no rules: the reference moved by its neighbours, or kept)
    x, topo = _tube(5)
    x = x.copy()
    x[2, 10] = x[2, 11]  # a zero edge in frame 2
    x[3, :, 2] = x[3, :, 2] * 0  # a flat frame: every normal along z only
    x[3, :, 2] += np.float32(0.25)
    x[4, 20:24] = x[4, 20]  # four coincident vertices
    lone = np.concatenate([x, x[:, :1] + np.float32(5)], axis=1)  # an isolated vertex, no cells
    topo2 = Topology(topo.n_vertices + 1, CellKind.TRIANGLE, topo.cells)
    for xx, tt in ((x, topo), (lone, topo2)):
        zero = np.broadcast_to(np.float32(0), xx.shape)
        trav = spatial.traversal_for(tt)
        mode, blob, _ = res.encode_residual(xx, zero, 0.0, traversal=trav)
        if not blob[4] & lossless.RIGID:  # force the rigid block: the fallbacks are what is tested
            plan = lossless_rigid.binary_plan(xx)
            assert plan is not None
            blob = _forced_block(xx, tt)
        assert _decode(blob, xx.shape, topo=tt).tobytes() == xx.tobytes()


def _forced_block(x: np.ndarray, topo: Topology, window: int = 3) -> bytes:
    from vcm.codec import kernels

    trav = spatial.traversal_for(topo)
    qs, k = lossless_rigid.binary_plan(x)
    field = lossless_rigid.predict_residuals(x, k, qs, lossless_rigid.rules_for(trav), window)
    data = kernels.encode_grid(field, trav.tables, 0, 3, split=True)
    maps = [(lossless.MAP_BINARY, q + lossless.Q_BIAS, 0) for q in qs]
    return (struct.pack("<BBBBB", res.RES_LOSSLESS, 1, 0, 3, 1 | lossless.MAPPED | lossless.RIGID)
            + lossless.pack_maps(maps) + struct.pack("<BI", window, len(data)) + data
            + lossless_rigid.pack_remainders(x, k, qs, trav.tables.order.astype(np.int64)))


def test_streams_without_a_rigid_block_keep_their_version():
    still = np.repeat(X[:1], 4, axis=0)  # no motion: the delta's zero residuals win
    assert open_stream(_code(still)).header.version < 8
    flat = X.copy()
    flat[..., 2] = 0  # an axis of zeros has no binade: no rigid block
    assert open_stream(_code(flat)).header.version <= 6


def test_a_version_7_reader_refuses_version_8(monkeypatch):
    data = _code(X)
    monkeypatch.setattr(stream, "READABLE_VERSIONS", (1, 2, 3, 4, 5, 6, 7))
    with pytest.raises(StreamError, match="unsupported stream version 8"):
        open_stream(data)


def test_a_version_7_header_over_a_rigid_block_is_refused():
    data = _code(X)
    with pytest.raises(StreamError, match="rigid"):
        open_stream(_rewrite_header(data, version=7)).read()


def _hostile(blob: bytes) -> dict[str, bytes]:
    """Forged variants of a rigid block, by what a reader must say."""
    (size,) = struct.unpack_from("<I", blob, 15)
    rpos = 19 + size

    def patch(offset: int, fmt: str, *values) -> bytes:
        b = bytearray(blob)
        struct.pack_into("<" + fmt, b, offset, *values)
        return bytes(b)

    return {
        "window 65": patch(14, "B", 65),
        "window 255": patch(14, "B", 255),
        "sigma with FLOAT": patch(4, "B", 1 | 2 | 4 | 8),
        "sigma without MAPPED": patch(4, "B", 1 | 8),
        "sigma without spatial": patch(4, "B", 2 | 8),
        "tau 2": patch(1, "B", 2),
        "w1 2": patch(3, "B", 2),
        "a non-binary axis": patch(5, "BBb", 1, 6, 0),
        "remainder length": patch(rpos, "I", struct.unpack_from("<I", blob, rpos)[0] - 1),
        "remainder length long": patch(rpos, "I", struct.unpack_from("<I", blob, rpos)[0] + 1) + b"\0",
        "padding": patch(len(blob) - 1, "B", blob[-1] | 1) if blob[-1] & 1 == 0 else patch(
            len(blob) - 1, "B", blob[-1] ^ 1),
        "truncated": blob[:-3],
        "truncated data": blob[: 19 + size // 2],
    }


def test_hostile_rigid_blocks_are_refused(pure):
    blob = _block()
    assert _decode(blob).tobytes() == X.tobytes()
    for case, bad in _hostile(blob).items():
        with pytest.raises(StreamError) as e:
            _decode(bad)
        assert "\n" not in str(e.value), case
    with pytest.raises(StreamError, match="rigid"):
        _decode(blob, version=7)


def test_hostile_rigid_blocks_compiled():
    if lossless_rigid._crigid is None:
        pytest.skip("vcm.codec.kernels._crigid is not built")
    blob = _block()
    for case, bad in _hostile(blob).items():
        with pytest.raises(StreamError) as e:
            _decode(bad)
        assert "\n" not in str(e.value), case


def test_forged_residuals_are_refused_before_use():
    # a residual that takes k past 2^24, and one that makes a k = 0 value's pattern a NaN
    from vcm.codec import kernels

    trav = spatial.traversal_for(TOPO)
    qs, k = lossless_rigid.binary_plan(X)
    rules = lossless_rigid.rules_for(trav)
    field = lossless_rigid.predict_residuals(X, k, qs, rules, 16)
    maps = [(lossless.MAP_BINARY, q + lossless.Q_BIAS, 0) for q in qs]
    for t, value in ((0, 1 << 24), (2, 1 << 40), (3, -(1 << 26))):
        f = field.copy()
        f[t, 5, 1] = value
        data = kernels.encode_grid(f, trav.tables, 0, 3, split=True)
        blob = (struct.pack("<BBBBB", res.RES_LOSSLESS, 1, 0, 3, 11) + lossless.pack_maps(maps)
                + struct.pack("<BI", 16, len(data)) + data
                + lossless_rigid.pack_remainders(X, k, qs, trav.tables.order.astype(np.int64)))
        for crigid in (lossless_rigid._crigid, None):
            saved = lossless_rigid._crigid
            lossless_rigid._crigid = crigid
            try:
                with pytest.raises(StreamError, match="out of range|remainder"):
                    _decode(blob)
            finally:
                lossless_rigid._crigid = saved


def _rebuild_with(data: bytes, change) -> bytes:
    """``data`` with its first chunk's payload changed by ``change`` and the record's CRC fixed."""
    r = open_stream(data)
    e = r.chunk_index[0]
    b = bytearray(data)
    change(b, e.offset + 21)  # the residual block after the kind byte
    head = zlib.crc32(bytes(b[e.offset + 4 : e.offset + 16]))
    crc = zlib.crc32(bytes(b[e.offset + 20 : e.offset + e.size]), head)
    struct.pack_into("<I", b, e.offset + 16, crc)
    return bytes(b)


def test_hostile_rigid_streams_one_line_in_the_cli(tmp_path: Path):
    data = _code(X)
    cases = {
        "window": lambda b, p: b.__setitem__(p + 14, 200),
        "sigma": lambda b, p: b.__setitem__(p + 4, 1 | 8),
        "remainder": lambda b, p: struct.pack_into("<I", b, p + 19 + struct.unpack_from("<I", b, p + 15)[0], 1),
    }
    for k, change in enumerate(cases.values()):
        p = tmp_path / f"h{k}.vcm"
        p.write_bytes(_rebuild_with(data, change))
        assert_user_error(["decompress", p, "-o", tmp_path / f"out{k}"], str(p))
    p = tmp_path / "v7.vcm"
    p.write_bytes(_rewrite_header(data, version=7))
    assert_user_error(["decompress", p, "-o", tmp_path / "out-v7"], "rigid")


def test_spec_reader_decodes_version_8():
    from spec_reader import read_stream

    data = _code(X)
    assert read_stream(data)[0].tobytes() == X.tobytes()


POSES = {"horse-poses": 53.7, "cat-poses": 55.6, "lion-poses": 56.8}  # 0.85 x the best of fpzip, pcodec


@pytest.mark.slow
@pytest.mark.parametrize("name", list(POSES))
def test_pose_sets_round_trip_under_the_target(name):
    folder = DATA / name
    if not folder.exists():
        pytest.skip(f"{folder} not present (the shared pose sets)")
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_rate_breakdown import _read

    seq = _read(name)
    x = np.ascontiguousarray(seq.positions, np.float32)
    data = _code(x, seq.topology)
    r = open_stream(data)
    assert r.header.version == 8 and r.read().tobytes() == x.tobytes()
    bpvf = 8 * len(data) / (x.shape[0] * x.shape[1])
    assert bpvf < POSES[name], bpvf


def test_compiled_pass_checks_its_tables_and_lengths():
    if lossless_rigid._crigid is None:
        pytest.skip("vcm.codec.kernels._crigid is not built")
    rules = lossless_rigid.rules_for(spatial.traversal_for(TOPO))
    qs, k = lossless_rigid.binary_plan(X)
    y = lossless_rigid.predict_residuals(X, k, qs, rules, 16)
    out = np.empty(X.shape, np.float32)
    order, mptr, midx, pptr, pidx = rules.ctables
    late = pidx.copy()
    late[0] = order[-1]  # a rule vertex decoded after its vertex
    bad_order = order.copy()
    bad_order[0] = bad_order[1]  # not a permutation
    for tables in ((order, mptr, midx, pptr, late), (bad_order, mptr, midx, pptr, pidx),
                   (order, mptr[:-1], midx, pptr, pidx), (order, mptr, midx, pptr, pidx[:-1])):
        with pytest.raises(ValueError, match="tables"):
            lossless_rigid._crigid.decode(tables, y, b"", out, tuple(qs), 16)
    with pytest.raises(ValueError):
        lossless_rigid._crigid.decode(rules.ctables, y[:, :-1], b"", out, tuple(qs), 16)  # lengths differ
    with pytest.raises(ValueError, match="window"):
        lossless_rigid._crigid.decode(rules.ctables, y, b"", out, tuple(qs), 65)
    with pytest.raises(ValueError, match="exponent"):
        lossless_rigid._crigid.decode(rules.ctables, y, b"", out, (0, 0, 105), 16)
    with pytest.raises(ValueError, match="remainder"):
        lossless_rigid._crigid.decode(rules.ctables, y, b"\0" * 10, out, tuple(qs), 16)  # bits end early


def test_sampled_rows_equal_the_whole_field(monkeypatch):
    rules = lossless_rigid.rules_for(spatial.traversal_for(TOPO))
    qs, k = lossless_rigid.binary_plan(X)
    frames = np.array([1, 3, 5])
    paths = [lossless_rigid._crigid, None] if lossless_rigid._crigid is not None else [None]
    for crigid in paths:
        monkeypatch.setattr(lossless_rigid, "_crigid", crigid)
        whole = lossless_rigid.predict_residuals(X, k, qs, rules, 16)
        assert np.array_equal(lossless_rigid.predict_residuals(X, k, qs, rules, 16, frames), whole[frames])


def test_same_bytes_at_any_thread_count():
    x, topo = _tube(9, 12, 6, seed=5)
    one = _code(x, topo, chunk_frames=4, threads=1)
    assert open_stream(one).header.version == 8
    assert _code(x, topo, chunk_frames=4, threads=2) == one
