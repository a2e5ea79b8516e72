"""Draco baseline (per-frame, via DracoPy), in its default and order-preserving modes.

Draco's default (edgebreaker) mode reorders vertices, which a registered sequence cannot
accept without sending a permutation; ``preserve_order=True`` keeps the order at a much
higher rate. Both are measured so the benchmark shows the cost of ordering.

To measure the default mode's error, each frame is additionally encoded with the vertex
index as a generic attribute (that copy's size is *not* counted): the attribute tells which
input vertex every decoded point is; quantisation is per vertex, so positions are the same
as in the counted stream (checked in the tests).
"""

from __future__ import annotations

import struct

import DracoPy
import numpy as np

from vcm.formats.topology import CellKind, Topology


class DracoCodec:
    """Per-frame Draco coding of ``[T, V, 3]`` frames.

    Args:
        faces: triangles ``[F, 3]``, or None for point-cloud mode (tets, edges).
        bits: position quantisation bits (Draco's ``quantization_bits``).
        preserve_order: keep vertex order (what registered meshes need).
        compression_level: Draco speed/size trade-off 0..10 (7 is Draco's default).
    """

    side_bytes = 0

    def __init__(
        self, faces: np.ndarray | None, bits: int = 11, preserve_order: bool = False, compression_level: int = 7
    ) -> None:
        self.faces = None if faces is None else np.ascontiguousarray(faces, np.uint32)
        self.bits, self.preserve_order, self.level = int(bits), bool(preserve_order), compression_level
        mode = "ordered" if preserve_order else "default"
        self.name = f"Draco {mode}{'' if faces is not None else ' (points)'}"
        self._aligned: list[np.ndarray] | None = None

    @classmethod
    def for_topology(cls, topology: Topology, **kw) -> DracoCodec:
        """Mesh mode for surfaces; point-cloud mode where surface triangles miss vertices."""
        if topology.kind in (CellKind.TETRA, CellKind.EDGE):
            return cls(None, **kw)
        return cls(topology.triangles(), **kw)

    def fit(self, train: np.ndarray) -> DracoCodec:
        return self

    def _encode(self, frame: np.ndarray, index: bool = False) -> bytes:
        extra = {}
        if index:
            extra["generic_attributes"] = {0: np.arange(len(frame), dtype=np.uint32)[:, None]}
        return DracoPy.encode(
            np.ascontiguousarray(frame, np.float32),
            self.faces,
            quantization_bits=self.bits,
            compression_level=self.level,
            preserve_order=self.preserve_order,
            **extra,
        )

    def compress(self, positions: np.ndarray) -> bytes:
        """Frames as ``u32 count`` then ``u32 length + Draco bytes`` per frame."""
        parts = [struct.pack("<I", len(positions))]
        aligned = []
        for frame in positions:
            b = self._encode(frame)
            parts.append(struct.pack("<I", len(b)) + b)
            if not self.preserve_order:
                m = DracoPy.decode(self._encode(frame, index=True))
                idx = np.asarray(m.get_attribute_by_unique_id(0)["data"]).reshape(-1)
                out = np.full(frame.shape, np.nan, np.float32)  # vertices Draco dropped: NaN
                out[idx.astype(np.int64)] = np.asarray(m.points, np.float32).reshape(-1, 3)
                aligned.append(out)
        self._aligned = aligned if not self.preserve_order else None
        return b"".join(parts)

    @staticmethod
    def _frames(data: bytes) -> list[np.ndarray]:
        (t,) = struct.unpack_from("<I", data, 0)
        pos, frames = 4, []
        for _ in range(t):
            (n,) = struct.unpack_from("<I", data, pos)
            m = DracoPy.decode(data[pos + 4 : pos + 4 + n])
            pos += 4 + n
            frames.append(np.asarray(m.points, np.float32).reshape(-1, 3))
        return frames

    def decompress(self, data: bytes) -> np.ndarray:
        """Decoded frames ``[T, V, 3]`` in the *input* vertex order.

        Ordered mode: Draco's output as is. Default mode: the counted stream is decoded (so
        timings are real), and its points are returned in input order through the mapping
        copy made by the last :meth:`compress` call, after checking that both hold the same
        points (same quantisation per vertex). Vertices Draco dropped come back as NaN.
        """
        frames = self._frames(data)
        if self.preserve_order:
            return np.stack(frames)
        if self._aligned is None or len(self._aligned) != len(frames):
            raise RuntimeError("default-mode Draco measures through the last compress() call")
        for got, ref in zip(frames, self._aligned, strict=True):
            r = ref[~np.isnan(ref[:, 0])]
            if got.shape != r.shape or not np.array_equal(_sorted_rows(got), _sorted_rows(r)):
                raise RuntimeError("Draco mapping copy decoded to different points")
        return np.stack(self._aligned)


def _sorted_rows(p: np.ndarray) -> np.ndarray:
    return p[np.lexsort(p.T[::-1])]
