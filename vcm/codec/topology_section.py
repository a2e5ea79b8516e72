"""The topology section of a ``.vcm`` stream: the mesh's cells, so a stream decodes alone.

Cells are coded as small integers: the first corner of each cell as the difference from the
previous cell's first corner, the other corners as differences from their cell's first
corner (meshes list neighbouring cells near each other), entropy coded with one context per
corner position. The reader rebuilds the :class:`~vcm.formats.Topology` and checks its hash
against the stream header's, so a damaged section can never yield a wrong mesh. Byte layout:
docs/format.md, "Topology section".
"""

from __future__ import annotations

import struct

import numpy as np

from vcm.codec.entropy import ByteReader, decode_ints, encode_ints
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology

#: Most cell corners a section may declare (checked before decoding; docs/security.md).
MAX_INDICES = 1 << 27
#: Corner contexts: positions 0..6, then one for the rest (polygons).
_N_CTX = 8


def _corner_positions(topology: Topology) -> np.ndarray:
    if topology.sizes is None:
        k = topology.cells.shape[1]
        return np.tile(np.arange(k), topology.n_cells)
    starts = np.repeat(np.cumsum(topology.sizes) - topology.sizes, topology.sizes)
    return np.arange(topology.cells.size) - starts


def _symbols(flat: np.ndarray, pos: np.ndarray) -> np.ndarray:
    flat = flat.astype(np.int64)
    first_idx = np.flatnonzero(pos == 0)
    first = flat[first_idx]
    owner = np.cumsum(pos == 0) - 1
    s = flat - first[owner]
    s[first_idx] = np.diff(first, prepend=0)
    return s


def encode_topology(topology: Topology) -> bytes:
    """The section payload for ``topology``."""
    flat = topology.cells.reshape(-1)
    pos = _corner_positions(topology)
    head = struct.pack("<BIII", topology.kind.code, topology.n_vertices, topology.n_cells, flat.size)
    parts = [head]
    if topology.sizes is not None:
        parts.append(encode_ints(topology.sizes.astype(np.int64)))
    if flat.size:
        parts.append(encode_ints(_symbols(flat, pos), np.minimum(pos, _N_CTX - 1), _N_CTX))
    return b"".join(parts)


def decode_topology(payload: bytes, n_vertices: int, expected_hash: bytes, what: str) -> Topology:
    """Rebuild the topology from a section payload; raises :class:`StreamError` if damaged."""
    r = ByteReader(payload, what=f"{what}: topology section")
    code, nv, n_cells, n_idx = r.unpack("BIII")
    try:
        kind = CellKind.from_code(code)
    except ValueError:
        raise StreamError(f"{what}: topology section has an unknown cell kind {code}") from None
    if nv != n_vertices or n_idx > MAX_INDICES or n_cells > n_idx:
        raise StreamError(f"{what}: topology section disagrees with the header (corrupt)")
    sizes = None
    if kind is CellKind.POLYGON:
        sizes = decode_ints(r, n_cells)
        if sizes.size and (sizes.min() < 3 or int(sizes.sum()) != n_idx):
            raise StreamError(f"{what}: topology section has invalid polygon sizes (corrupt)")
    elif n_cells * kind.corners != n_idx:
        raise StreamError(f"{what}: topology section cell count does not match (corrupt)")
    if n_idx:
        if sizes is None:
            pos = np.tile(np.arange(kind.corners), n_cells)
        else:
            pos = np.arange(n_idx) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        s = decode_ints(r, n_idx, np.minimum(pos, _N_CTX - 1), _N_CTX)
        first_idx = np.flatnonzero(pos == 0)
        first = np.cumsum(s[first_idx])
        owner = np.cumsum(pos == 0) - 1
        flat = s + first[owner]
        flat[first_idx] = first
    else:
        flat = np.zeros(0, np.int64)
    if r.remaining():
        raise StreamError(f"{what}: topology section has trailing bytes (corrupt)")
    if flat.size and (flat.min() < 0 or flat.max() >= nv):
        raise StreamError(f"{what}: topology section has out-of-range vertex indices (corrupt)")
    topo = Topology(nv, kind, flat.astype(np.int32), None if sizes is None else sizes.astype(np.int32))
    if topo.hash_bytes() != expected_hash:
        raise StreamError(f"{what}: topology section does not match the stream's topology hash")
    return topo
