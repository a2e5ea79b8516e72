"""Stanford PLY: ascii, binary_little_endian and binary_big_endian reading; binary
little-endian writing.

Our own parser (no trimesh), so vertex order is the file's and nothing is merged. The vertex
element's ``x y z`` become positions; ``red green blue`` become attribute ``rgb`` as float32
in [0, 1] (``uchar`` colours divided by 255, float colours kept). The face element's list
property (``vertex_indices`` or ``vertex_index``) gives the cells; with no face element an
``edge`` element (``vertex1 vertex2``) gives EDGE cells. Other elements are skipped.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from vcm.errors import InputError
from vcm.formats.registry import (
    Encoder,
    FrameFormat,
    MeshData,
    check_cells,
    register,
    with_path,
)
from vcm.formats.topology import CellKind, Topology

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FACE_LISTS = ("vertex_indices", "vertex_index")
_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


class _Element:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        # (name, dtype) for scalars, (name, count dtype, item dtype) for lists
        self.props: list[tuple] = []

    @property
    def has_lists(self) -> bool:
        return any(len(p) == 3 for p in self.props)


def _header(data: bytes, name: str) -> tuple[str, list[_Element], int]:
    if not data.startswith(b"ply"):
        raise InputError("empty file" if not data.strip() else "not a PLY file (no 'ply' magic)",
                         name)
    end = data.find(b"end_header")
    if end < 0:
        raise InputError("PLY header has no end_header", name)
    nl = data.find(b"\n", end)
    body = nl + 1 if nl >= 0 else len(data)
    fmt = None
    elements: list[_Element] = []
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append(_Element(tok[1], int(tok[2])))
                if elements[-1].count < 0:
                    raise ValueError("negative count")
            elif tok[0] == "property" and tok[1] == "list":
                if _TYPES[tok[2]][0] not in "iu":
                    raise ValueError("list count type must be an integer")
                elements[-1].props.append((tok[4], _TYPES[tok[2]], _TYPES[tok[3]]))
            elif tok[0] == "property":
                elements[-1].props.append((tok[2], _TYPES[tok[1]]))
        except (IndexError, KeyError, ValueError):
            raise InputError(f"malformed PLY header line {raw.strip()!r}", name) from None
    for el in elements:
        props = [p[0] for p in el.props]
        if len(set(props)) != len(props):
            raise InputError(f"element {el.name!r} names a property twice", name)
    if len({el.name for el in elements}) != len(elements):
        raise InputError("PLY header names an element twice", name)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"unsupported PLY format {fmt!r}", name)
    return fmt, elements, body


def _scalar_dtype(el: _Element, order: str) -> np.dtype:
    return np.dtype([(p[0], order + p[1]) for p in el.props])


def _read_binary(data: bytes, offset: int, el: _Element, order: str,
                 name: str) -> tuple[Any, int]:
    """(records or list-of-index-arrays result, new offset) for one binary element."""
    if not el.props:
        return {}, offset  # records of no bytes
    if not el.has_lists:
        dt = _scalar_dtype(el, order)
        end = offset + dt.itemsize * el.count
        if end > len(data):
            raise InputError(f"file is truncated in element {el.name!r}", name)
        return np.frombuffer(data, dt, el.count, offset), end
    # Fast path: every list has the same length (all triangles, all quads) -> one dtype.
    sizes: list[int] = []
    pos = offset
    for p in el.props:
        if len(p) == 2:
            pos += np.dtype(p[1]).itemsize
        else:
            break
    lst = next(p for p in el.props if len(p) == 3)
    # Every record holds at least its scalars and list counts: a count the bytes left cannot
    # hold is refused before any per-record loop or allocation (a header may claim 2^31).
    least = sum(np.dtype(p[1]).itemsize for p in el.props)
    if least * el.count > len(data) - offset:
        raise InputError(f"file is truncated in element {el.name!r}", name)
    if el.count and pos + np.dtype(lst[1]).itemsize <= len(data):
        first_n = int(np.frombuffer(data, order + lst[1], 1, pos)[0])
    else:
        first_n = -1
    if first_n >= 0 and least + first_n * np.dtype(lst[2]).itemsize <= len(data) - offset:
        fields = []
        for p in el.props:
            if len(p) == 2:
                fields.append((p[0], order + p[1]))
            else:
                fields.append((p[0] + "#n", order + p[1]))
                fields.append((p[0], order + p[2], (first_n,)))
        dt = np.dtype(fields)
        end = offset + dt.itemsize * el.count
        if end <= len(data):
            rec = np.frombuffer(data, dt, el.count, offset)
            if (rec[lst[0] + "#n"] == first_n).all():
                return {lst[0]: (rec[lst[0]].reshape(-1), np.full(el.count, first_n, np.int32))
                        }, end
    # Mixed list lengths: walk the records reading only the counts (struct is far cheaper
    # per call than numpy), then gather every index at once.
    steps = []  # per property: (scalar size, None) or (count format, item size, is target)
    for p in el.props:
        if len(p) == 2:
            steps.append((np.dtype(p[1]).itemsize, None, False))
        else:
            steps.append((np.dtype(p[1]).itemsize, order + _STRUCT[p[1]], p[0] == lst[0],
                          np.dtype(p[2]).itemsize))
    starts: list[int] = []
    pos = offset
    unpack = struct.unpack_from
    try:
        for _ in range(el.count):
            for step in steps:
                if step[1] is None:
                    pos += step[0]
                    continue
                n = unpack(step[1], data, pos)[0]
                if n < 0:
                    raise InputError(f"negative list length {n} in element {el.name!r}", name)
                pos += step[0]
                if step[2]:
                    starts.append(pos)
                    sizes.append(n)
                pos += n * step[3]
    except struct.error:
        raise InputError(f"file is truncated in element {el.name!r}", name) from None
    if pos > len(data):
        raise InputError(f"file is truncated in element {el.name!r}", name)
    counts = np.asarray(sizes, np.int64)
    item = np.dtype(order + lst[2])
    first = np.repeat(np.asarray(starts, np.int64), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    at = first + local * item.itemsize
    raw = np.frombuffer(data, np.uint8)
    flat = np.stack([raw[at + k] for k in range(item.itemsize)], 1).copy().view(item).ravel()
    return {lst[0]: (flat, counts.astype(np.int32))}, pos


def _read_ascii(lines: list[bytes], start: int, el: _Element,
                name: str) -> tuple[Any, int]:
    block = lines[start:start + el.count]
    if len(block) < el.count:
        raise InputError(f"file is truncated in element {el.name!r}", name)
    text = b"\n".join(block)
    try:
        vals = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"malformed value in element {el.name!r}", name) from None
    counts = np.array([len(b.split()) for b in block], np.int64)
    if not el.has_lists:
        k = len(el.props)
        # Row by row: with only the total checked, a value missing from one row and extra
        # on another would shift every value between them silently.
        if (counts != k).any():
            raise InputError(f"element {el.name!r} has rows of the wrong length", name)
        table = vals.reshape(el.count, k)
        return {p[0]: table[:, i] for i, p in enumerate(el.props)}, start + el.count
    lst = next(p for p in el.props if len(p) == 3)
    if not el.count:
        return {lst[0]: (np.zeros(0, np.int64), np.zeros(0, np.int32))}, start
    n_scalar_before = el.props.index(lst)
    if len(el.props) == 1 or all(len(p) == 2 for p in el.props if p is not lst):
        # Vectorised: the count token of each row sits after the scalars before it.
        n_after = len(el.props) - 1 - n_scalar_before
        if (counts < n_scalar_before + 1 + n_after).any():
            raise InputError(f"element {el.name!r} has rows of the wrong length", name)
        row_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        n_raw = vals[row_start + n_scalar_before]
        if not (counts == n_raw + 1 + n_scalar_before + n_after).all():
            raise InputError(f"element {el.name!r} has rows of the wrong length", name)
        n = n_raw.astype(np.int64)  # equal to a token count: a whole number, never negative
        base = np.repeat(row_start + n_scalar_before + 1, n)
        local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        # Indices stay float64 here: _indices checks they are whole and in range.
        return {lst[0]: (vals[base + local], n.astype(np.int32))}, \
            start + el.count
    raise InputError(f"element {el.name!r} has several list properties", name)


def parse(data: bytes, name: str = "<ply>") -> MeshData:
    """Parse PLY bytes (any of the three encodings)."""
    fmt, elements, body = _header(data, name)
    order = "<" if fmt == "binary_little_endian" else ">"
    got: dict[str, object] = {}
    if fmt == "ascii":
        lines = [ln for ln in data[body:].split(b"\n") if ln.strip()]
        at = 0
        for el in elements:
            got[el.name], at = _read_ascii(lines, at, el, name)
    else:
        at = body
        for el in elements:
            got[el.name], at = _read_binary(data, at, el, order, name)
    vert = got.get("vertex")
    if vert is None:
        raise InputError("no vertex element", name)
    try:
        pos = np.stack([np.asarray(vert[c], np.float32) for c in "xyz"], axis=1)
    except (KeyError, ValueError):
        raise InputError("vertex element has no x, y, z properties", name) from None
    n = pos.shape[0]
    if n == 0:
        raise InputError("no vertices", name)
    attrs: dict[str, np.ndarray] = {}
    vprops = {p[0]: p[1] for p in next(e for e in elements if e.name == "vertex").props}
    if all(c in vprops for c in ("red", "green", "blue")):
        rgb = np.stack([np.asarray(vert[c], np.float32) for c in ("red", "green", "blue")], 1)
        if vprops["red"] == "u1":
            rgb /= 255.0
        attrs["rgb"] = rgb
    try:
        topo = _topology(got, n, name)
    except InputError as err:
        raise with_path(err, name) from None
    return MeshData(pos, topo, attrs, None)


def _indices(values: np.ndarray, n: int, name: str) -> np.ndarray:
    """Vertex indices as int64, each checked before any integer cast: a fraction (ascii, or
    a float property) would be truncated and a value past int32 wrapped into range."""
    values = np.asarray(values)
    if values.dtype.kind == "f":
        off = (values != np.floor(values)) | ~(values >= 0) | (values >= n)
    else:
        off = (values < 0) | (values >= n)
    if off.any():
        bad = values[np.flatnonzero(off)[0]]
        raise InputError(f"cell index out of range (vertices 0..{n - 1}, found {bad:g})", name)
    return values.astype(np.int64)


def _topology(got: dict, n: int, name: str) -> Topology:
    face = got.get("face")
    if isinstance(face, dict):
        key = next((k for k in _FACE_LISTS if k in face), None)
        if key is not None:
            flat, sizes = face[key]
            flat = _indices(np.asarray(flat), n, name)
            if sizes.size and int(sizes.min()) < 3:
                bad = int(np.argmax(sizes < 3))
                raise InputError(f"face {bad} has {int(sizes[bad])} corners", name)
            if sizes.size and (sizes == 3).all():
                return Topology(n, CellKind.TRIANGLE, flat.reshape(-1, 3))
            if sizes.size and (sizes == 4).all():
                return Topology(n, CellKind.QUAD, flat.reshape(-1, 4))
            if sizes.size:
                return Topology(n, CellKind.POLYGON, flat, sizes)
    edge = got.get("edge")
    if edge is not None:
        try:
            e = np.stack([np.asarray(edge["vertex1"]), np.asarray(edge["vertex2"])], 1)
        except (KeyError, TypeError, ValueError):
            e = None
        if e is not None and len(e):
            return Topology(n, CellKind.EDGE, _indices(e, n, name))
    raise InputError("no faces (face element with vertex_indices) or edges", name)


def parse_positions(data: bytes, name: str, first: MeshData, first_name: str) -> np.ndarray:
    """Positions of a later frame, its cells compared with ``first``'s (binary PLY parses at
    memory speed, so the full parse is the cheap check here)."""
    frame = parse(data, name)
    check_cells(frame.topology, name, first, first_name)
    return frame.positions


def _polygon_records(cells: np.ndarray, sizes: np.ndarray) -> bytes:
    """``uchar count, int32 * count`` records for variable-size faces, vectorised."""
    rec = 1 + 4 * sizes.astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(rec)[:-1]])
    buf = np.zeros(int(rec.sum()), np.uint8)
    buf[starts] = sizes
    corner_start = np.repeat(np.cumsum(sizes) - sizes, sizes)
    local = np.arange(cells.size) - corner_start
    pos = np.repeat(starts + 1, sizes) + 4 * local
    b4 = cells.astype("<i4").view(np.uint8).reshape(-1, 4)
    for k in range(4):
        buf[pos + k] = b4[:, k]
    return buf.tobytes()


def make_encoder(topology: Topology) -> Encoder:
    """An ``encode(positions, attributes) -> bytes`` writing binary little-endian PLY."""
    kind = topology.kind
    if kind is CellKind.TETRA:
        raise InputError("PLY cannot store tetrahedra; write .vtu, .msh or .npz")
    n = topology.n_vertices
    if kind is CellKind.EDGE:
        cell_head = f"element edge {topology.n_cells}\nproperty int vertex1\nproperty int vertex2\n"
        cell_bytes = topology.cells.astype("<i4").tobytes()
    elif kind is CellKind.POLYGON:
        if int(topology.sizes.max(initial=0)) > 255:
            raise InputError("PLY writer: a face has more than 255 corners")
        cell_head = f"element face {topology.n_cells}\nproperty list uchar int vertex_indices\n"
        cell_bytes = _polygon_records(topology.cells, topology.sizes)
    else:
        k = topology.cells.shape[1]
        cell_head = f"element face {topology.n_cells}\nproperty list uchar int vertex_indices\n"
        rec = np.empty(topology.n_cells, np.dtype([("n", "u1"), ("i", "<i4", (k,))]))
        rec["n"] = k
        rec["i"] = topology.cells
        cell_bytes = rec.tobytes()

    def encode(positions: np.ndarray, attributes: dict[str, np.ndarray] | None = None) -> bytes:
        rgb = (attributes or {}).get("rgb")
        with_rgb = rgb is not None and np.shape(rgb) == (n, 3)
        head = "ply\nformat binary_little_endian 1.0\ncomment written by vcm\n"
        head += f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        if with_rgb:
            head += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            rec = np.empty(n, np.dtype([("p", "<f4", (3,)), ("c", "u1", (3,))]))
            rec["p"] = positions
            c = np.asarray(rgb)
            # float colours are in [0, 1]; integer ones are already 0..255
            c = c if np.issubdtype(c.dtype, np.integer) else np.rint(c.astype(np.float64) * 255)
            rec["c"] = np.clip(c, 0, 255)
            vbytes = rec.tobytes()
        else:
            vbytes = np.ascontiguousarray(positions, "<f4").tobytes()
        head += cell_head + "end_header\n"
        return head.encode("ascii") + vbytes + cell_bytes

    return encode


FORMAT = FrameFormat(
    name="ply",
    extensions=(".ply",),
    parse=parse,
    parse_positions=parse_positions,
    make_encoder=make_encoder,
    writes_kinds=frozenset({"triangle", "quad", "polygon", "edge"}),
    description="Stanford PLY (ascii/binary read, binary little-endian write)",
)
register(FORMAT)
