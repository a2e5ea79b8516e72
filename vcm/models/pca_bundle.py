"""A PCA basis as a ``.vcmm`` model kind: the linear model the codec can use or embed.

Same container as the autoencoder bundle (docs/format.md §2), sections ``meta`` (JSON with
``"kind": "pca"``), ``mean`` (float32 ``[3V]``), ``basis`` (12-bit quantised, zlib-coded),
``cells`` (and ``sizes``). Decoding is a fixed-order float64 sum, so its float32 output is the
same on every machine (error-bounded streams check it by CRC); encoding projects with the
pseudo-inverse of the *quantised* basis (an exact least-squares fit of what the decoder has).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from typing import Any

import numpy as np

from vcm.errors import StreamError, VcmError
from vcm.formats.topology import CellKind, Topology
from vcm.models.container import MAX_META_BYTES, pack_sections, unpack_sections
from vcm.models.self_contained import SelfContainedModel

KIND = "pca"
#: Sections every PCA bundle has (``sizes`` too for polygon meshes).
REQUIRED = ("meta", "mean", "basis", "cells")
#: Most components a PCA bundle may hold, and the basis quantisation (signed 12-bit).
MAX_COMPONENTS = 1024
BASIS_BITS = 12
_QMAX = (1 << (BASIS_BITS - 1)) - 1


def _quantise_basis(basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    peak = np.abs(basis).max(axis=1)
    scales = np.where(peak > 0, peak / _QMAX, 1.0).astype(np.float32)
    q = np.clip(np.rint(basis / scales[:, None].astype(np.float64)), -_QMAX, _QMAX).astype(np.int16)
    return q, scales


class PCABundle(SelfContainedModel):
    """A PCA model for one topology (``vcm train --model-kind pca``, or fitted by ``vcm compress``).

    Latents are ``[T, 1, K]`` float32. Build with :meth:`fit`, read with :meth:`from_bytes`.
    """

    kind = KIND

    def __init__(self, topology: Topology, mean: np.ndarray, q: np.ndarray, scales: np.ndarray,
                 metadata: dict[str, Any] | None = None, path: str | None = None) -> None:
        self.topology = topology
        self.mean = np.ascontiguousarray(mean, np.float32)
        self._q = np.ascontiguousarray(q, np.int16)
        self._scales = np.ascontiguousarray(scales, np.float32)
        self.basis = (self._q.astype(np.float64) * self._scales[:, None].astype(np.float64))
        self.metadata = metadata or {}
        self.path = path
        self._proj: np.ndarray | None = None
        self._bytes: bytes | None = None

    # ------------------------------------------------------------------ build / io
    @classmethod
    def fit(cls, positions: np.ndarray, topology: Topology, k: int) -> PCABundle:
        """Fit K components on ``positions`` ``[T, V, 3]`` (K capped by T - 1)."""
        x = np.asarray(positions, np.float64).reshape(len(positions), -1)
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        k = max(1, min(int(k), vt.shape[0], MAX_COMPONENTS))
        q, scales = _quantise_basis(vt[:k])
        meta = {"frames_fitted": int(len(positions))}
        return cls(topology, mean.astype(np.float32), q, scales, meta)

    def leading(self, k: int) -> PCABundle:
        """The model of this one's first ``k`` components (rows are quantised one by one, so it
        is byte for byte what :meth:`fit` gives with that K on the same frames)."""
        if k >= self.k:
            return self
        return PCABundle(self.topology, self.mean, self._q[:k], self._scales[:k], dict(self.metadata))

    def to_bytes(self) -> bytes:
        if self._bytes is None:
            t = self.topology
            meta = {
                "format": "vcmm", "format_version": 1, "kind": KIND,
                "topology": {"kind": t.kind.value, "n_vertices": t.n_vertices, "n_cells": t.n_cells,
                             "hash": t.hash()},
                "latent": {"components": self.k, "L": 1, "channels": self.k},
                "basis": {"bits": BASIS_BITS},
                **{k: v for k, v in self.metadata.items() if k not in ("format", "kind", "topology")},
            }
            basis = struct.pack("<II", self.k, self.mean.size) + self._scales.astype("<f4").tobytes()
            basis += zlib.compress(self._q.astype("<i2").tobytes(), 9)
            sections = {"meta": json.dumps(meta, sort_keys=True).encode(),
                        "mean": self.mean.astype("<f4").tobytes(),
                        "basis": basis, "cells": t.cells.astype("<i4").tobytes()}
            if t.sizes is not None:
                sections["sizes"] = t.sizes.astype("<i4").tobytes()
            self._bytes = pack_sections(sections)
        return self._bytes

    @classmethod
    def from_sections(cls, sections: dict[str, bytes], where: str) -> PCABundle:
        """Parse checked sections; every count against the bytes and the caps first."""
        try:
            if len(sections["meta"]) > MAX_META_BYTES:
                raise ValueError("meta section too large")
            meta = json.loads(sections["meta"].decode("utf-8"))
            top = meta["topology"]
            kind = CellKind(top["kind"])
            mean_b, basis_b, cells_b = sections["mean"], sections["basis"], sections["cells"]
            nv = top["n_vertices"]
            if not isinstance(nv, int) or isinstance(nv, bool) or nv < 1 or len(mean_b) != 12 * nv:
                raise ValueError("n_vertices does not match the mean section")
            k, d = struct.unpack_from("<II", basis_b, 0)
            if not 1 <= k <= MAX_COMPONENTS or d != 3 * nv or len(basis_b) < 8 + 4 * k:
                raise ValueError("basis header does not match the mesh")
            scales = np.frombuffer(basis_b, "<f4", k, 8).astype(np.float32)
            if not (np.all(np.isfinite(scales)) and np.all(scales > 0)):
                raise ValueError("invalid basis scales")
            z = zlib.decompressobj()
            raw = z.decompress(basis_b[8 + 4 * k :], 2 * k * d)
            if len(raw) != 2 * k * d or z.unconsumed_tail or not z.eof:
                raise ValueError("basis data has the wrong length")
            q = np.frombuffer(raw, "<i2").reshape(k, d)
            mean = np.frombuffer(mean_b, "<f4").astype(np.float32)
            if not np.all(np.isfinite(mean)):
                raise ValueError("non-finite mean")
            cells = np.frombuffer(cells_b, "<i4")
            sizes = np.frombuffer(sections["sizes"], "<i4") if kind is CellKind.POLYGON else None
            topo = Topology(nv, kind, cells, sizes)
        except (KeyError, ValueError, TypeError, struct.error, zlib.error, UnicodeDecodeError) as e:
            raise StreamError(f"PCA model bundle is invalid ({e})", where) from None
        except VcmError as e:
            raise StreamError(f"PCA model bundle is invalid ({e.message})", where) from None
        if topo.hash() != top.get("hash"):
            raise StreamError("PCA model bundle topology does not match its recorded hash", where)
        out = cls(topo, mean, q, scales, {k_: v for k_, v in meta.items() if k_ == "frames_fitted"}, where)
        return out

    @classmethod
    def from_bytes(cls, data: bytes, path: str | os.PathLike[str] | None = None) -> PCABundle:
        where = "<bytes>" if path is None else os.fspath(path)
        _, _, sections = unpack_sections(data, where, required=REQUIRED)
        return cls.from_sections(sections, where)

    # ------------------------------------------------------------------ identity
    @property
    def k(self) -> int:
        return int(self._q.shape[0])

    @property
    def latent_shape(self) -> tuple[int, int]:
        return (1, self.k)

    def info(self) -> dict[str, Any]:
        return {"path": self.path, "format": "vcm model bundle (PCA)", "kind": KIND,
                "vertices": self.n_vertices, "cells": self.topology.n_cells,
                "topology_hash": self.topology.hash(), "components": self.k,
                "latent_shape": list(self.latent_shape), "basis_bits": BASIS_BITS,
                "bytes": len(self.to_bytes()), "model_hash": self.decoder_hash}

    # ------------------------------------------------------------------ run
    def encode(self, positions: np.ndarray) -> np.ndarray:
        """Positions ``[T, V, 3]`` -> latents ``[T, 1, K]`` (least squares on the basis)."""
        if self._proj is None:
            self._proj = np.linalg.pinv(self.basis)
        x = np.asarray(positions, np.float64).reshape(len(positions), -1) - self.mean
        return (x @ self._proj).astype(np.float32)[:, None, :]

    def decode(self, latents: np.ndarray) -> np.ndarray:
        """Latents ``[T, 1, K]`` -> positions: mean + sum_k z_k basis_k in float64, component by
        component (no BLAS: the same bits whatever the machine), then one float32 cast."""
        z = np.asarray(latents, np.float64).reshape(len(latents), self.k)
        acc = np.broadcast_to(self.mean.astype(np.float64), (len(z), self.mean.size)).copy()
        for j in range(self.k):
            acc += z[:, j : j + 1] * self.basis[j]
        return acc.astype(np.float32).reshape(len(z), self.n_vertices, 3)


def load_model(source: str | os.PathLike[str] | bytes, path: str | None = None):
    """Old name of :func:`vcm.models.loader.load_model` (kept until every caller has moved)."""
    from vcm.models.loader import load_model as load

    return load(source, path)
