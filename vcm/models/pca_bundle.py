"""A PCA basis as a ``.vcmm`` model kind: the linear model the codec can use or embed.

Same container as the autoencoder bundle (docs/format.md §2), sections ``meta`` (JSON with
``"kind": "pca"``), ``mean`` (float32 ``[3V]``), ``basis`` (12-bit quantised, zlib-coded),
``cells`` (and ``sizes``). Decoding is a fixed-order float64 sum, so its float32 output is the
same on every machine (error-bounded streams check it by CRC); encoding is the least-squares fit
on the *quantised* basis (what the decoder has), through its K x K normal equations.

At a million vertices the basis is large (16 x 3.6M values), so nothing here holds a full-size
float64 copy of it or of the frames: fitting, projecting and decoding run over vertex blocks,
and the model keeps only the int16 basis and its scales.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from typing import Any

import numpy as np

from vcm.errors import StreamError, TopologyMismatchError, VcmError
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
#: Float64 values per working block (frames x columns): 4 MiB, so that a block's temporaries stay
#: in cache and none is the size of the mesh.
_BLOCK_VALUES = 1 << 19


def _column_blocks(d: int, rows: int):
    """Column slices of ``[rows, d]`` arrays of about ``_BLOCK_VALUES`` values each."""
    step = max(1024, _BLOCK_VALUES // max(1, rows))
    for c0 in range(0, d, step):
        yield slice(c0, min(d, c0 + step))


def _quantise_rows(block, peak: np.ndarray, d: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Signed 12-bit rows and their float32 scales (the row's peak over ``_QMAX``); ``block(sl)``
    gives the float64 rows' columns ``sl``, ``peak`` each row's largest magnitude."""
    scales = np.where(peak > 0, peak / _QMAX, 1.0).astype(np.float32)
    div = scales[:, None].astype(np.float64)
    q = np.empty((len(peak), d), np.int16)
    for sl in _column_blocks(d, rows):
        q[:, sl] = np.clip(np.rint(block(sl) / div), -_QMAX, _QMAX)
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
        self._scales64 = self._scales.astype(np.float64)
        self.metadata = metadata or {}
        self.path = path
        self._gram_inv: np.ndarray | None = None
        self._bytes: bytes | None = None

    @property
    def basis(self) -> np.ndarray:
        """The dequantised basis ``[K, 3V]`` float64 (made on each call: the model keeps int16)."""
        return self._basis_block(slice(None))

    def _basis_block(self, sl: slice) -> np.ndarray:
        # The decoder's basis values: float64(q) * float64(scale), exactly as they always were.
        return self._q[:, sl].astype(np.float64) * self._scales64[:, None]

    # ------------------------------------------------------------------ build / io
    @classmethod
    def fit(cls, positions: np.ndarray, topology: Topology, k: int) -> PCABundle:
        """Fit K components on ``positions`` ``[T, V, 3]`` (K capped by T and 3V).

        The principal directions come from the T x T Gram matrix of the centred frames
        (accumulated in float64 over vertex blocks; T is small), each basis row is then
        ``u_k^T X`` normalised: the SVD's subspace up to rounding, without its float64 copy of the
        frames. Rows are quantised one by one, as :meth:`leading` relies on.
        """
        x = np.asarray(positions)
        if x.dtype not in (np.float32, np.float64):
            x = x.astype(np.float64)
        x = x.reshape(len(x), -1)
        t, d = x.shape
        mean = x.mean(axis=0, dtype=np.float64)
        gram = np.zeros((t, t))
        for sl in _column_blocks(d, t):
            xb = x[:, sl].astype(np.float64) - mean[sl]
            gram += xb @ xb.T
        w, u = np.linalg.eigh(gram)
        k = max(1, min(int(k), t, d, MAX_COMPONENTS))
        order = np.argsort(w)[::-1][:k]
        # A fixed sign per direction (largest weight positive), so that a refit gives the same rows.
        u = u[:, order]
        u *= np.where(u[np.abs(u).argmax(axis=0), np.arange(k)] < 0, -1.0, 1.0)
        ut = np.ascontiguousarray(u.T)
        sq = np.zeros(k)
        peak = np.zeros(k)
        for sl in _column_blocks(d, max(t, k)):
            rows = ut @ (x[:, sl].astype(np.float64) - mean[sl])
            sq += (rows * rows).sum(axis=1)
            np.maximum(peak, np.abs(rows).max(axis=1), out=peak)
        norm = np.sqrt(sq)
        norm[norm == 0] = 1.0  # a direction the frames do not span: a zero row
        q, scales = _quantise_rows(
            lambda sl: (ut @ (x[:, sl].astype(np.float64) - mean[sl])) / norm[:, None],
            peak / norm, d, max(t, k))
        meta = {"frames_fitted": int(t)}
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
        """Positions ``[T, V, 3]`` -> latents ``[T, 1, K]``: the least-squares fit on the
        quantised basis, ``(X B^T) (B B^T)^+``, both products summed over vertex blocks."""
        x = np.asarray(positions)
        if x.dtype not in (np.float32, np.float64):
            x = x.astype(np.float64)
        if x.ndim != 3 or x.shape[1:] != (self.n_vertices, 3):
            raise TopologyMismatchError(f"positions of shape {tuple(x.shape)} for a PCA model of "
                                        f"{self.n_vertices} vertices")
        x = x.reshape(len(x), -1)
        mean = self.mean
        gram = np.zeros((self.k, self.k)) if self._gram_inv is None else None
        xb_t = np.zeros((len(x), self.k))
        for sl in _column_blocks(x.shape[1], max(len(x), self.k)):
            b = self._basis_block(sl)
            xb_t += (x[:, sl].astype(np.float64) - mean[sl]) @ b.T
            if gram is not None:
                gram += b @ b.T
        if gram is not None:
            # Rows of a fitted basis are near-orthonormal; a zero row (a direction the fit frames
            # did not span) makes the Gram singular, and its latent is then 0.
            self._gram_inv = np.linalg.pinv(gram, rcond=1e-12, hermitian=True)
        return (xb_t @ self._gram_inv).astype(np.float32)[:, None, :]

    def decode(self, latents: np.ndarray) -> np.ndarray:
        """Latents ``[T, 1, K]`` -> positions: mean + sum_k z_k basis_k in float64, component by
        component (no BLAS: the same bits whatever the machine), then one float32 cast. Run over
        vertex blocks: each value sees the same operations in the same order as in one pass."""
        z = np.asarray(latents, np.float64)
        if z.ndim != 3 or z.shape[1:] != self.latent_shape:
            raise ValueError(f"latents of shape {tuple(z.shape)} for a PCA model of latent shape "
                             f"{self.latent_shape}")
        z = z.reshape(len(z), self.k)
        d = self.mean.size
        out = np.empty((len(z), d), np.float32)
        for sl in _column_blocks(d, len(z)):
            basis = self._basis_block(sl)
            acc = np.broadcast_to(self.mean[sl].astype(np.float64), (len(z), basis.shape[1])).copy()
            for j in range(self.k):
                acc += z[:, j : j + 1] * basis[j]
            out[:, sl] = acc
        return out.reshape(len(z), self.n_vertices, 3)


def load_model(source: str | os.PathLike[str] | bytes, path: str | None = None):
    """Old name of :func:`vcm.models.loader.load_model` (kept until every caller has moved)."""
    from vcm.models.loader import load_model as load

    return load(source, path)
