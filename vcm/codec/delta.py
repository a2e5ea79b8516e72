"""Temporal delta baseline: positions on a b-bit grid, frame-to-frame differences coded.

Positions are quantised to ``2^b - 1`` steps over the sequence's bounding cube (Draco's
convention: one step for all axes, from the largest extent; ``grid="axis"`` splits each
axis's own extent instead: finer on thin axes, and costlier). Per chunk the integer grid
indices are predicted from the previous frame (delta) or by linear extrapolation (order 2),
whichever is smaller, and entropy coded with contexts from the previous frame's residual
magnitude at the same vertex (an adaptive model: moving parts stay moving). Closed loop is
automatic: prediction runs on the decoded integer indices.
"""

from __future__ import annotations

import io
import struct

import numpy as np

from vcm.codec.entropy import ByteReader, IntBlockDecoder, encode_ints
from vcm.codec.quantize import PRED_NAMES, PRED_NONE, predict, unpredict
from vcm.errors import StreamError
from vcm.formats.sequence import DEFAULT_CHUNK

_MAGIC = b"VCMD"
_BUCKETS = np.array([0, 1, 2, 3, 5, 9, 17])  # |previous residual| class edges
_N_CLASS = 2 + len(_BUCKETS)  # intra frame, first predicted frame, then buckets
N_CTX = 3 * _N_CLASS


def _classes(prev: np.ndarray | None, t: int, mode: int, shape: tuple[int, ...]) -> np.ndarray:
    axis = np.broadcast_to(np.arange(3) * _N_CLASS, shape)
    if mode == PRED_NONE or t == 0:
        return axis + 0
    if t == 1 or prev is None:
        return axis + 1
    return axis + 2 + np.searchsorted(_BUCKETS, np.abs(prev), side="right") - 1


def _ctx(s: np.ndarray, mode: int) -> np.ndarray:
    ctx = np.empty(s.shape, np.int64)
    for t in range(len(s)):
        ctx[t] = _classes(s[t - 1] if t else None, t, mode, s.shape[1:])
    return ctx


class DeltaCodec:
    """Quantise to ``bits`` per coordinate; code temporal differences adaptively.

    Args:
        bits: grid resolution per axis (the bounding cube split into 2^bits - 1 steps).
        chunk_frames: frames per independently coded chunk.
        modes: prediction modes tried per chunk (0 intra, 1 delta, 2 order-2).
    """

    side_bytes = 0

    def __init__(
        self, bits: int = 11, chunk_frames: int = DEFAULT_CHUNK, modes: tuple[int, ...] = (1, 2),
        grid: str = "cube"
    ):
        if grid not in ("cube", "axis"):
            raise ValueError("grid must be 'cube' or 'axis'")
        self.bits, self.chunk_frames, self.modes = int(bits), int(chunk_frames), tuple(modes)
        self.grid = grid
        self.name = "Delta" if grid == "cube" else "Delta (per-axis grid)"
        self.last_modes: list[str] = []

    def fit(self, train: np.ndarray) -> DeltaCodec:
        return self

    def compress(self, positions: np.ndarray) -> bytes:
        x = np.asarray(positions, np.float64)
        T, V, _ = x.shape
        origin = x.min(axis=(0, 1)).astype(np.float32)
        ext = np.maximum(x.max(axis=(0, 1)) - origin, 1e-30)
        if self.grid == "cube":
            ext[:] = ext.max()
        extent = ext.astype(np.float32)
        n = (1 << self.bits) - 1
        step = extent.astype(np.float64) / n
        k = np.clip(np.rint((x - origin.astype(np.float64)) / step), 0, n).astype(np.int64)
        out = io.BytesIO()
        out.write(
            _MAGIC
            + struct.pack("<BII", self.bits, T, V)
            + origin.astype("<f4").tobytes()
            + extent.astype("<f4").tobytes()
            + struct.pack("<I", self.chunk_frames)
        )
        self.last_modes = []
        for a in range(0, T, self.chunk_frames):
            kc = k[a : a + self.chunk_frames]
            best = None
            for mode in self.modes:
                s = predict(kc, mode)
                blob = bytes([mode]) + encode_ints(s, _ctx(s, mode), N_CTX, segment=V * 3)
                if best is None or len(blob) < len(best):
                    best = blob
            self.last_modes.append(PRED_NAMES[best[0]])
            out.write(struct.pack("<I", len(best)) + best)
        return out.getvalue()

    def decompress(self, data: bytes) -> np.ndarray:
        r = ByteReader(data, what="delta stream")
        if bytes(r.take(4)) != _MAGIC:
            raise StreamError("not a delta stream")
        bits, T, V = r.unpack("BII")
        origin = r.array("<f4", 3).astype(np.float64)
        extent = r.array("<f4", 3).astype(np.float64)
        (chunk,) = r.unpack("I")
        if chunk < 1 or T * V * 3 > (1 << 31) or not 1 <= bits <= 30:
            raise StreamError("corrupt delta stream header")
        step = extent / ((1 << bits) - 1)
        frames = []
        for a in range(0, T, chunk):
            m = min(chunk, T - a)
            (size,) = r.unpack("I")
            cr = ByteReader(r.take(size), what="delta chunk")
            mode = cr.u8()
            dec = IntBlockDecoder(cr, m * V * 3, N_CTX)
            s = np.empty((m, V, 3), np.int64)
            for t in range(m):
                s[t] = dec.next(V * 3, _classes(s[t - 1] if t else None, t, mode, (V, 3))).reshape(V, 3)
            dec.finish()
            frames.append(unpredict(s, mode))
        k = np.concatenate(frames)
        return (origin + k * step).astype(np.float32)
