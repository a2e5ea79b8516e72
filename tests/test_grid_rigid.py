"""The rigid pose predictor on a grid-first block's grid (stream version 9, docs/format.md §3.3.9):
round trips within the bound, the compiled pass = numpy, the version rule, the trial (bytes never
grow), hostile blocks refused, and the spec reader decoding vcm's streams bit for bit."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from helpers import rigid_tube as _tube
from helpers import turned_poses as _poses
from test_security_streams import _rewrite_header

from vcm.codec import CodecParams, compress, lossless, lossless_rigid, open_stream, spatial, stream
from vcm.codec import residual as res
from vcm.codec.entropy import ByteReader
from vcm.errors import StreamError

_, TOPO = _tube()
X = _poses(_tube()[0])
E = 3e-4


def _code(x: np.ndarray = X, topo=TOPO, e: float = E, **kw) -> bytes:
    f = io.BytesIO()
    compress(x, None, f, CodecParams(max_error=e, **kw), topology=topo)
    return f.getvalue()


@pytest.fixture()
def pure(monkeypatch):
    """The numpy path of the rigid pass (the kernel stays compiled)."""
    monkeypatch.setattr(lossless_rigid, "_crigid", None)


def _block(x: np.ndarray = X, e: float = E) -> bytes:
    zero = np.broadcast_to(np.float32(0), x.shape)
    mode, blob, out = res.encode_residual(x, zero, e, (), traversal=spatial.traversal_for(TOPO))
    assert mode == res.RES_KGRID and blob[9] == lossless_rigid.GRID_RIGID
    assert np.abs(out.astype(np.float64) - x).max() <= e
    return blob


def _decode(blob: bytes, version: int | None = 9, shape=X.shape, e: float = E) -> np.ndarray:
    rec = np.broadcast_to(np.float32(0), shape)
    return res.decode_residual(ByteReader(blob), rec, e, spatial.traversal_for(TOPO), res.RES_KGRID,
                               stream_version=version)


@pytest.mark.parametrize("e", [1e-4, 1e-3, 1e-2])
def test_articulated_tube_round_trips_within_the_bound_as_version_9(e):
    data = _code(e=e)
    r = open_stream(data)
    assert r.header.version == 9 and r.info()["chunk_coding"] == {"kernel-grid (rigid)": 1}
    assert np.abs(r.read().astype(np.float64) - X).max() <= e


def test_compiled_pass_gives_the_same_bytes_and_frames(monkeypatch):
    if lossless_rigid._crigid is None or not hasattr(lossless_rigid._crigid, "grid_encode"):
        pytest.skip("vcm.codec.kernels._crigid (with the grid pass) is not built")
    data = _code()
    frames = open_stream(data).read()
    monkeypatch.setattr(lossless_rigid, "_crigid", None)
    assert _code() == data
    assert open_stream(data).read().tobytes() == frames.tobytes()


@pytest.mark.parametrize("window", [0, 1, 3])
def test_every_window_gives_the_grid_back(window, monkeypatch):
    rules = lossless_rigid.rules_for(spatial.traversal_for(TOPO))
    q, _ = res._GridRows(X, None, E).full()
    y = lossless_rigid.grid_residuals(q, rules, window)
    assert np.array_equal(lossless_rigid.grid_rebuild(y, rules, window, "t"), q)
    assert np.array_equal(lossless_rigid.grid_residuals(q, rules, window, np.array([2, 4])), y[[2, 4]])
    monkeypatch.setattr(lossless_rigid, "_crigid", None)
    assert np.array_equal(lossless_rigid.grid_residuals(q, rules, window), y)
    assert np.array_equal(lossless_rigid.grid_rebuild(y, rules, window, "t"), q)


def test_the_block_is_smaller_than_todays_and_kept_only_so(monkeypatch):
    blob = _block()
    zero = np.broadcast_to(np.float32(0), X.shape)
    trav = spatial.traversal_for(TOPO)
    monkeypatch.setattr(res, "_encode_grid_rigid", lambda *a: None)
    _, today, _ = res.encode_residual(X, zero, E, (), traversal=trav)
    assert len(blob) < len(today)
    monkeypatch.undo()
    # no motion: the delta's zero residuals win, no rigid block and the stream keeps version 4
    still = np.repeat(X[:1], 4, axis=0)
    s = open_stream(_code(still))
    assert s.header.version == 4 and "(rigid)" not in str(s.info()["chunk_coding"])
    # a stream written for a reader of version 8 never carries it
    _, old, _ = res.encode_residual(X, zero, E, (), traversal=trav, stream_version=8)
    assert old == today


def test_block_version_names_version_9():
    assert lossless.block_version(_block()) == 9
    assert lossless.block_version(bytes([4]) + bytes(8) + bytes([1, 0, 0])) == 0


def test_a_version_8_reader_refuses_version_9(monkeypatch):
    data = _code()
    monkeypatch.setattr(stream, "READABLE_VERSIONS", (1, 2, 3, 4, 5, 6, 7, 8))
    with pytest.raises(StreamError, match="unsupported stream version 9"):
        open_stream(data)


def test_a_version_8_header_over_a_rigid_grid_block_is_refused():
    with pytest.raises(StreamError, match="rigid grid-first"):
        open_stream(_rewrite_header(_code(), version=8)).read()


def _hostile(blob: bytes) -> dict[str, bytes]:
    """Forged variants of a rigid grid-first block (r, f64 s, τ, w0, w1, W, u32 size, data)."""

    def patch(offset: int, fmt: str, *values) -> bytes:
        b = bytearray(blob)
        struct.pack_into("<" + fmt, b, offset, *values)
        return bytes(b)

    (size,) = struct.unpack_from("<I", blob, 13)
    return {
        "tau 0x81": patch(9, "B", 0x81),
        "tau 0xff": patch(9, "B", 0xFF),
        "w1 2": patch(11, "B", 2),
        "w0 4": patch(10, "B", 4),
        "window 65": patch(12, "B", 65),
        "window 255": patch(12, "B", 255),
        "step 0": patch(1, "d", 0.0),
        "step over 2E": patch(1, "d", 3 * E),
        "size long": patch(13, "I", size + 1),
        "truncated": blob[:-3],
        "truncated head": blob[:12],
    }


@pytest.mark.parametrize("path", ["compiled", "pure"])
def test_hostile_rigid_grid_blocks_are_refused(path, monkeypatch):
    blob = _block()
    if path == "pure":
        monkeypatch.setattr(lossless_rigid, "_crigid", None)
    assert np.abs(_decode(blob).astype(np.float64) - X).max() <= E
    for case, bad in _hostile(blob).items():
        with pytest.raises(StreamError) as e:
            _decode(bad)
        assert "\n" not in str(e.value), case
    with pytest.raises(StreamError, match="rigid grid-first"):
        _decode(blob, version=8)
    with pytest.raises(StreamError, match="rigid grid-first"):  # over a base that is not zero
        res.decode_residual(ByteReader(blob), np.zeros(X.shape, np.float32), E, spatial.traversal_for(TOPO),
                            res.RES_KGRID, stream_version=9)


@pytest.mark.parametrize("path", ["compiled", "pure"])
def test_forged_residuals_past_the_grid_bound_are_refused(path, monkeypatch):
    if path == "pure":
        monkeypatch.setattr(lossless_rigid, "_crigid", None)
    rules = lossless_rigid.rules_for(spatial.traversal_for(TOPO))
    q, _ = res._GridRows(X, None, E).full()
    y = lossless_rigid.grid_residuals(q, rules, 0)
    for t, value in ((0, 1 << 46), (3, -(1 << 46)), (3, (1 << 46) - 1 - int(q[3, 7, 1]) + 10 ** 6)):
        bad = y.copy()
        bad[t, 7, 1] = value
        with pytest.raises(StreamError, match="out of range"):
            lossless_rigid.grid_rebuild(bad, rules, 0, "chunk")


def test_compiled_pass_checks_its_arguments():
    c = lossless_rigid._crigid
    if c is None or not hasattr(c, "grid_encode"):
        pytest.skip("vcm.codec.kernels._crigid (with the grid pass) is not built")
    rules = lossless_rigid.rules_for(spatial.traversal_for(TOPO))
    k = np.zeros(X.shape, np.int64)
    with pytest.raises(ValueError, match="window"):
        c.grid_encode(rules.ctables, k, k.copy(), 65)
    with pytest.raises(ValueError, match="frames"):
        c.grid_encode(rules.ctables, k, k.copy(), 0, np.array([0], np.int64))
    with pytest.raises(ValueError, match="out of range"):
        big = k.copy()
        big[0, 0, 0] = 1 << 46
        c.grid_encode(rules.ctables, big, k.copy(), 0)
    with pytest.raises(ValueError, match="shape"):
        c.grid_decode(rules.ctables, k, np.zeros(5, np.int64), 0)
    bad = list(rules.ctables)
    bad[0] = np.zeros_like(bad[0])  # not a permutation
    with pytest.raises(ValueError, match="tables"):
        c.grid_decode(tuple(bad), k, k.copy(), 0)


def test_spec_reader_decodes_version_9():
    from spec_reader import read_stream

    for e in (1e-4, 1e-2):
        data = _code(e=e)
        assert open_stream(data).header.version == 9
        assert read_stream(data)[0].tobytes() == open_stream(data).read().tobytes()


def test_spec_reader_decodes_a_two_chunk_stream_at_any_thread_count():
    from spec_reader import read_stream

    x, topo = _tube(9, 12, 6, seed=5)
    x = _poses(x)
    one = _code(x, topo, chunk_frames=4, threads=1)
    assert open_stream(one).header.version == 9
    assert _code(x, topo, chunk_frames=4, threads=2) == one
    assert read_stream(one)[0].tobytes() == open_stream(one).read().tobytes()


def test_smooth_motion_does_not_try_the_rigid_block(monkeypatch):
    """Frames the one before predicts well (an interpolated bend: the delta's proxy 0.34 of the
    frames' own) never build the rigid trial."""
    smooth = np.linspace(X[0], X[1], 8).astype(np.float32)
    monkeypatch.setattr(lossless_rigid, "rules_for", lambda *a, **k: pytest.fail("the rigid trial ran"))
    assert open_stream(_code(smooth)).header.version < 9
    # and the unrelated poses do try it (the gate lets them through)
    with pytest.raises(pytest.fail.Exception, match="the rigid trial ran"):
        _code()


def test_chunks_over_the_value_cap_do_not_try_the_rigid_block(monkeypatch):
    monkeypatch.setattr(res, "RIGID_GRID_MAX_VALUES", X.size - 1)
    monkeypatch.setattr(lossless_rigid, "rules_for", lambda *a, **k: pytest.fail("the rigid trial ran"))
    assert open_stream(_code()).header.version < 9
