"""docs/format-topology.md §4 (method 3, the adaptive coding) is exact: tests/spec_reader.py,
written from the spec alone, decodes vcm's method-3 sections, and whole streams carrying one,
to the very cells (and to the same positions as vcm). vcm 0.4.0 wrote method 3; vcm now writes
method 4 (tests/test_spec_topology_m4.py) and method 3 on request, as here."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from helpers import SHARED_DATA
from spec_reader import read_stream, topology_cells

from vcm.codec import CodecParams, compress, open_stream
from vcm.codec import topology_section as ts
from vcm.codec.topology_section import encode_topology, encode_topology_methods
from vcm.formats import CellKind, Topology


@pytest.fixture
def writes_method_3(monkeypatch):
    """The writer as vcm 0.4.0's: method 3 where it now writes method 4 (same choices otherwise)."""
    monkeypatch.setattr(ts, "_ADAPTIVE_WRITTEN", ts.METHOD_ADAPTIVE)


def _grid(nx: int, ny: int, base: int = 0) -> np.ndarray:
    """Quads of an nx × ny vertex grid, row by row, vertex numbers from ``base``."""
    idx = base + np.arange(nx * ny).reshape(ny, nx)
    return np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)


def _tris(quads: np.ndarray) -> np.ndarray:
    return np.stack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], 1).reshape(-1, 3)


def _tetra(n: int) -> np.ndarray:
    """An n³-cube grid, each cube cut into 6 tetrahedra around its main diagonal."""
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    out = []
    for x in range(n):
        for y in range(n):
            for z in range(n):
                c = [idx[x + (b & 1), y + (b >> 1 & 1), z + (b >> 2)] for b in range(8)]
                for a, b in [(1, 3), (3, 2), (2, 6), (6, 4), (4, 5), (5, 1)]:
                    out.append([c[0], c[a], c[b], c[7]])
    return np.asarray(out, np.int64)


def _relabel(t: Topology, rng) -> Topology:
    """The same mesh with its vertices numbered at random (as a scanned or exported mesh may be)."""
    perm = rng.permutation(t.n_vertices)
    return Topology(t.n_vertices, t.kind, perm[t.cells], t.sizes)


def _polygons(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """A quad grid with every 5th quad split into two triangles and some pairs merged into hexagons."""
    quads = _grid(nx, ny)
    flat, sizes, skip = [], [], False
    for i, q in enumerate(quads):
        if skip:
            skip = False
            continue
        if i % 5 == 1:
            flat += [q[0], q[1], q[2], q[0], q[2], q[3]]
            sizes += [3, 3]
        elif i % 5 == 3 and (i + 1) % (nx - 1):  # the next quad on the same row
            nq = quads[i + 1]
            flat += [q[0], q[1], nq[1], nq[2], q[2], q[3]]
            sizes += [6]
            skip = True
        else:
            flat += list(q)
            sizes += [4]
    return np.asarray(flat), np.asarray(sizes)


@functools.cache
def _meshes() -> dict[str, Topology]:
    """Meshes of more than 2^12 corners: vcm writes method 3 for them (docs/format-topology.md §3.7)."""
    rng = np.random.default_rng(3)
    grid = _grid(41, 33)
    # several components, isolated vertices between them (never referenced) and at the end
    parts = [_tris(_grid(25, 20, 0)), _tris(_grid(16, 30, 530))[::-1],
             np.roll(_tris(_grid(30, 14, 1020)), 1, 1)]
    flat, sizes = _polygons(40, 30)
    meshes = {
        "triangle-grid": Topology(41 * 33, CellKind.TRIANGLE, _tris(grid)),
        "triangle-shuffled": Topology(41 * 33, CellKind.TRIANGLE, _tris(grid)[rng.permutation(2 * len(grid))]),
        "components+isolated": Topology(1460, CellKind.TRIANGLE, np.concatenate(parts)),
        "tetra": Topology(8 ** 3, CellKind.TETRA, _tetra(7)),
        "quad": Topology(41 * 33, CellKind.QUAD, grid),
        "polygon": Topology(40 * 30, CellKind.POLYGON, flat, sizes),
        "edge": Topology(41 * 33, CellKind.EDGE, np.concatenate([grid[:, :2], grid[:, 1:3]])),
    }
    relabelled = {f"{k}-relabelled": _relabel(v, rng) for k, v in meshes.items() if k != "triangle-shuffled"}
    return {**meshes, **relabelled}


def _check(t: Topology, payload: bytes) -> None:
    kind, nv, flat, sizes = topology_cells(payload)
    assert (kind, nv) == (t.kind.code, t.n_vertices)
    assert np.array_equal(flat, t.cells.reshape(-1))
    if t.sizes is not None:
        assert np.array_equal(sizes, t.sizes)


@pytest.mark.parametrize("name", list(_meshes()))
def test_spec_reader_decodes_method_3_sections(name):
    t = _meshes()[name]
    assert t.cells.size > 256
    payload = encode_topology_methods(t, every=True)["adaptive3"]
    assert payload[0] == 0x80 | t.kind.code and payload[1] == 3
    _check(t, payload)
    with pytest.raises(AssertionError, match="not used exactly"):  # a byte past the coded string
        topology_cells(payload + b"\0")


@pytest.mark.parametrize("name", ["triangle-shuffled", "components+isolated-relabelled", "tetra-relabelled",
                                  "quad-relabelled", "polygon-relabelled"])
def test_spec_reader_decodes_streams_with_method_3(name, tmp_path, writes_method_3):
    t = _meshes()[name]
    assert encode_topology(t)[1] == 3  # what vcm 0.4.0 wrote for this mesh
    check_stream(t, tmp_path)


def check_stream(t: Topology, tmp_path) -> None:
    """A stream of ``t`` (4 frames) decodes through spec_reader to vcm's positions and the cells."""
    rng = np.random.default_rng(1)
    u = np.linspace(0, 1, t.n_vertices)
    x = np.stack([np.stack([u, np.sin(5 * u + 0.1 * k), np.cos(3 * u)], -1) for k in range(4)])
    x = (x + rng.normal(0, 1e-3, x.shape)).astype(np.float32)
    p = tmp_path / "s.vcm"
    compress(x, None, p, CodecParams(max_error=1e-3, chunk_frames=4), topology=t)
    theirs, kind, flat, sizes = read_stream(p.read_bytes())
    assert theirs.tobytes() == open_stream(p).read().tobytes()
    assert kind == t.kind.code and np.array_equal(flat, t.cells.reshape(-1))
    if t.sizes is not None:
        assert np.array_equal(sizes, t.sizes)


def test_spec_reader_decodes_what_vcm_writes(writes_method_3):
    # vcm 0.4.0's choice for each mesh (method 3, or method 1 where it is smaller) meets the reader
    methods = set()
    for t in _meshes().values():
        payload = encode_topology(t)
        methods.add(payload[1])
        _check(t, payload)
    assert methods == {1, 3}


def test_spec_reader_decodes_a_shared_mesh():
    src = SHARED_DATA / "lion-poses" / "frames.tar.xz"
    if not src.is_file():
        pytest.skip(f"shared data not found: {src}")
    from vcm.formats import read_sequence

    t = read_sequence(src).topology
    payload = encode_topology_methods(t, every=True)["adaptive3"]
    assert payload[1] == 3  # what vcm 0.4.0 wrote for this mesh (docs/format-topology.md §5.1)
    _check(t, payload)
