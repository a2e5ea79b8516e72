"""Object File Format (OFF), ascii: ``OFF``, ``V F E``, V vertex rows, F face rows
``n i1 .. in [colour]``. ``COFF`` vertex colours become attribute ``rgb`` (float32 in [0, 1]).
Indices are 0-based; vertex order is kept.
"""

from __future__ import annotations

import hashlib
import re

import numpy as np

from vcm.errors import InputError
from vcm.formats.numtext import frames_text, rows_text
from vcm.formats.registry import (
    Encoder,
    FrameFormat,
    MeshData,
    check_cells,
    check_vertex_count,
    register,
    with_path,
)
from vcm.formats.topology import CellKind, Topology

_COMMENT = re.compile(rb"#[^\n]*")
_HEADER = re.compile(r"^(ST)?C?N?4?n?OFF(BINARY)?$")


def _layout(data: bytes, name: str) -> tuple[str, int, int, list[bytes], list[bytes]]:
    """(header keyword, V, F, vertex rows, face rows)."""
    if b"#" in data:
        data = _COMMENT.sub(b"", data)
    lines = [ln for ln in data.split(b"\n") if ln.strip()]
    if not lines:
        raise InputError("empty file", name)
    head = lines[0].split()
    word = head[0].decode("ascii", errors="replace")
    if not _HEADER.match(word):
        raise InputError(f"not an OFF file (starts with {word[:20]!r})", name)
    if word.endswith("BINARY"):
        raise InputError("binary OFF is not supported; use ascii OFF", name)
    counts, rest = head[1:], lines[1:]
    if len(counts) < 2:
        if not rest:
            raise InputError("OFF header has no vertex/face counts", name)
        counts, rest = rest[0].split(), rest[1:]
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise InputError("malformed OFF counts line", name) from None
    if nv < 0 or nf < 0:
        raise InputError(f"OFF header has negative counts ({nv} vertices, {nf} faces)", name)
    if len(rest) < nv + nf:
        raise InputError(f"file is truncated: header says {nv} vertices and {nf} faces, "
                         f"found {len(rest)} data lines", name)
    return word, nv, nf, rest[:nv], rest[nv:nv + nf]


def _vertices(word: str, rows: list[bytes], name: str) -> tuple[np.ndarray, np.ndarray | None]:
    n = len(rows)
    if n == 0:
        raise InputError("no vertices", name)
    try:
        vals = np.array(b" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        raise InputError("malformed vertex value", name) from None
    k = vals.size // n
    # Every row's count, not just the first's: with only the total checked, a number
    # missing from one row and extra on another would shift coordinates silently.
    if vals.size == n * k and k >= 3 and all(len(r.split()) == k for r in rows):
        table = vals.reshape(n, k)
        rgb = None
        if "C" in word.replace("OFF", "") and k >= 6:
            rgb = table[:, 3:6].astype(np.float32)
            if rgb.size and rgb.max() > 1.0:
                rgb /= 255.0
        return table[:, :3].astype(np.float32), rgb
    out = np.empty((n, 3), np.float32)
    for i, row in enumerate(rows):
        tok = row.split()
        if len(tok) < 3:
            raise InputError(f"vertex {i} has {len(tok)} coordinates, not 3", name)
        out[i] = np.array(tok[:3], np.float64)
    return out, None


def _faces(rows: list[bytes], n_vertices: int, name: str) -> Topology:
    if not rows:
        raise InputError("no faces", name)
    counts = np.array([len(r.split()) for r in rows], np.int64)
    try:
        vals = np.array(b" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        raise InputError("malformed face value", name) from None
    row_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    head = vals[row_start]
    bad = np.flatnonzero((head < 3) | (head + 1 > counts) | (head != np.floor(head)))
    if bad.size:
        raise InputError(f"face {int(bad[0])} is malformed ({head[bad[0]]:g} corners, "
                         f"{int(counts[bad[0]]) - 1} values)", name)
    sizes = head.astype(np.int64)
    base = np.repeat(row_start + 1, sizes)
    local = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    vidx = vals[base + local]
    # Checked as floats: a fraction would be truncated and a value past int32 wrapped by the
    # integer casts below, either landing silently on a valid vertex.
    off = np.flatnonzero((vidx != np.floor(vidx)) | (vidx < 0) | (vidx >= n_vertices))
    if off.size:
        raise InputError(f"cell index out of range (vertices 0..{n_vertices - 1}, found "
                         f"{vidx[off[0]]:g})", name)
    idx = vidx.astype(np.int64)
    try:
        if sizes.size and (sizes == 3).all():
            return Topology(n_vertices, CellKind.TRIANGLE, idx.reshape(-1, 3))
        if sizes.size and (sizes == 4).all():
            return Topology(n_vertices, CellKind.QUAD, idx.reshape(-1, 4))
        if sizes.size:
            return Topology(n_vertices, CellKind.POLYGON, idx, sizes.astype(np.int32))
    except InputError as err:
        raise with_path(err, name) from None
    raise InputError("no faces", name)


def _key(rows: list[bytes]) -> bytes:
    return hashlib.blake2b(b"\n".join(rows), digest_size=16).digest()


def parse(data: bytes, name: str = "<off>") -> MeshData:
    """Parse ascii OFF bytes."""
    word, _, _, vrows, frows = _layout(data, name)
    pos, rgb = _vertices(word, vrows, name)
    topo = _faces(frows, pos.shape[0], name)
    return MeshData(pos, topo, {"rgb": rgb} if rgb is not None else {}, _key(frows))


def parse_positions(data: bytes, name: str, first: MeshData, first_name: str) -> np.ndarray:
    """Positions of a later frame; faces checked by a hash of the face rows."""
    word, nv, _, vrows, frows = _layout(data, name)
    check_vertex_count(nv, name, first, first_name)
    if _key(frows) != first.cells_key:
        frame = parse(data, name)
        check_cells(frame.topology, name, first, first_name)
        return frame.positions
    return _vertices(word, vrows, name)[0]


def make_encoder(topology: Topology) -> Encoder:
    """An ``encode(positions, attributes) -> bytes`` writing ascii OFF (``%.9g``)."""
    if topology.kind not in (CellKind.TRIANGLE, CellKind.QUAD, CellKind.POLYGON):
        raise InputError(f"OFF cannot store {topology.kind.value} cells; write .npz or .vtu")
    if topology.kind is CellKind.POLYGON:
        flat = topology.cells.tolist()
        rows, o = [], 0
        for s in topology.sizes.tolist():
            rows.append(f"{s} " + " ".join(map(str, flat[o:o + s])))
            o += s
        faces = ("\n".join(rows) + "\n").encode()
    else:
        c = topology.cells
        k = c.shape[1]
        faces = (((f"{k}" + " %d" * k + "\n") * len(c)) % tuple(c.ravel().tolist())).encode()
    n = topology.n_vertices
    head = f"OFF\n{n} {topology.n_cells} 0\n".encode()

    def encode(positions: np.ndarray, attributes: dict[str, np.ndarray] | None = None) -> bytes:
        return head + rows_text(np.asarray(positions, np.float32).reshape(n, 3)) + faces

    def encode_frames(block: np.ndarray) -> list[bytes]:
        """Frames ``[B, V, 3]``, a few per formatting call."""
        return [head + verts + faces for verts in frames_text(block)]

    encode.frames = encode_frames  # type: ignore[attr-defined]  # see iter_encoded_frames
    return encode


FORMAT = FrameFormat(
    name="off",
    extensions=(".off",),
    parse=parse,
    parse_positions=parse_positions,
    make_encoder=make_encoder,
    writes_kinds=frozenset({"triangle", "quad", "polygon"}),
    description="Object File Format, ascii",
)
register(FORMAT)
