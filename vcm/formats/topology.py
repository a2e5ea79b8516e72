"""Mesh connectivity: cell kinds, the :class:`Topology` type and the topology hash.

The topology hash identifies connectivity independent of positions; its canonical byte
encoding is specified in ``docs/format.md`` ("Topology hash"). Change nothing here without
changing the spec and bumping the domain tag.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from vcm.errors import InputError

#: Domain-separation tag that starts the canonical encoding (version 1 of the hash).
HASH_TAG = b"VCMTOPO1"


class CellKind(str, Enum):
    """What the cells of a mesh are. One kind per mesh; mixed tri/quad faces are POLYGON."""

    TRIANGLE = "triangle"
    QUAD = "quad"
    POLYGON = "polygon"
    TETRA = "tetra"
    EDGE = "edge"

    @property
    def code(self) -> int:
        """Stable integer code used in the topology hash and in file headers."""
        return _KIND_CODES[self]

    @classmethod
    def from_code(cls, code: int) -> CellKind:
        for kind, c in _KIND_CODES.items():
            if c == code:
                return kind
        raise ValueError(f"unknown cell kind code {code}")

    @property
    def corners(self) -> int:
        """Vertices per cell, 0 for variable-size polygons."""
        return {"triangle": 3, "quad": 4, "polygon": 0, "tetra": 4, "edge": 2}[self.value]


_KIND_CODES = {
    CellKind.TRIANGLE: 1,
    CellKind.QUAD: 2,
    CellKind.POLYGON: 3,
    CellKind.TETRA: 4,
    CellKind.EDGE: 5,
}


@dataclass
class Topology:
    """Connectivity shared by every frame of a registered sequence.

    Attributes:
        n_vertices: vertex count V (vertices may be unreferenced).
        kind: the cell kind.
        cells: int32. ``[C, k]`` for fixed-size kinds; for POLYGON the flat concatenation of
            all faces' vertex indices, with ``sizes`` giving each face's corner count.
        sizes: int32 ``[C]`` corner count per face, POLYGON only (``None`` otherwise).
    """

    n_vertices: int
    kind: CellKind
    cells: np.ndarray
    sizes: np.ndarray | None = None
    _hash: str | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.kind = CellKind(self.kind)
        self.n_vertices = int(self.n_vertices)
        self.cells = np.ascontiguousarray(self.cells, dtype=np.int32)
        if self.kind is CellKind.POLYGON:
            if self.sizes is None:
                raise ValueError("POLYGON topology needs per-face sizes")
            self.sizes = np.ascontiguousarray(self.sizes, dtype=np.int32)
            self.cells = self.cells.reshape(-1)
            if int(self.sizes.sum()) != self.cells.size:
                raise ValueError("sum of polygon sizes does not match the index count")
        else:
            k = self.kind.corners
            self.cells = self.cells.reshape(-1, k)
            self.sizes = None
        if self.cells.size and (self.cells.min() < 0 or self.cells.max() >= self.n_vertices):
            raise InputError(
                f"cell index out of range (vertices 0..{self.n_vertices - 1}, "
                f"found {int(self.cells.min())}..{int(self.cells.max())})"
            )

    # ------------------------------------------------------------------ shape
    @property
    def n_cells(self) -> int:
        return int(self.sizes.size) if self.sizes is not None else int(self.cells.shape[0])

    def polygons(self) -> list[np.ndarray]:
        """Faces as a list of index arrays (any kind)."""
        if self.sizes is None:
            return list(self.cells)
        return np.split(self.cells, np.cumsum(self.sizes)[:-1])

    def triangles(self) -> np.ndarray:
        """Triangulated surface ``[F, 3]`` (fan triangulation of quads/polygons, tet faces)."""
        if self.kind is CellKind.TRIANGLE:
            return self.cells
        if self.kind is CellKind.QUAD:
            c = self.cells
            return np.concatenate([c[:, [0, 1, 2]], c[:, [0, 2, 3]]]).astype(np.int32)
        if self.kind is CellKind.TETRA:
            c = self.cells
            faces = np.concatenate([c[:, [0, 2, 1]], c[:, [0, 1, 3]], c[:, [0, 3, 2]], c[:, [1, 2, 3]]])
            key = np.sort(faces, axis=1)
            _, idx, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
            return faces[idx[counts == 1]].astype(np.int32)  # boundary faces only
        if self.kind is CellKind.EDGE:
            return np.zeros((0, 3), np.int32)
        tris = []
        for face in self.polygons():
            for j in range(1, len(face) - 1):
                tris.append((face[0], face[j], face[j + 1]))
        return np.asarray(tris, np.int32).reshape(-1, 3)

    def cell_edges(self) -> np.ndarray:
        """Every cell's edges with repetition, ``[*, 2]`` (sorted per row)."""
        if self.kind is CellKind.EDGE:
            e = self.cells
        elif self.kind is CellKind.TETRA:
            c = self.cells
            e = np.concatenate([c[:, [a, b]] for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))])
        elif self.kind is CellKind.POLYGON:
            starts = np.concatenate([[0], np.cumsum(self.sizes)[:-1]])
            pos = np.arange(self.cells.size) - np.repeat(starts, self.sizes)
            nxt = np.where(pos + 1 == np.repeat(self.sizes, self.sizes), np.repeat(starts, self.sizes),
                           np.arange(self.cells.size) + 1)
            e = np.stack([self.cells, self.cells[nxt]], axis=1)
        else:
            c = self.cells
            e = np.stack([c, np.roll(c, -1, axis=1)], axis=2).reshape(-1, 2)
        return np.sort(e, axis=1).astype(np.int64)

    def edges(self) -> np.ndarray:
        """Unique undirected edges ``[E, 2]`` int64, each row sorted, rows sorted."""
        e = self.cell_edges()
        e = e[e[:, 0] != e[:, 1]]
        return np.unique(e, axis=0) if e.size else np.zeros((0, 2), np.int64)

    # ------------------------------------------------------------------ identity
    def canonical_bytes(self) -> bytes:
        """The canonical little-endian encoding hashed by :meth:`hash` (see docs/format.md)."""
        k = 0 if self.kind is CellKind.POLYGON else self.kind.corners
        head = HASH_TAG + struct.pack("<IIIQ", self.n_vertices, self.kind.code, k, self.n_cells)
        parts = [head]
        if self.sizes is not None:
            parts.append(self.sizes.astype("<u4").tobytes())
        parts.append(self.cells.astype("<i4").tobytes())
        return b"".join(parts)

    def hash(self) -> str:
        """SHA-256 hex digest of :meth:`canonical_bytes`."""
        if self._hash is None:
            self._hash = hashlib.sha256(self.canonical_bytes()).hexdigest()
        return self._hash

    def hash_bytes(self) -> bytes:
        """The 32-byte digest of :meth:`hash`."""
        return bytes.fromhex(self.hash())

    def same_as(self, other: Topology) -> bool:
        """True when connectivity is identical (same hash)."""
        return self.hash() == other.hash()

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict:
        """Connected components, boundary and non-manifold edge counts, unreferenced vertices."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        e = self.edges()
        n = self.n_vertices
        used = np.zeros(n, bool)
        used[self.cells.reshape(-1)] = True
        adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)) if len(e) else coo_matrix((n, n))
        n_comp, labels = connected_components(adj, directed=False)
        # Components over referenced vertices only (isolated unreferenced vertices are not parts).
        n_comp_used = len(np.unique(labels[used])) if used.any() else 0
        out = {
            "connected_components": int(n_comp_used),
            "unreferenced_vertices": int((~used).sum()),
            "edges": int(len(e)),
        }
        if self.kind in (CellKind.TRIANGLE, CellKind.QUAD, CellKind.POLYGON):
            ce = self.cell_edges()
            _, counts = np.unique(ce, axis=0, return_counts=True)
            out["boundary_edges"] = int((counts == 1).sum())
            out["nonmanifold_edges"] = int((counts > 2).sum())
        elif self.kind is CellKind.TETRA:
            surf = Topology(n, CellKind.TRIANGLE, self.triangles())
            out["boundary_faces"] = int(surf.n_cells)
            ce = surf.cell_edges()
            _, counts = np.unique(ce, axis=0, return_counts=True) if len(ce) else (None, np.zeros(0))
            out["boundary_edges"] = int((counts == 1).sum())
            out["nonmanifold_edges"] = int((counts > 2).sum())
        return out
