"""Fuzz the ``.vcm`` stream reader with mutated small streams, or the compiled kernel directly.

Seeds (:func:`seeds`): a model-free stream (kernel closed-loop chunks), a lossless one, one made
with a PCA model (latent chunks); version 6's lossless v2 kinds (fixed and digits grids, an
exception list, binary grids with remainder bits, float-domain prediction); version 7 streams
with a warp chunk of each first-frame mode; a version 8 stream with a rigid pose block (a bent
tube's poses); topology sections of methods 3, 4 and 5 (forced: the writer keeps version 2's
coding on these small meshes). Each input is a seed with one mutation:

- ``truncate``: cut at a random offset;
- ``flip``: 1-8 random bits flipped anywhere (mostly stopped by the CRCs);
- ``header``: one header field set to an edge value with the header CRC recomputed, so the
  checks behind the CRC (caps, counts, flags) are reached; the version among 1-8, so a
  version-6 or -7 feature meets an older header;
- ``chunk``: bits flipped inside one chunk payload with the chunk CRC recomputed, so the
  entropy decoder, the traversal and the residual checks see hostile bytes;
- ``topology``: bits flipped inside the topology section with its CRC recomputed (the
  compiled method 3-5 decoders see hostile bytes);
- ``field``: one field of a warp chunk (K, P, pi, centre, the steps, R, label runs and lengths,
  transform integers, blends that overflow, the residual blocks' modes and order, the kind and
  reference bytes) or of a lossless block (sigma, a rigid block's window W, the grid records'
  kind/a/b, the exception list's count X, positions and values, the remainder bits' length R,
  padding and bytes, tau and the weights, the kernel data's length) set to an edge value, the
  chunk re-serialised
  with valid CRCs, index and trailer (:func:`rebuild`).

Every input is opened and fully decoded. The outcome must be a clean ``VcmError`` or a decode
whose frames are finite and of the right shape (a mutation the checks cannot see must not
crash). Anything else is a failure: another exception type, a decode past the time limit, or a
tracemalloc peak over the cap.

Run: ``python benchmarks/fuzz_streams.py --seconds 120`` (or ``--inputs N``); prints inputs
tried, accepted, refused and failed per kind and per seed, the largest memory peak and the
slowest input. ``--cli N``: N inputs through ``vcm info`` and ``vcm decompress bad.vcm -o
out.npz`` (in-process, every 10th as a subprocess): exit 0, or exit 2 with one line and no
traceback, no ``out.npz`` and nothing else left after a refusal.

``--kernel N``: N inputs straight into the compiled decoder (``_ckernel.code_chunk``), which
is fast enough for 10^5 and more: range-coded blocks of four small meshes and one that
decodes on three threads (grid-first, closed-loop, lossless-sized values; version 3's one
stream and version 4's three substreams) with bits flipped, truncated, extended, replaced by
random bytes, with random weights, frame counts, fine-grid factors, substream lengths, the
other version's layout, one or three threads; closed-loop blocks also into the float32 output
(the ``unit`` argument), half of those over a base reconstruction (``rec``); decoded grid-first
blocks through ``unpredict_f32`` (random temporal mode, step, reconstruction and frame count).
Each must decode to values within the kernel's cap (2^50; finite float32) or raise
``ValueError``; a crash kills the process and a hang is stopped by a watchdog (faulthandler,
which also fires inside C code) after 20 s. Run it
under AddressSanitizer with an ``-fsanitize=address`` build of the extension (docs/security.md).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import platform
import random
import signal
import struct
import sys
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import grid_faces, rigid_tube, turned_poses, wave_sequence  # noqa: E402

from vcm.codec import CallableModel, CodecParams, compress, open_stream  # noqa: E402
from vcm.codec.pca import PCAModel  # noqa: E402
from vcm.errors import VcmError  # noqa: E402
from vcm.formats import CellKind, Topology  # noqa: E402

KINDS = ("truncate", "flip", "header", "chunk", "topology", "field")
EDGES = (0, 1, 2, 3, 2**16, 2**24, 2**31 - 1, 2**32 - 1)
MEMORY_CAP_MB = 256


class Hang(Exception):
    pass


def _exported(x: np.ndarray, fmt: str) -> np.ndarray:
    """float32 values as an exporter writes and a reader parses them (``"%.6f"``, ``"%g"``)."""
    return np.array([float(fmt % v) for v in x.reshape(-1)], np.float32).reshape(x.shape)


def _motion(n_frames: int, n_vertices: int) -> np.ndarray:
    """Smooth float64 trajectories [T, V, 3] of both signs (lossless v2's grids and prediction)."""
    rng = np.random.default_rng(0)
    u = np.linspace(-1, 1, n_vertices)
    t = np.arange(n_frames)[:, None]
    x = np.stack([u + 0.01 * np.sin(0.3 * t + u), np.cos(2 * u + 0.1 * t), 0.5 * u * np.cos(0.2 * t)], -1)
    return x + rng.normal(0, 1e-3, (1, n_vertices, 3))


@contextlib.contextmanager
def _topology_method(method: int):
    """The writer's topology section forced to adaptive ``method`` (the writer keeps the smallest
    coding, which for these small meshes is often version 2's)."""
    from vcm.codec import encoder, topology_section
    from vcm.codec.memo import BoundedMemo

    def forced(topology: Topology) -> bytes:
        return topology_section.encode_topology_methods(topology, every=True)[
            "adaptive" if method == topology_section.METHOD_ADAPTIVE_AGE else f"adaptive{method}"]

    saved, memo = encoder.encode_topology, encoder._TOPOLOGY_MEMO
    encoder.encode_topology = forced
    encoder._TOPOLOGY_MEMO = BoundedMemo(8, 1 << 24, encoder.TOPOLOGY_MEMO_MAX_BYTES, len)
    try:
        yield
    finally:
        encoder.encode_topology = saved
        encoder._TOPOLOGY_MEMO = memo


def _tube(n_frames: int, nx: int = 20, ny: int = 8) -> tuple[np.ndarray, Topology]:
    """A jittered tube bent at two joints by random angles each frame (poses), and its mesh."""
    rng = np.random.default_rng(3)
    u, a = np.meshgrid(np.linspace(0, 3, nx), np.linspace(0, 2 * np.pi, ny, endpoint=False), indexing="ij")
    u, a = u + rng.uniform(-0.03, 0.03, u.shape), a + rng.uniform(-0.2, 0.2, a.shape)
    r = 0.2 + 0.03 * np.sin(7 * u)
    rest = np.stack([u.reshape(-1), (r * np.cos(a)).reshape(-1), (r * np.sin(a)).reshape(-1)], 1)
    frames = []
    for _ in range(n_frames):
        p = rest.copy()
        for joint in (1.0, 2.0):
            c, s = np.cos(rng.uniform(-0.9, 0.9)), np.sin(rng.uniform(-0.9, 0.9))
            f = np.clip((rest[:, 0] - joint + 0.1) / 0.2, 0, 1)[:, None]
            rel = p - [joint, 0, 0]
            rot = np.stack([rel[:, 0] * c - rel[:, 1] * s, rel[:, 0] * s + rel[:, 1] * c, rel[:, 2]], 1)
            p = (1 - f) * p + f * (rot + [joint, 0, 0])
        frames.append(p + rng.normal(0, 1e-4, p.shape))
    return np.asarray(frames, np.float32), Topology(nx * ny, CellKind.TRIANGLE, grid_faces(nx, ny))


def warp_stream(x: np.ndarray, topo: Topology, max_error: float = 1e-3, spatial_coding: str = "auto",
                segments: int = 4) -> bytes:
    """A version-7 stream cut by hand: frame 0 a key chunk, the other frames one warp chunk
    (whether or not the encoder would keep it: ``references="warp"`` keeps the smaller plan)."""
    from vcm.codec import encoder, spatial, warp
    from vcm.codec.chunk import code_chunk, code_warp_chunk
    from vcm.codec.model import NO_MODEL_HASH
    from vcm.codec.stream import ENTROPY_CONSTRICTION_ANS, FLAG_BOUNDED, StreamHeader, StreamWriter

    trav = spatial.traversal_for(topo)
    header = StreamHeader(warp.WARP_VERSION, FLAG_BOUNDED, topo.hash_bytes(), NO_MODEL_HASH, 0, topo.n_vertices,
                          (0, 0), len(x), 0, "auto", ENTROPY_CONSTRICTION_ANS, max_error, None,
                          np.ones(0, np.float32))
    f = io.BytesIO()
    w = StreamWriter(f, header, None, encoder.encode_topology(topo))  # what _topology_method forces
    key = code_chunk(x[:1], None, None, np.ones(0), (), max_error, traversal=trav)
    w.write_chunk(0, 1, key.payload)
    ch = code_warp_chunk(x[1:], key.positions[0], max_error, trav, spatial_coding,
                         warp.WarpParams(segments=segments, passes=2))
    w.write_chunk(1, len(x) - 1, ch.payload)
    w.finish()
    return f.getvalue()


def seeds() -> dict[str, tuple[bytes, object]]:
    """Name -> (stream, decoding context): version 4 model-free and lossless streams, a PCA
    stream, version 6's lossless v2 kinds (fixed and digits grids with exceptions, binary
    grids with remainder bits, float prediction), version 7 warp streams (both first-frame
    modes), a version 8 rigid pose stream, a version 9 rigid grid-first stream and method 3/4/5
    topology sections."""
    from vcm.codec import topology_section as ts

    x = wave_sequence(40)
    topo = Topology(x.shape[1], CellKind.TRIANGLE, grid_faces())
    out = {}
    buf = io.BytesIO()
    compress(x, None, buf, CodecParams(max_error=1e-3, chunk_frames=16), topology=topo)
    out["no-model"] = (buf.getvalue(), None)
    buf = io.BytesIO()
    compress(x[:20], None, buf, CodecParams(max_error=0.0, chunk_frames=8), topology=topo)
    out["lossless"] = (buf.getvalue(), None)
    pca = PCAModel.fit(x, 6)
    model = CallableModel(pca.encode, pca.decode, pca.latent_shape, pca.model_hash, topo.hash_bytes())
    buf = io.BytesIO()
    compress(x, model, buf, CodecParams(max_error=1e-3, step=1e-3, chunk_frames=16), topology=topo,
             embedded_model=b"opaque")
    out["pca"] = (buf.getvalue(), (pca.decode, topo, pca.latent_shape))
    # version 6 (lossless v2) on a 12 x 10 grid, 120 vertices
    t6 = Topology(120, CellKind.TRIANGLE, grid_faces(12, 10))
    fixed = _exported(_motion(12, 120), "%.6f")
    flat = fixed.reshape(-1)
    flat[3], flat[10] = np.float32(-0.0), np.float32(0.0)  # signed zeros on the grid
    flat[[7, 100, 2001]] = np.float32(0.1234567891)  # full precision: exceptions
    flat[50] = np.float32(1e-42)  # a subnormal: an exception
    binary = _motion(12, 120).astype(np.float32)
    binary.reshape(-1)[[1, 2, 3, 4, 5]] = np.array([-0.0, 0.0, 1e-42, -3e-39, 1e-30], np.float32)
    smooth = _motion(24, 120).astype(np.float32)
    smooth[5, 7] = [np.finfo(np.float32).max, -np.finfo(np.float32).max, -0.0]  # predictions overflow
    digits = _exported(_motion(12, 120), "%g")
    v6 = {"v6-fixed": (fixed, ts.METHOD_ADAPTIVE_AGE, 12), "v6-digits": (digits, ts.METHOD_ADAPTIVE_RANK, 12),
          "v6-binary": (binary, ts.METHOD_ADAPTIVE_AGE, 12), "v6-float": (smooth, ts.METHOD_ADAPTIVE, 12)}
    for name, (xs, method, cf) in v6.items():
        buf = io.BytesIO()
        with _topology_method(method):
            compress(xs, None, buf, CodecParams(max_error=0.0, chunk_frames=cf, references="off"), topology=t6)
        out[name] = (buf.getvalue(), None)
    # version 7: warp chunks over a 160-vertex tube (method 5 topology sections)
    poses, tube = _tube(6)
    with _topology_method(ts.METHOD_ADAPTIVE_AGE):
        out["v7-warp-grid"] = (warp_stream(poses, tube, spatial_coding="grid-first"), None)
        out["v7-warp-loop"] = (warp_stream(poses, tube, spatial_coding="closed-loop", segments=3), None)
    # version 8: the rigid pose predictor's lossless block on a tube with local detail
    rigid, limb = rigid_tube(6)
    buf = io.BytesIO()
    with _topology_method(ts.METHOD_ADAPTIVE_AGE):
        compress(rigid, None, buf, CodecParams(max_error=0.0, references="off"), topology=limb)
    out["v8-rigid"] = (buf.getvalue(), None)
    # version 9: the rigid grid-first block (docs/format.md 3.3.9) on the same tube, each frame
    # also turned as a whole about its axis (unrelated poses, which the encoder's gate lets try it)
    posed = turned_poses(rigid)
    buf = io.BytesIO()
    with _topology_method(ts.METHOD_ADAPTIVE_AGE):
        compress(posed, None, buf, CodecParams(max_error=3e-4, references="off"), topology=limb)
    if open_stream(buf.getvalue()).header.version == 9:
        out["v9-rigid-grid"] = (buf.getvalue(), None)
    return out


def describe(data: bytes) -> str:
    """What a seed holds: version, topology method, chunk codings (lossless v2 grids)."""
    r = open_stream(data)
    sec = r.topology_section
    method = "-" if not sec else (sec[1] if sec[0] & 0x80 else "v2")
    return f"version {r.header.version}, topology method {method}, {r.info()['chunk_coding']}"


def rebuild(data: bytes, payloads: list[bytes]) -> bytes:
    """``data`` with its chunk payloads replaced (records, index and trailer rewritten with valid
    CRCs; header and sections unchanged), so a field mutation reaches the checks behind them."""
    r = open_stream(data)
    out = bytearray(data[: r.data_start])
    entries = []
    for e, p in zip(r.chunk_index, payloads, strict=True):
        fields = struct.pack("<III", e.first_frame, e.n_frames, len(p))
        entries.append(struct.pack("<QIII", len(out), 20 + len(p), e.first_frame, e.n_frames))
        out += b"VCHK" + fields + struct.pack("<I", zlib.crc32(p, zlib.crc32(fields))) + p
    index_offset = len(out)
    body = b"VIDX" + struct.pack("<I", len(entries)) + b"".join(entries)
    out += body + struct.pack("<I", zlib.crc32(body))
    off = struct.pack("<Q", index_offset)
    return bytes(out + off + struct.pack("<I", zlib.crc32(off)) + b"VEND")


def _chunk_payload(data: bytes, e) -> bytes:
    return data[e.offset + 20 : e.offset + e.size]


#: Float fields' edge values: NaN, infinities, zeros, a subnormal, huge, negative.
FLOAT_EDGES = (float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 5e-324, 1e-300, 1e300, 1.7e308, -1e-3,
               3.5e38)
INT_EDGES = (-(1 << 31), -(1 << 30) - 1, -(1 << 30), -1, 0, 1, (1 << 29), (1 << 30), (1 << 30) + 1,
             (1 << 31) - 1)


class WarpFields:
    """A warp chunk payload split into its fields (docs/format.md 3.3.7) and joined again."""

    def __init__(self, p: bytes, n_vertices: int, n_frames: int) -> None:
        from vcm.codec.entropy import ByteReader, decode_ints

        self.lead = p[:2]  # kind byte, reference kind
        self.k, self.passes, self.pred, *self.floats = struct.unpack_from("<BBB3ddd", p, 2)
        (self.n_runs,) = struct.unpack_from("<I", p, 45)
        r = ByteReader(p, 49)
        self.labels = decode_ints(r, self.n_runs)
        self.lengths = decode_ints(r, self.n_runs)
        ctx = np.broadcast_to(np.arange(12), (n_frames * self.k, 12)).reshape(-1)
        self.s = decode_ints(r, n_frames * self.k * 12, ctx, 12).reshape(n_frames, self.k, 12)
        self.blocks = []  # each frame's residual block: mode, s, extra, w0, w1, size, data
        pos = r.pos
        while pos < len(p):
            (size,) = struct.unpack_from("<I", p, pos + 12)
            self.blocks.append(p[pos : pos + 16 + size])
            pos += 16 + size

    def join(self) -> bytes:
        from vcm.codec.entropy import encode_ints

        s = np.asarray(self.s, np.int64)
        ctx = np.broadcast_to(np.arange(12), s.shape) if s.ndim == 3 and s.shape[-1] == 12 else None
        blob = encode_ints(s, ctx, 12) if ctx is not None else encode_ints(s.reshape(-1))
        return (self.lead + struct.pack("<BBB3ddd", self.k, self.passes, self.pred, *self.floats)
                + struct.pack("<I", self.n_runs) + encode_ints(np.asarray(self.labels, np.int64))
                + encode_ints(np.asarray(self.lengths, np.int64)) + blob + b"".join(self.blocks))


def mutate_warp(p: bytes, n_vertices: int, n_frames: int, rng: random.Random) -> bytes:
    """One targeted change of a warp chunk's fields: K, P, pi, centre, steps, R, label runs and
    lengths, transform integers, residual blocks' modes and order."""
    w = WarpFields(p, n_vertices, n_frames)
    how = rng.randrange(12)
    if how == 0:
        w.k = rng.choice((0, 1, 2, 63, 64, 65, 255, max(w.k - 1, 0), w.k + 1))
        if rng.random() < 0.5:  # the transforms re-coded for the new K (the labels may now be out of range)
            s = np.zeros((n_frames, w.k, 12), np.int64)
            m = min(w.k, w.s.shape[1])
            s[:, :m] = w.s[:, :m]
            w.s = s
    elif how == 1:
        w.passes = rng.choice((0, 1, 31, 32, 33, 255))
    elif how == 2:
        w.pred = rng.choice((0, 1, 2, 255))
    elif how == 3:
        w.floats[rng.randrange(5)] = rng.choice(FLOAT_EDGES)
    elif how == 4:
        w.n_runs = rng.choice((0, 1, w.n_runs - 1, w.n_runs + 1, n_vertices, n_vertices + 1, 0xFFFFFFFF))
    elif how == 5:  # a label out of range, or every label the last segment
        lab = w.labels.copy()
        if rng.random() < 0.8:
            lab[rng.randrange(len(lab))] = rng.choice((w.k, w.k + 1, 255, -1, (1 << 31) - 1))
        else:
            lab[:] = w.k - 1
        w.labels = lab
    elif how == 6:  # run lengths: one off by one either way, negative, huge; the last past V
        ln = w.lengths.copy()
        i = rng.randrange(len(ln))
        ln[i] = rng.choice((ln[i] + 1, ln[i] - 1, -1, -2, (1 << 31) - 1, ln[i] + n_vertices))
        if rng.random() < 0.3 and len(ln) > 1:  # the sum kept: one run shortened past zero
            j = (i + 1) % len(ln)
            ln[j] = ln[j] - (ln[i] - w.lengths[i])
        w.lengths = ln
    elif how == 7:  # runs re-cut: split one (valid) or one run covering everything
        if rng.random() < 0.5:
            i = rng.randrange(len(w.lengths))
            if w.lengths[i] >= 1:
                a = rng.randrange(int(w.lengths[i]))
                w.labels = np.insert(w.labels, i, w.labels[i])
                w.lengths = np.insert(w.lengths, i, a)
                w.lengths[i + 1] -= a + 1
        else:
            w.labels, w.lengths = np.array([rng.randrange(w.k)]), np.array([n_vertices - 1])
        w.n_runs = len(w.labels)
    elif how == 8:  # transform integers at the edges
        s = w.s.copy()
        if rng.random() < 0.7:
            s.reshape(-1)[rng.randrange(s.size)] = rng.choice(INT_EDGES)
        else:
            s[:] = rng.choice((1 << 29, -(1 << 29), 1 << 30))  # with pi = 1 the sums pass 2^30
            w.pred = rng.choice((w.pred, 1))
        w.s = s
    elif how == 9:  # a blend that overflows: a big step with big integers
        w.floats[rng.choice((3, 4))] = rng.choice((1e300, 1e38, 3.4e38, 1.7e308))
        s = w.s.copy()
        s.reshape(-1)[rng.randrange(s.size)] = rng.choice((1, 1 << 20, 1 << 30))
        w.s = s
    elif how == 10:  # residual blocks: a mode byte changed, one dropped, duplicated or two swapped
        b = list(w.blocks)
        op = rng.randrange(4)
        if op == 0 and b:
            i = rng.randrange(len(b))
            b[i] = bytes([rng.choice((0, 1, 2, 3, 4, 5, 6, 7, 255))]) + b[i][1:]
        elif op == 1 and b:
            del b[rng.randrange(len(b))]
        elif op == 2 and b:
            b.insert(rng.randrange(len(b) + 1), b[rng.randrange(len(b))])
        elif len(b) > 1:
            i, j = rng.sample(range(len(b)), 2)
            b[i], b[j] = b[j], b[i]
        w.blocks = b
    else:  # the lead bytes: the reference kind, the kind byte's high bits and first mode
        lead = bytearray(w.lead)
        if rng.random() < 0.5:
            lead[1] = rng.choice((0, 2, 3, 255))
        else:
            lead[0] = rng.choice((lead[0] ^ 0x20, lead[0] ^ 0x40, lead[0] ^ 0x80, (lead[0] & 0xF1) | (7 << 1),
                                  (lead[0] & 0xF1) | (3 << 1), (lead[0] & 0xF1) | (5 << 1)))
        w.lead = bytes(lead)
    return w.join()


class LosslessFields:
    """A lossless (r = 6) chunk payload split into its fields (docs/format.md 3.3.6)."""

    def __init__(self, p: bytes, total: int) -> None:
        kind = p[0]
        pos = 1
        if kind & 0x10:  # a reference field
            pos += 1 if p[1] == 1 else 3
        self.lead = p[:pos]
        self.mode, self.tmode, self.w0, self.w1, self.sigma = p[pos : pos + 5]
        pos += 5
        self.maps = []
        if self.sigma & 2:
            self.maps = [list(struct.unpack_from("<BBb", p, pos + 3 * i)) for i in range(3)]
            pos += 9
        self.window = None  # version 8's rigid block (σ bit 3): u8 W, no exception list (3.3.8)
        if self.sigma & 8:
            self.window = p[pos]
            pos += 1
        (size,) = struct.unpack_from("<I", p, pos)
        self.data = p[pos + 4 : pos + 4 + size]
        pos += 4 + size
        self.pos_list = self.bits = None
        self.rem = None
        if self.sigma & 8:
            (r,) = struct.unpack_from("<I", p, pos)
            self.rem = bytearray(p[pos + 4 : pos + 4 + r])
            pos += 4 + r
        elif self.sigma & 2:
            (x,) = struct.unpack_from("<I", p, pos)
            self.pos_list = list(np.frombuffer(p, "<u4", x, pos + 4).astype(np.int64))
            self.bits = list(np.frombuffer(p, "<u4", x, pos + 4 + 4 * x).astype(np.int64))
            pos += 4 + 8 * x
            if any(m[0] == 3 for m in self.maps):
                (r,) = struct.unpack_from("<I", p, pos)
                self.rem = bytearray(p[pos + 4 : pos + 4 + r])
                pos += 4 + r
        self.tail = p[pos:]  # nothing in a valid block
        self.total = total
        # the u32 counts X and R as written; None: the lists' own lengths (a mutation sets them)
        self.x_count: int | None = None
        self.r_count: int | None = None

    def join(self) -> bytes:
        out = self.lead + bytes([self.mode, self.tmode, self.w0, self.w1, self.sigma])
        out += b"".join(struct.pack("<BBb", *m) for m in self.maps)
        if self.window is not None:
            out += bytes([self.window & 0xFF])
        out += struct.pack("<I", len(self.data)) + self.data
        if self.pos_list is not None:
            x = len(self.pos_list) if self.x_count is None else self.x_count
            out += struct.pack("<I", x & 0xFFFFFFFF)
            out += np.asarray(self.pos_list, np.int64).astype("<u4").tobytes()
            out += np.asarray(self.bits, np.int64).astype("<u4").tobytes()
        if self.rem is not None:
            r = len(self.rem) if self.r_count is None else self.r_count
            out += struct.pack("<I", r & 0xFFFFFFFF) + bytes(self.rem)
        return out + self.tail


#: float32 bit patterns an exception may carry: NaN, infinities, signed zeros, extremes.
BIT_EDGES = (0x7FC00000, 0x7F800000, 0xFF800000, 0x7F800001, 0xFFFFFFFF, 0, 0x80000000, 0x00000001,
             0x7F7FFFFF, 0x3F800000)


def mutate_lossless(p: bytes, total: int, rng: random.Random) -> bytes:
    """One targeted change of a lossless block: sigma, the grid records, the exception list's
    count, positions and values, the remainder bits' length R, padding and bytes."""
    f = LosslessFields(p, total)
    how = rng.randrange(9)
    if how == 0:
        f.sigma = rng.choice((0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 0x80, 255, f.sigma ^ 2, f.sigma ^ 4))
        if f.window is not None and rng.random() < 0.5:  # a rigid block: σ or its window W
            f.sigma, f.window = rng.choice(((11, rng.choice((0, 1, 2, 63, 64, 65, 200, 255))), (15, f.window),
                                            (10, f.window), (9, f.window), (3, f.window), (27, f.window)))
    elif how == 1 and f.maps:
        m = f.maps[rng.randrange(3)]
        j = rng.randrange(3)
        m[j] = rng.choice(((0, 1, 2, 3, 4, 255), (0, 1, 9, 10, 22, 23, 149, 253, 254, 255),
                           (-128, -22, -21, -14, -1, 0, 1, 22, 23, 127))[j])
        if rng.random() < 0.3:
            m[0] = rng.choice((1, 2, 3))
    elif how == 2 and f.pos_list is not None:  # the count X against the list and the bytes
        f.x_count = rng.choice((0, len(f.pos_list) + 1, max(len(f.pos_list) - 1, 0), total, total + 1,
                                0xFFFFFFFF, 1 << 29))
    elif how == 3 and f.pos_list is not None:  # an exception added: out of range, repeated, non-finite
        where = rng.choice((0, total - 1, total, total + 1, 0xFFFFFFFF, rng.randrange(total)))
        if f.pos_list and rng.random() < 0.3:
            where = f.pos_list[rng.randrange(len(f.pos_list))]
        i = sorted(f.pos_list + [where]).index(where)
        f.pos_list.insert(i, where)
        f.bits.insert(i, rng.choice(BIT_EDGES))
    elif how == 4 and f.pos_list:  # positions out of order, values non-finite
        if rng.random() < 0.5 and len(f.pos_list) > 1:
            i, j = rng.sample(range(len(f.pos_list)), 2)
            f.pos_list[i], f.pos_list[j] = f.pos_list[j], f.pos_list[i]
        else:
            f.bits[rng.randrange(len(f.bits))] = rng.choice(BIT_EDGES)
    elif how == 5 and f.rem is not None:  # R off by one either way (with or without the byte)
        op = rng.randrange(4)
        if op == 0:
            f.rem.append(rng.randrange(256))
        elif op == 1 and f.rem:
            f.rem.pop()
        else:
            f.r_count = rng.choice((0, len(f.rem) + 1, len(f.rem) - 1, 0xFFFFFFFF))
    elif how == 6 and f.rem:  # padding bits set, remainder bytes changed
        if rng.random() < 0.5:
            f.rem[-1] |= rng.choice((1, 0x0F, 0xFF))
        else:
            f.rem[rng.randrange(len(f.rem))] ^= 1 << rng.randrange(8)
    elif how == 7:  # tmode, predictor weights
        f.tmode, f.w0, f.w1 = rng.choice((0, 1, 2, 3, 4, 255)), rng.randrange(5), rng.randrange(5)
    else:  # the kernel data's length or bytes
        d = bytearray(f.data)
        op = rng.randrange(3)
        if op == 0:
            d = d[: max(len(d) - rng.randint(1, 4), 0)]
        elif op == 1:
            d += bytes(rng.randint(1, 4))
        elif d:
            for _ in range(rng.randint(1, 4)):
                d[rng.randrange(len(d))] ^= 1 << rng.randrange(8)
        f.data = bytes(d)
    return f.join()


def field_targets(data: bytes) -> list[tuple[int, str]]:
    """(chunk index, "warp" | "lossless") of the chunks a field mutation can aim at."""
    r = open_stream(data)
    out = []
    for i, e in enumerate(r.chunk_index):
        kind = data[e.offset + 20]
        if kind & 0x30 == 0x30:
            out.append((i, "warp"))
        elif kind >> 1 & 7 == 7:
            out.append((i, "lossless"))
    return out


def mutate(data: bytes, kind: str, rng: random.Random, targets: list[tuple[int, str]] | None = None) -> bytes:
    b = bytearray(data)
    if kind == "truncate":
        return bytes(b[: rng.randrange(len(b))])
    if kind == "flip":
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == "header":
        # the u32/u16/u8/f64 fields of the fixed header (offsets from docs/format.md §3.1); the
        # version (offset 8): each readable version, so a version-6 or -7 feature meets an older header
        field = rng.choice([(8, "<H"), (10, "<H"), (12, "<I"), (80, "<I"), (84, "<I"), (88, "<I"), (92, "<I"),
                            (96, "<I"), (100, "<I"), (104, "<B"), (105, "<B"), (108, "<d")])
        off, f = field
        if off == 8:
            value = rng.choice((1, 2, 3, 4, 5, 6, 7, 8))
        else:
            value = rng.choice(EDGES) if f != "<d" else rng.choice((0.0, -1.0, 1e300, float("nan")))
        if f != "<d":
            value = value % (1 << (8 * struct.calcsize(f)))
        struct.pack_into(f, b, off, value)
        (hsize,) = struct.unpack_from("<I", data, 12)
        if hsize <= len(b):
            struct.pack_into("<I", b, hsize - 4, zlib.crc32(bytes(b[: hsize - 4])))
        return bytes(b)
    if kind == "topology":
        # bits flipped inside the topology section's payload, its CRC fixed: the section
        # decoders (methods 3-5 compiled) see hostile bytes; the hash check stops the rest
        r = open_stream(data)
        start = r.data_start - 4 - len(r.topology_section)
        end = r.data_start - 4
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(start, end)
            b[i] ^= 1 << rng.randrange(8)
        struct.pack_into("<I", b, end, zlib.crc32(bytes(b[start:end])))
        return bytes(b)
    if kind == "field" and targets:
        r = open_stream(data)
        payloads = [_chunk_payload(data, e) for e in r.chunk_index]
        i, what = rng.choice(targets)
        e = r.chunk_index[i]
        if what == "warp":
            payloads[i] = mutate_warp(payloads[i], r.header.n_vertices, e.n_frames, rng)
        else:
            payloads[i] = mutate_lossless(payloads[i], e.n_frames * r.header.n_vertices * 3, rng)
        return rebuild(data, payloads)
    # chunk: flip inside one chunk payload, fix its CRC
    r = open_stream(data)
    e = r.chunk_index[rng.randrange(len(r.chunk_index))]
    start, end = e.offset + 20, e.offset + e.size
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(start, end)
        b[i] ^= 1 << rng.randrange(8)
    crc = zlib.crc32(bytes(b[start:end]), zlib.crc32(bytes(b[e.offset + 4 : e.offset + 16])))
    struct.pack_into("<I", b, e.offset + 16, crc)
    return bytes(b)


def run_one(data: bytes, ctx) -> str:
    r = open_stream(data)
    decode, topo, shape = ctx if ctx is not None else (None, None, None)
    r.check(latent_shape=shape)  # as vcm.pipeline does before decoding with a model
    out = r.read(decode, topology=topo)
    if out.shape[1:] != (r.header.n_vertices, 3) or not np.isfinite(out).all():
        raise AssertionError("decoded garbage shape or non-finite values")
    return "accepted"


def kernel_seeds() -> list[tuple]:
    """(tables, coded bytes, n, fine, w0, w1, split) of real kernel blocks: four small meshes,
    and a larger sheet whose version-4 blocks decode on three threads; both layouts."""
    from vcm.codec import kernels, spatial
    from vcm.codec.quantize import predict

    x = wave_sequence(12)
    nx, ny = 24, 16
    tri = grid_faces()
    idx = np.arange(nx * ny).reshape(nx, ny)
    tets = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    meshes = [(Topology(nx * ny, CellKind.TRIANGLE, tri), x), (Topology(nx * ny, CellKind.TETRA, tets), x),
              (Topology(nx * ny, CellKind.TRIANGLE, tri[: len(tri) // 3]), x),  # isolated vertices
              (Topology(nx * ny, CellKind.EDGE, np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1)), x),
              # 1,536 vertices x 12 frames: above the kernel's threading threshold
              (Topology(48 * 32, CellKind.TRIANGLE, grid_faces(48, 32)), wave_sequence(12, 48, 32))]
    out = []
    for topo, xs in meshes:
        t = spatial.traversal_for(topo).tables
        q = np.rint(xs / 1e-3).astype(np.int64)
        big = np.asarray(xs, np.float32).view(np.int32).astype(np.int64)  # lossless-sized values
        for split in (False, True):
            for y, w in ((predict(q, 2), (1, 2)), (predict(big, 1), (3, 0))):
                out.append((t, kernels.encode_grid(y, t, *w, split=split), len(y), 0, *w, split))
            blob, _ = kernels.encode_loop(xs.astype(np.float64) / (1e-3 / 16), t, 16, 2, 1, split=split)
            out.append((t, blob, len(xs), 16, 2, 1, split))
    return out


def _fuzz_unpredict(ck, y: np.ndarray, n: int, rng: random.Random) -> bool:
    """``unpredict_f32`` on a decoded block: a random temporal mode, step and reconstruction, a
    frame count that may not divide the buffer (refused); True when its output is finite."""
    m = n if rng.random() < 0.9 else rng.randint(0, n + 2)
    rec = np.float32(rng.uniform(-1e3, 1e3)) * np.ones(len(y), np.float32) if rng.random() < 0.5 else None
    out = np.empty(len(y), np.float32)
    try:
        s, limit = rng.choice((1e-6, 1e-3, 1.0)), rng.choice((0, 1 << 46))
        r = ck.unpredict_f32(y, m, rng.randrange(4), s, rec, limit, out)
    except ValueError:
        return True
    return r == -1 or bool(np.isfinite(out).all())


def fuzz_kernel(n_inputs: int, rng: random.Random) -> int:
    """``--kernel``: mutated blocks straight into the compiled decoder; returns the exit code."""
    import faulthandler

    from vcm.codec.kernels import _ckernel

    base = kernel_seeds()
    stats = {"accepted": 0, "refused": 0, "failed": 0}
    t0 = time.monotonic()
    edges = (0, 1, 3, 4, 7, 8, 0x7FFFFFFF, 0xFFFFFFF8, 0xFFFFFFFF)
    for _ in range(n_inputs):
        tables, blob, n, fine, w0, w1, split = rng.choice(base)
        b = bytearray(blob)
        how = rng.randrange(8)
        if how == 0:
            b = b[: rng.randrange(len(b) + 1)]
        elif how == 1:
            b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
        elif how == 2:
            b = bytearray(rng.randbytes(rng.randrange(2 * len(b) + 8)))
        elif how == 3:
            w0, w1 = rng.randrange(4), rng.randrange(4)
            fine = rng.choice((0, 1, 16, 256))
        elif how == 4:
            n = rng.randint(1, n + 3)
        elif how == 5 and len(b) >= 8:  # version 4's substream lengths: edges, off by a few, swapped
            at = rng.choice((0, 4))
            old = struct.unpack_from("<I", b, at)[0]
            struct.pack_into("<I", b, at, rng.choice(edges + (old + 1, max(old - 1, 0), len(b))) & 0xFFFFFFFF)
        elif how == 6:
            split = not split  # a block read with the other version's layout
        for _ in range(rng.randint(0, 8) if how not in (2, 5, 6) else 0):
            if b:
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
        f32 = fine >= 1 and rng.random() < 0.4  # closed loop with the float32 output (the unit argument)
        out = np.empty(n * len(tables.order) * 3, np.float32 if f32 else np.int64)
        faulthandler.dump_traceback_later(20, exit=True)  # a hang inside C ends the run
        # a third of the three-thread calls hand their chunk over to the axis threads at a
        # random frame (chunk_run's state carried into axis_run: the path a chunk takes when it
        # is the last call running)
        handoff = split and rng.random() < 0.3
        try:
            threads = rng.choice((1, 3))
            if handoff and hasattr(_ckernel, "handoff_at"):
                _ckernel.handoff_at(rng.randint(1, n + 1))
            if f32:
                unit = rng.choice((1e-3 / 16, 0.5))
                rec = None  # half with a base reconstruction (reference and model chunks)
                if rng.random() < 0.5:
                    rec = np.full(len(out), rng.uniform(-1e3, 1e3), np.float32)
                    if rng.random() < 0.05:
                        rec = rec[: rng.randrange(len(rec) + 1)]  # a wrong size: refused
                tab = tables.astuple()
                _ckernel.code_chunk(False, bytes(b), n, tab, fine, w0, w1, out, split, threads, False, unit,
                                    rec)
                ok = bool(np.isfinite(out).all())
            else:
                _ckernel.code_chunk(False, bytes(b), n, tables.astuple(), fine, w0, w1, out, split, threads)
                ok = np.abs(out).max(initial=0) <= 1 << 50
                if ok and hasattr(_ckernel, "unpredict_f32"):  # the decoder's pass after the kernel
                    ok = _fuzz_unpredict(_ckernel, out, n, rng)
            stats["accepted" if ok else "failed"] += 1
        except ValueError:
            stats["refused"] += 1
        finally:
            faulthandler.cancel_dump_traceback_later()
            if handoff and hasattr(_ckernel, "handoff_at"):
                _ckernel.handoff_at(0)
    dt = time.monotonic() - t0
    handed = _ckernel.handoffs() if hasattr(_ckernel, "handoffs") else 0
    print(f"fuzz_streams --kernel {n_inputs} inputs in {dt:.0f} s on {platform.node()}: "
          f"accepted {stats['accepted']}, refused {stats['refused']}, failed {stats['failed']}, "
          f"crashes 0, hangs 0 (the process survived); {handed} handed over to the axis threads")
    return 1 if stats["failed"] else 0


def check_cli(bad: bytes, folder: Path, subprocess_run: bool) -> tuple[str, str | None]:
    """``vcm info`` and ``vcm decompress bad.vcm -o out.npz`` on one input: exit 0, or exit 2
    with one ``vcm: error:`` line and no traceback; a refused decompress leaves no ``out.npz``
    and nothing else in the folder. Returns (``accepted`` | ``refused`` | ``failed``: how
    ``decompress`` ended, what went wrong or None)."""
    import subprocess

    from click.testing import CliRunner

    from vcm.cli.main import main as cli

    src, out = folder / "bad.vcm", folder / "out.npz"
    for f in folder.iterdir():
        f.unlink()
    src.write_bytes(bad)
    for args in (["info", str(src)], ["decompress", str(src), "-o", str(out)]):
        if subprocess_run:
            vcm = Path(sys.executable).with_name("vcm")
            p = subprocess.run([str(vcm), *args], capture_output=True, text=True, timeout=60)
            code, err = p.returncode, p.stderr
        else:
            try:
                res = CliRunner().invoke(cli, args, catch_exceptions=False)
            except Exception as exc:  # noqa: BLE001 - an escaped exception is a traceback
                return "failed", f"{args[0]}: {type(exc).__name__}: {exc}"
            code, err = res.exit_code, res.stderr
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        if "Traceback" in err or code not in (0, 2):
            return "failed", f"{args[0]}: exit {code}: {err.strip()[-300:]}"
        if code == 2 and (len(lines) != 1 or not lines[0].startswith("vcm: error: ")):
            return "failed", f"{args[0]}: exit 2 without one line: {err.strip()[-300:]!r}"
        left = sorted(f.name for f in folder.iterdir())
        if args[0] == "decompress" and left != (["bad.vcm", "out.npz"] if code == 0 else ["bad.vcm"]):
            return "failed", f"decompress exit {code} left {left}"
    return ("accepted" if code == 0 else "refused"), None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--inputs", type=int, default=0, metavar="N", help="stop after N inputs (else --seconds)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kernel", type=int, default=0, metavar="N", help="N inputs into the compiled decoder")
    ap.add_argument("--cli", type=int, default=0, metavar="N",
                    help="N inputs through `vcm info` and `vcm decompress` (in-process; every 10th in a "
                         "subprocess)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    if args.kernel:
        return fuzz_kernel(args.kernel, rng)
    base = seeds()
    targets = {name: field_targets(d) for name, (d, _) in base.items()}
    for name, (d, _) in base.items():
        print(f"seed {name}: {len(d)} bytes, {describe(d)}")
    stats = {k: {"tried": 0, "accepted": 0, "refused": 0, "failed": 0} for k in KINDS}
    per_seed = {name: {"tried": 0, "accepted": 0, "refused": 0, "failed": 0} for name in base}
    peak_mb, failures, slowest = 0.0, [], 0.0
    signal.signal(signal.SIGALRM, lambda *_: (_ for _ in ()).throw(Hang()))
    t0 = time.monotonic()
    cpu0 = time.process_time()
    t_end = t0 + args.seconds
    n_tried = 0
    folder = None
    if args.cli:
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix="fuzz-cli-"))
    limit = args.inputs or args.cli
    while n_tried < limit if limit else time.monotonic() < t_end:
        name = rng.choice(sorted(base))
        data, ctx = base[name]
        kind = rng.choice(KINDS if targets[name] else KINDS[:-1])
        bad = mutate(data, kind, rng, targets[name])
        n_tried += 1
        stats[kind]["tried"] += 1
        per_seed[name]["tried"] += 1
        if folder is not None:
            signal.alarm(120)
            try:
                outcome, problem = check_cli(bad, folder, subprocess_run=n_tried % 10 == 0)
            finally:
                signal.alarm(0)
            if problem:
                failures.append(f"{name}/{kind}: {problem}")
            stats[kind][outcome] += 1
            per_seed[name][outcome] += 1
            continue
        tracemalloc.start()
        signal.alarm(10)
        t1 = time.monotonic()
        try:
            outcome = run_one(bad, ctx)
        except VcmError:
            outcome = "refused"
        except Exception as exc:  # noqa: BLE001 - every other outcome is a finding
            outcome = "failed"
            failures.append(f"{name}/{kind}: {type(exc).__name__}: {exc}")
            if len(failures) <= 5:  # the input, to reproduce it
                import tempfile

                keep = Path(tempfile.gettempdir()) / f"fuzz-streams-failure-{args.seed}-{len(failures)}.vcm"
                keep.write_bytes(bad)
                failures[-1] += f" (saved as {keep})"

        finally:
            signal.alarm(0)
            peak = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
        slowest = max(slowest, time.monotonic() - t1)
        stats[kind][outcome] += 1
        per_seed[name][outcome] += 1
        peak_mb = max(peak_mb, peak)
        if peak > MEMORY_CAP_MB:
            stats[kind]["failed"] += 1
            failures.append(f"{name}/{kind}: memory peak {peak:.0f} MiB")
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"fuzz_streams {when} on {platform.node()} ({platform.machine()}), seed {args.seed}, "
          f"{n_tried} inputs in {time.monotonic() - t0:.0f} s ({time.process_time() - cpu0:.0f} s CPU)"
          + (", through `vcm info` and `vcm decompress` (accepted: exit 0, refused: a clean exit 2)"
             if folder else ""))
    print("| kind | tried | accepted | refused | failed |\n|---|---|---|---|---|")
    for k, s in stats.items():
        print(f"| {k} | {s['tried']} | {s['accepted']} | {s['refused']} | {s['failed']} |")
    print("| seed | tried | accepted | refused | failed |\n|---|---|---|---|---|")
    for k, s in per_seed.items():
        print(f"| {k} | {s['tried']} | {s['accepted']} | {s['refused']} | {s['failed']} |")
    if folder is None:
        print(f"largest memory peak: {peak_mb:.1f} MiB (cap {MEMORY_CAP_MB}); slowest input {slowest:.2f} s")
    for f in failures[:20]:
        print("FAIL", f)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
