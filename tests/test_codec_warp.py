"""Warp chunks (stream version 7, docs/format.md 3.3.7): a base made of the decoded frame
before each frame, moved by blended per-segment affine maps; round trips within the bound,
the same bytes on every path, and hostile warp fields refused."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from helpers import grid_topology

from vcm.codec import CodecParams, compress, open_stream, spatial, warp
from vcm.codec.chunk import (
    KIND_REFERENCE,
    REF_HELD,
    RES_SHIFT,
    ChunkLayout,
    Reference,
    code_chunk,
    code_warp_chunk,
    decode_chunk,
)
from vcm.codec.entropy import encode_ints
from vcm.codec.residual import RES_KGRID
from vcm.errors import StreamError

NX, NY = 60, 16
E = 1e-3


@pytest.fixture(scope="module")
def topo():
    return grid_topology(NX, NY)


def articulated(n_frames: int, seed: int = 0) -> np.ndarray:
    """A bumpy tube [T, NX*NY, 3] (the grid rolled up, its vertices jittered: an irregular,
    curved mesh) bent at two joints by large random angles each frame (poses)."""
    rng = np.random.default_rng(seed)
    u, a = np.meshgrid(np.linspace(0, 3, NX), np.linspace(0, 2 * np.pi, NY, endpoint=False), indexing="ij")
    u = u + rng.uniform(-0.03, 0.03, u.shape)
    a = a + rng.uniform(-0.2, 0.2, a.shape)
    r = 0.2 + 0.03 * np.sin(7 * u) + rng.uniform(0, 0.02, u.shape)
    rest = np.stack([u.reshape(-1), (r * np.cos(a)).reshape(-1), (r * np.sin(a)).reshape(-1)], 1)
    frames = []
    for _ in range(n_frames):
        p = rest.copy()
        for joint in (1.0, 2.0):
            ang = rng.uniform(-0.9, 0.9, 2)
            (c, s), (c2, s2) = np.cos(ang), np.sin(ang)
            # A smooth joint: the bend ramps in over 0.2 units around it.
            f = np.clip((rest[:, 0] - joint + 0.1) / 0.2, 0, 1)[:, None]
            rel = p - [joint, 0, 0]
            rot = np.stack([rel[:, 0], rel[:, 1] * c2 - rel[:, 2] * s2, rel[:, 1] * s2 + rel[:, 2] * c2], 1)
            rot = np.stack([rot[:, 0] * c - rot[:, 1] * s, rot[:, 0] * s + rot[:, 1] * c, rot[:, 2]], 1)
            p = (1 - f) * p + f * (rot + [joint, 0, 0])
        frames.append(p + rng.normal(0, 1e-4, p.shape))
    return np.asarray(frames, np.float32)


def _stream(x, topo, **kw) -> bytes:
    f = io.BytesIO()
    compress(x, None, f, CodecParams(**kw), topology=topo)
    return f.getvalue()


def handmade(x: np.ndarray, topo, max_error: float = E) -> bytes:
    """A version-7 stream cut by hand: frame 0 a key chunk, the rest one warp chunk (whether
    or not the encoder would keep it)."""
    from vcm.codec.model import NO_MODEL_HASH
    from vcm.codec.stream import ENTROPY_CONSTRICTION_ANS, FLAG_BOUNDED, StreamHeader, StreamWriter
    from vcm.codec.topology_section import encode_topology

    trav = spatial.traversal_for(topo)
    header = StreamHeader(7, FLAG_BOUNDED, topo.hash_bytes(), NO_MODEL_HASH, 0, topo.n_vertices, (0, 0),
                          len(x), 0, "auto", ENTROPY_CONSTRICTION_ANS, max_error, None, np.ones(0, np.float32))
    f = io.BytesIO()
    w = StreamWriter(f, header, None, encode_topology(topo))
    key = code_chunk(x[:1], None, None, np.ones(0), (), max_error, traversal=trav)
    w.write_chunk(0, 1, key.payload)
    ch = code_warp_chunk(x[1:], key.positions[0], max_error, trav)
    w.write_chunk(1, len(x) - 1, ch.payload)
    w.finish()
    return f.getvalue()


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    return articulated(10)


def test_warp_chunks_round_trip(poses, topo):
    data = handmade(poses, topo)
    s = open_stream(data)
    assert s.header.version == 7
    assert s.info()["chunk_coding"].get("warp+kernel-loop", 0) + s.info()["chunk_coding"].get(
        "warp+kernel-grid", 0) == 1
    assert s.reference(1) == Reference(REF_HELD)
    assert s.info()["reference_chunks"] == 1
    y = s.read()
    assert np.abs(y.astype(np.float64) - poses).max() <= E
    # A range read inside the warp chunk decodes from its key chunk on, to the same frames.
    part = open_stream(data)
    np.testing.assert_array_equal(part.read(start=6, stop=8), y[6:8])
    assert part.chunks_read == [0, 1]
    np.testing.assert_array_equal(open_stream(data).read(threads=2), y)


def test_same_bytes_on_the_pure_python_kernels(poses, topo, monkeypatch):
    compiled = handmade(poses[:4], topo)
    frames = open_stream(compiled).read()
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert handmade(poses[:4], topo) == compiled
    np.testing.assert_array_equal(open_stream(compiled).read(), frames)


def _warp_kept(s) -> bool:
    """Whether stream ``s`` keeps a warp chunk (its version is then 7, or 9 with rigid grid-first
    blocks beside it: the version alone no longer says)."""
    return any(k.startswith("warp+") for k in s.info()["chunk_coding"])


def test_auto_keeps_one_chunk_where_warp_does_not_pay(poses, topo):
    # The tube's rigid bends are affine fields the neighbour predictor already takes: the warp
    # plan codes larger there, and the encoder keeps no warp chunk (version 4, or 9 where the
    # rigid grid-first block of docs/format.md 3.3.9 takes the bends).
    for refs in ("auto", "warp"):
        s = open_stream(_stream(poses, topo, max_error=E, references=refs))
        assert s.header.version in (4, 9) and not _warp_kept(s)
    still = np.repeat(poses[:1], 6, axis=0)
    assert open_stream(_stream(still, topo, max_error=E)).header.version == 4


def test_groups_stop_trying_warp_after_it_lost(topo, monkeypatch):
    # Ten 4-frame groups of the tube, where the warp plan codes larger: groups 0 and 1 try it
    # (nothing earlier to read), lose, and the groups reading their outcome (two later) skip
    # it for three groups each, so only groups 0, 1, 8 and 9 code a warp chunk (was all ten).
    from vcm.codec import encoder

    x = articulated(40, seed=3)
    calls = []

    def counting(block, *args, **kwargs):
        calls.append(len(block))
        return code_warp_chunk(block, *args, **kwargs)

    monkeypatch.setattr(encoder, "code_warp_chunk", counting)
    data = _stream(x, topo, max_error=E, references="warp", chunk_frames=4, threads=1)
    assert not _warp_kept(open_stream(data))  # never kept
    assert calls == [3] * 4
    calls.clear()
    assert _stream(x, topo, max_error=E, references="warp", chunk_frames=4, threads=2) == data
    assert len(calls) == 4


def test_the_warp_plan_stops_at_its_budget(poses, topo):
    trav = spatial.traversal_for(topo)
    adj = warp.adjacency(trav)
    body = warp.encode_warp(poses[1:], poses[0], E, trav, adj)[0]
    with pytest.raises(warp.OverBudget):
        warp.encode_warp(poses[1:], poses[0], E, trav, adj, warp.WarpParams(budget=len(body) // 2))
    # A budget the body stays under changes nothing.
    assert warp.encode_warp(poses[1:], poses[0], E, trav, adj, warp.WarpParams(budget=len(body) + 1))[0] == body


def _lion():
    from helpers import shared_path

    from vcm.formats import read_sequence

    return read_sequence([shared_path("lion-poses", "frames.tar.xz")])


def test_real_poses_code_smaller_with_warp_chunks():
    seq = _lion()
    x = np.ascontiguousarray(seq.positions, np.float32)
    e = 4.8e-4  # Draco-11's bound on this set (docs/bench/rate-tables.md)
    off = _stream(x, seq.topology, max_error=e, references="off")
    data = _stream(x, seq.topology, max_error=e, threads=1, warp=True)
    assert _stream(x, seq.topology, max_error=e, threads=2, warp=True) == data
    s = open_stream(data)
    assert s.header.version in (7, 9) and _warp_kept(s)
    # Smaller than without references, though by less than the 10 % of version 7 alone: since
    # version 9 the rigid grid-first block takes most of the gain on both sides (69,116 B
    # without references, 66,891 with warp chunks; 0.7.0: warp more than 10 % smaller).
    assert len(data) < len(off)
    assert np.abs(s.read().astype(np.float64) - x).max() <= e


def test_auto_tries_warp_only_when_asked(monkeypatch):
    # Warp chunks cost 10-15x the encode CPU where kept (docs/bench/rate.md "Warp's cost"):
    # the default "auto" never runs their gate; warp=True does, and the CLI's --warp asks.
    from vcm.codec import encoder

    seq = _lion()
    x = np.ascontiguousarray(seq.positions[:4], np.float32)
    ran = []
    real = warp.gate_costs
    monkeypatch.setattr(warp, "gate_costs", lambda *a, **k: ran.append(1) or real(*a, **k))
    assert not _warp_kept(open_stream(_stream(x, seq.topology, max_error=4.8e-4)))
    assert not ran
    _stream(x, seq.topology, max_error=4.8e-4, warp=True)
    assert ran
    assert encoder.WARP_MAX_BOUND > 0


def test_cli_warp_flag_writes_warp_chunks(tmp_path):
    from helpers import run, shared_path

    src = shared_path("lion-poses", "frames.tar.xz")
    for flags, name in (([], "plain.vcm"), (["--warp"], "warp.vcm")):
        code, out, err = run("compress", src, "-o", tmp_path / name, *flags)
        assert code == 0, (out, err)
    assert not _warp_kept(open_stream(str(tmp_path / "plain.vcm")))
    assert _warp_kept(open_stream(str(tmp_path / "warp.vcm")))


def test_auto_skips_the_warp_trial_on_large_meshes(monkeypatch):
    from vcm.codec import encoder

    seq = _lion()
    x = np.ascontiguousarray(seq.positions[:4], np.float32)
    monkeypatch.setattr(encoder, "WARP_MAX_VERTICES", seq.topology.n_vertices - 1)
    monkeypatch.setattr(warp, "gate_costs", lambda *a, **k: pytest.fail("the gate ran"))
    assert not _warp_kept(open_stream(_stream(x, seq.topology, max_error=4.8e-4, warp=True)))


def test_apply_blend_is_elementwise_and_weights_are_integers(topo):
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 3, topo.n_vertices).astype(np.uint8)
    adj = warp.graph_from_edges(topo.n_vertices, topo.edges())
    trav = spatial.traversal_for(topo)
    g = warp.adjacency(trav)  # the traversal's graph is the mesh's
    np.testing.assert_array_equal(g.ptr, adj.ptr)
    np.testing.assert_array_equal(g.idx, adj.idx)
    w = warp.blend_weights(labels, 3, adj, 4)
    assert w.dtype == np.int64 and w.min() >= 0 and (w.sum(1) > 0).all()
    x = rng.normal(size=(topo.n_vertices, 3)).astype(np.float32)
    t = np.tile(np.concatenate([np.eye(3), np.zeros((3, 1))], 1), (3, 1, 1))
    # Identity maps give the frame back (to float32 rounding of the mean of equal values).
    np.testing.assert_allclose(warp.apply_blend(x, w, np.zeros(3), t), x, atol=1e-6)
    # One vertex's base depends on its own weights only: permuting vertices permutes the output.
    perm = rng.permutation(topo.n_vertices)
    t[1, :, 3] = [0.5, -0.25, 0.125]
    np.testing.assert_array_equal(warp.apply_blend(x[perm], w[perm], np.ones(3), t),
                                  warp.apply_blend(x, w, np.ones(3), t)[perm])


# ----------------------------------------------------------------------------- hostile fields
def _layout(topo, version: int = 7) -> ChunkLayout:
    return ChunkLayout(version, topo.n_vertices, (0, 0), np.ones(0, np.float32), True, E, None)


def _warp_payload(x, topo, k=3, passes=2, pred=0, centre=(0.0, 0.0, 0.0), steps=(1e-3, 1e-3),
                  labels=None, runs=None, q=None, n=None) -> bytes:
    """A warp chunk payload for frames ``x`` built field by field (whatever the fields say)."""
    from vcm.codec import residual as res

    V = topo.n_vertices
    labels = np.zeros(V, np.int64) if labels is None else np.asarray(labels, np.int64)
    n = len(x) if n is None else n
    if runs is None:
        cut = np.flatnonzero(np.diff(labels)) + 1
        starts = np.concatenate([[0], cut])
        lengths = np.diff(np.concatenate([starts, [V]]))
        runs = (labels[starts], lengths - 1)
    q = np.zeros((n, k, warp.N_PARAMS), np.int64) if q is None else q
    body = struct.pack("<BBB3ddd", k, passes, pred, *centre, *steps)
    body += struct.pack("<I", len(runs[0])) + encode_ints(runs[0]) + encode_ints(runs[1])
    body += encode_ints(q, np.broadcast_to(np.arange(warp.N_PARAMS), q.shape), warp.N_PARAMS)
    trav = spatial.traversal_for(topo)
    prev = x[0] * 0
    for t in range(len(x)):
        _, blob, out = res.encode_residual(x[t : t + 1], prev[None], E, (), None, trav,
                                           spatial_coding="grid-first", stream_version=7)
        body += blob
        prev = out[0]
    kind = KIND_REFERENCE | warp.KIND_WARP | ((RES_KGRID + 1) << RES_SHIFT)
    return bytes([kind, REF_HELD]) + body


def _decode(payload, topo, x0, n, version=7):
    trav = spatial.traversal_for(topo)
    return decode_chunk(payload, _layout(topo, version), 1, n, None, trav, first=1,
                        history=lambda idx: np.broadcast_to(x0, (len(idx),) + x0.shape))


def test_handmade_warp_payload_decodes(poses, topo):
    x = poses[1:3]
    out = _decode(_warp_payload(x, topo), topo, np.zeros_like(poses[0]), 2)
    assert np.abs(out.astype(np.float64) - x).max() <= E


@pytest.mark.parametrize("fields, needle", [
    ({"k": 0}, "segments"),
    ({"k": 65}, "segments"),
    ({"passes": 33}, "warp header"),
    ({"pred": 2}, "warp header"),
    ({"centre": (np.nan, 0.0, 0.0)}, "non-finite"),
    ({"steps": (np.inf, 1e-3)}, "non-finite"),
    ({"steps": (0.0, 1e-3)}, "non-finite"),
    ({"steps": (1e-3, -1.0)}, "non-finite"),
    ({"runs": (np.array([0, 5]), np.array([9, NX * NY - 11]))}, "label out of range"),
    ({"runs": (np.array([0, 1]), np.array([9, 9]))}, "do not cover"),
    ({"q": np.full((2, 3, 12), (1 << 30) + 1)}, "out of range"),
    ({"q": np.full((2, 3, 12), 1 << 29), "steps": (1e300, 1e300)}, "out of range"),
])
def test_hostile_warp_fields_are_refused(poses, topo, fields, needle):
    payload = _warp_payload(poses[1:3], topo, **fields)
    with pytest.raises(StreamError, match=needle):
        _decode(payload, topo, poses[0], 2)


def test_warp_chunks_only_in_version_7_and_only_held(poses, topo):
    payload = _warp_payload(poses[1:3], topo)
    with pytest.raises(StreamError, match="unknown coding"):
        _decode(payload, topo, poses[0], 2, version=5)
    lag = payload[:1] + struct.pack("<BH", 2, 4) + payload[2:]
    with pytest.raises(StreamError, match="frame before it"):
        _decode(lag, topo, poses[0], 2)
    with pytest.raises(StreamError):
        _decode(payload[:-3], topo, poses[0], 2)  # truncated
    with pytest.raises(StreamError, match="trailing"):
        _decode(payload + b"\0", topo, poses[0], 2)
    loop = bytes([payload[0] + (1 << RES_SHIFT)]) + payload[1:]  # announces mode 5, the block is 4
    with pytest.raises(StreamError, match="residual block has mode"):
        _decode(loop, topo, poses[0], 2)


def test_spec_reader_decodes_warp_chunks_bit_for_bit(poses, topo):
    from spec_reader import read_stream

    data = handmade(poses[:5], topo)
    y = open_stream(data).read()
    z = read_stream(data)[0]
    assert read_stream.modes[-1] == "warp"
    np.testing.assert_array_equal(z, y)
