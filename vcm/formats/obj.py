"""Wavefront OBJ: ``v`` and ``f`` (or ``l``) lines; everything else is ignored.

Reading is a hot path (a sequence is often thousands of OBJ files), so no Python loop runs
per line: in the usual layout (all ``v`` lines in one run, all ``f`` lines in another) each
run is cut out with ``find``/``rfind``, its tags blanked, and parsed by one
``np.fromstring`` call. Frames after the first compare their ``f`` lines' raw bytes with
the first frame's (a memcmp) instead of parsing them. Other layouts (interleaved ``vn``
lines, say) take a line-by-line path. Vertices are never merged or reordered: vertex ``i``
of the file is vertex ``i`` of the mesh.

- ``v x y z [w]`` and ``v x y z r g b`` (colours kept as attribute ``rgb`` when every vertex
  has them); ``f a b c ...`` with ``a``, ``a/t``, ``a//n``, ``a/t/n`` corners and negative
  (relative) indices. Triangle-only files give TRIANGLE, quad-only QUAD, mixed POLYGON.
- ``l`` lines (polylines, split into segments) give EDGE cells, only when there are no faces.
- Writer: ``v`` with ``%.9g`` (nine significant digits round-trip every float32 exactly;
  formatted by :func:`vcm.formats.numtext.rows_text`, the same bytes without a Python call
  per number) and 1-based ``f`` lines in the original corner order.
"""

from __future__ import annotations

import re
import warnings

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

_SLASH_TAIL = re.compile(rb"/\S*")


def _numbers(text: bytes, dtype: type, name: str, what: str) -> np.ndarray:
    """Whitespace-separated numbers in ``text``; InputError naming the first bad token."""
    with warnings.catch_warnings():
        # np.fromstring only *warns* when it stops early on a malformed token.
        warnings.simplefilter("error")
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except (DeprecationWarning, ValueError):
            pass
    for tok in text.split():
        try:
            dtype(tok)
        except ValueError:
            raise InputError(f"malformed {what} value {tok[:40].decode(errors='replace')!r}",
                             name) from None
    return np.array(text.split(), dtype=dtype)  # pragma: no cover - fromstring quirk


def _floats(text: bytes, name: str) -> np.ndarray:
    """float32 values of the numbers in ``text``.

    Parsed as float64, then rounded once to float32 (the same values as trimesh or
    ``float()``). ``np.fromstring`` is the fastest parser numpy has: integer tricks (parse
    the digits as int64, then scale) measured no faster once their bookkeeping is paid for.
    """
    return _numbers(text, np.float64, name, "vertex").astype(np.float32)


def _block(data: bytes, tag: bytes) -> tuple[bytes, int] | None:
    """The lines starting with ``tag`` when they form one contiguous run (the usual layout):
    ``(bytes from the first to the end of the last, line count)``; ``(b"", 0)`` when there
    are none; ``None`` when other lines are interleaved (the caller falls back to lines)."""
    if data.startswith(tag):
        start = 0
    else:
        start = data.find(b"\n" + tag) + 1
        if start == 0:
            return b"", 0
    last = data.rfind(b"\n" + tag) + 1  # 0 when the only such line is the first one
    end = data.find(b"\n", max(last, start))
    block = data[start:end if end >= 0 else len(data)]
    n = block.count(b"\n" + tag) + 1
    if block.count(b"\n") + 1 != n:
        return None
    return block, n


def _region(data: bytes, tag: bytes) -> bytes:
    """Bytes from the first ``tag`` line to the end of the last one (other lines included)."""
    start = 0 if data.startswith(tag) else data.find(b"\n" + tag) + 1
    if start == 0 and not data.startswith(tag):
        return b""
    end = data.find(b"\n", data.rfind(b"\n" + tag) + 1)
    return data[start:end if end >= 0 else len(data)]


def _split(data: bytes) -> tuple[list[bytes], list[bytes]]:
    """The payloads (after the tag) of the ``v`` and ``f`` lines, line by line (slow path)."""
    lines = data.split(b"\n")
    vlines = [ln[2:] for ln in lines if ln[:2] == b"v "]
    flines = [ln[2:] for ln in lines if ln[:2] == b"f "]
    return vlines, flines


def _table(vals: np.ndarray, n: int, k: int) -> tuple[np.ndarray, np.ndarray | None]:
    table = vals.reshape(n, k)
    rgb = table[:, 3:6].astype(np.float32) if k == 6 else None
    return table[:, :3].astype(np.float32), rgb


def _positions(vlines: list[bytes], name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``[V, 3]`` float32 positions and ``[V, 3]`` colours (or ``None``), line by line."""
    n = len(vlines)
    # Parse as float64, then round once to float32: the float32 nearest the decimal text.
    vals = _numbers(b"\n".join(vlines), np.float64, name, "vertex")
    k = vals.size // n if n else 0
    if k >= 3 and vals.size == n * k and len(vlines[0].split()) == k:
        counts = _token_counts(b"\n".join(vlines), n)
        if (counts == k).all():
            return _table(vals, n, k)
    # Rows of different lengths: take x y z of each and drop colours (not on every vertex).
    out = np.empty((n, 3), np.float32)
    for i, ln in enumerate(vlines):
        row = ln.split()
        if len(row) < 3:
            raise InputError(f"vertex {i + 1} has {len(row)} coordinates, not 3", name)
        out[i] = _numbers(b" ".join(row[:3]), np.float64, name, "vertex")
    return out, None


def _block_positions(block: bytes, n: int,
                     name: str) -> tuple[np.ndarray, np.ndarray | None] | None:
    """Positions from a contiguous ``v`` block (the fast path), or ``None`` when its rows
    are not all as long as the first (every row's numbers are counted: a total alone lets
    a number slip from one row into the next)."""
    nl = block.find(b"\n")
    k = len(block[:nl if nl >= 0 else len(block)].split()) - 1
    # Numbers never contain "v", so blanking every "v" leaves just the numbers (or, in an
    # unusual layout, fails to parse: then the caller takes the line-by-line path). A "v"
    # inside a number ("1v") would be blanked too: then the strict line path judges it.
    if block.count(b"v") != n:
        return None
    try:
        vals = _floats(block.replace(b"v", b" "), name)
    except InputError:
        return None
    if k < 3 or vals.size != n * k:
        return None
    if not (_token_counts(block, n) == k + 1).all():
        return None
    return _table(vals, n, k)


def _token_counts(text: bytes, n_lines: int) -> np.ndarray:
    """Whitespace-separated tokens on each ``\\n``-separated line of ``text``, vectorised."""
    buf = np.frombuffer(text, np.uint8)
    ws = buf <= 32
    starts = ~ws
    starts[1:] &= ws[:-1]
    first_tokens = np.flatnonzero(starts)
    newlines = np.flatnonzero(buf == 10)
    # tokens before each line end, differenced: tokens per line
    before = np.searchsorted(first_tokens, newlines)
    ends = np.concatenate([before, [first_tokens.size]])
    counts = np.diff(ends, prepend=0)
    if counts.size < n_lines:
        counts = np.concatenate([counts, np.zeros(n_lines - counts.size, counts.dtype)])
    return counts[:n_lines].astype(np.int32)


def _relative_base(data: bytes) -> np.ndarray:
    """Vertices defined before each ``f`` line (for negative, relative indices)."""
    base, count = [], 0
    for ln in data.split(b"\n"):
        tag = ln[:2]
        if tag == b"v ":
            count += 1
        elif tag == b"f ":
            base.append(count)
    return np.asarray(base, np.int64)


def _faces(text: bytes, n_faces: int, n_vertices: int, data: bytes, name: str) -> Topology:
    """Cells from ``n_faces`` newline-separated corner lists (tags already removed)."""
    sizes = _token_counts(text, n_faces)
    if b"/" in text:
        text = _SLASH_TAIL.sub(b"", text)  # keep the vertex index of each a/t/n corner
    idx = _numbers(text, np.int64, name, "face index")
    if idx.size != int(sizes.sum()):
        raise InputError("malformed face line", name)
    small = np.flatnonzero(sizes < 3)
    if small.size:
        raise InputError(f"face {int(small[0])} has {int(sizes[small[0]])} corners", name)
    if (idx < 0).any():
        base = np.repeat(_relative_base(data), sizes)
        idx = np.where(idx < 0, base + idx + 1, idx)
    bad = np.flatnonzero((idx < 1) | (idx > n_vertices))
    if bad.size:
        face = int(np.searchsorted(np.cumsum(sizes), bad[0], side="right"))
        raise InputError(
            f"face {face} refers to vertex {int(idx[bad[0]])} but there are {n_vertices} "
            "vertices (OBJ indices start at 1)", name)
    idx -= 1
    if (sizes == 3).all():
        return Topology(n_vertices, CellKind.TRIANGLE, idx.reshape(-1, 3))
    if (sizes == 4).all():
        return Topology(n_vertices, CellKind.QUAD, idx.reshape(-1, 4))
    return Topology(n_vertices, CellKind.POLYGON, idx, sizes)


def _lines(data: bytes, n_vertices: int, name: str) -> Topology | None:
    segs: list[tuple[int, int]] = []
    for ln in data.split(b"\n"):
        if ln[:2] != b"l ":
            continue
        try:
            ids = [int(t.split(b"/")[0]) for t in ln[2:].split()]
        except ValueError:
            raise InputError(f"malformed line {ln[:40].decode(errors='replace')!r}",
                             name) from None
        ids = [i - 1 if i > 0 else n_vertices + i for i in ids]
        segs.extend(zip(ids[:-1], ids[1:], strict=True))
    if not segs:
        return None
    bad = next((i for s in segs for i in s if not 0 <= i < n_vertices), None)
    if bad is not None:
        raise InputError(f"a line refers to vertex {bad + 1} but there are {n_vertices} "
                         "vertices", name)
    try:
        return Topology(n_vertices, CellKind.EDGE, np.asarray(segs, np.int64))
    except InputError as err:
        raise with_path(err, name) from None


def _cells_key(data: bytes, edges: bool) -> bytes:
    # The raw bytes of the face lines (and, for a mesh of lines, the l lines): equal bytes
    # mean equal cells, no parsing needed, and comparing them (memcmp) beats hashing them.
    key = _region(data, b"f ")
    return key + b"\0l:" + _region(data, b"l ") if edges else key


def parse(data: bytes, name: str = "<obj>") -> MeshData:
    """Parse OBJ bytes fully (positions, cells, ``rgb`` colours when present)."""
    if b"\t" in data:
        data = data.replace(b"\t", b" ")
    vb, fb = _block(data, b"v "), _block(data, b"f ")
    got = _block_positions(vb[0], vb[1], name) if vb and vb[1] else None
    # As for "v" above: an "f" anywhere but the tags ("1f") is for the line path to refuse.
    if got is None or fb is None or fb[0].count(b"f") != fb[1]:
        vlines, flines = _split(data)
        if not vlines:
            raise InputError("empty file" if not data.strip() else "no vertices ('v' lines)",
                             name)
        got = _positions(vlines, name)
        ftext, nf = b"\n".join(flines), len(flines)
    else:
        ftext, nf = fb[0].replace(b"f", b" "), fb[1]
    pos, rgb = got
    n = pos.shape[0]
    if nf:
        topo = _faces(ftext, nf, n, data, name)
    else:
        topo = _lines(data, n, name)
        if topo is None:
            raise InputError("no faces ('f' lines) or lines ('l' lines)", name)
    attrs = {"rgb": rgb} if rgb is not None else {}
    return MeshData(pos, topo, attrs, _cells_key(data, topo.kind is CellKind.EDGE))


def parse_positions(data: bytes, name: str, first: MeshData, first_name: str) -> np.ndarray:
    """Positions of a later frame (the hot path). Its faces are checked against ``first``'s
    by comparing the raw ``f`` lines; only when those bytes differ (other texture indices,
    say) are the faces parsed and compared."""
    if b"\t" in data:
        data = data.replace(b"\t", b" ")
    key = _cells_key(data, first.topology.kind is CellKind.EDGE)
    # Negative (relative) indices depend on where the v lines stand, which equal face bytes
    # do not show: such files are parsed in full.
    if key != first.cells_key or b"-" in key:
        frame = parse(data, name)
        check_cells(frame.topology, name, first, first_name)
        return frame.positions
    # The same checks as the first frame's parse (contiguous block, every row as long as the
    # first): a later frame is read exactly as it would be on its own.
    vb = _block(data, b"v ")
    if vb is not None:
        check_vertex_count(vb[1], name, first, first_name)
        got = _block_positions(vb[0], vb[1], name) if vb[1] else None
        if got is not None:
            return got[0]
    vlines, _ = _split(data)
    check_vertex_count(len(vlines), name, first, first_name)
    return _positions(vlines, name)[0]


def _face_block(topology: Topology) -> bytes:
    kind = topology.kind
    if kind is CellKind.EDGE:
        c = topology.cells + 1
        return (("l %d %d\n" * len(c)) % tuple(c.ravel().tolist())).encode()
    if kind is CellKind.POLYGON:
        flat = (topology.cells + 1).tolist()
        out, o = [], 0
        for s in topology.sizes.tolist():
            out.append("f " + " ".join(map(str, flat[o:o + s])))
            o += s
        return ("\n".join(out) + "\n").encode() if out else b""
    c = topology.cells + 1
    k = c.shape[1]
    return ((("f" + " %d" * k + "\n") * len(c)) % tuple(c.ravel().tolist())).encode()


def make_encoder(topology: Topology) -> Encoder:
    """An ``encode(positions, attributes) -> bytes`` for frames of ``topology``."""
    if topology.kind is CellKind.TETRA:
        raise InputError("OBJ cannot store tetrahedra; write .vtu, .msh or .npz")
    faces = _face_block(topology)
    n = topology.n_vertices

    def encode(positions: np.ndarray, attributes: dict[str, np.ndarray] | None = None) -> bytes:
        rgb = (attributes or {}).get("rgb")
        if rgb is not None and np.shape(rgb) == (n, 3):
            rgb = np.asarray(rgb)
            if np.issubdtype(rgb.dtype, np.integer):  # 0..255 colours; OBJ's are 0..1
                rgb = rgb / np.float32(255)
            table = np.concatenate([positions, rgb], axis=1)
        else:
            table = positions
        # Nine significant digits identify a float32; rows_text gives "%.9g"'s bytes.
        return rows_text(np.asarray(table, np.float32), b"v ") + faces

    def encode_frames(block: np.ndarray) -> list[bytes]:
        """Frames ``[B, V, 3]`` without attributes, a few per formatting call."""
        return [verts + faces for verts in frames_text(block, b"v ")]

    encode.frames = encode_frames  # type: ignore[attr-defined]  # see iter_encoded_frames
    return encode


FORMAT = FrameFormat(
    name="obj",
    extensions=(".obj",),
    parse=parse,
    parse_positions=parse_positions,
    make_encoder=make_encoder,
    writes_kinds=frozenset({"triangle", "quad", "polygon", "edge"}),
    description="Wavefront OBJ (v/f lines; quads and n-gons kept)",
)
register(FORMAT)
