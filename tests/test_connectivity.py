"""The topology section's connectivity coding (vcm.codec.connectivity, topology_section):
exact round trips of every cell kind, the choice of the smallest coding, refusal of damaged
or hostile sections, and (slow) the sizes on the shared meshes."""

from __future__ import annotations

import importlib.util
import lzma
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from vcm.codec import connectivity as cc
from vcm.codec import topology_section as ts
from vcm.codec.topology_section import decode_topology, encode_topology, encode_topology_methods
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology


def _grid_quads(nx: int, ny: int) -> np.ndarray:
    return np.array([[y * nx + x, y * nx + x + 1, (y + 1) * nx + x + 1, (y + 1) * nx + x]
                     for y in range(ny - 1) for x in range(nx - 1)], np.int32)


def _grid_triangles(nx: int, ny: int) -> np.ndarray:
    q = _grid_quads(nx, ny)
    return np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], 1).reshape(-1, 3)


def _round_trip(t: Topology) -> None:
    for name, payload in encode_topology_methods(t, every=True).items():
        got = decode_topology(payload, t.n_vertices, t.hash_bytes(), name)
        assert got.kind is t.kind
        assert np.array_equal(got.cells, t.cells), name
        if t.sizes is not None:
            assert np.array_equal(got.sizes, t.sizes), name


def _meshes() -> dict[str, Topology]:
    rng = np.random.default_rng(3)
    tris = _grid_triangles(12, 9)
    sizes = rng.integers(3, 9, 40).astype(np.int32)
    return {
        "grid triangles": Topology(108, CellKind.TRIANGLE, tris),
        "rotated corners, shuffled cells": Topology(
            108, CellKind.TRIANGLE, np.roll(tris, 1, axis=1)[rng.permutation(len(tris))]),
        "flipped orientation": Topology(108, CellKind.TRIANGLE, np.where(np.arange(len(tris))[:, None] % 3 == 0,
                                                                           tris[:, ::-1], tris)),
        "random triangles": Topology(500, CellKind.TRIANGLE, rng.integers(0, 500, (300, 3))),
        "degenerate cells": Topology(10, CellKind.TRIANGLE, [[0, 0, 1], [1, 1, 1], [0, 1, 0], [2, 0, 0]]),
        "one cell, far indices": Topology(2**24 // 3, CellKind.TRIANGLE, np.array([[5592404, 0, 2796202]])),
        "unreferenced vertices": Topology(10_000, CellKind.TRIANGLE, tris * 90 + 7),
        "quads": Topology(108, CellKind.QUAD, _grid_quads(12, 9)),
        "tetrahedra": Topology(60, CellKind.TETRA, np.array([[a, a + 1, a + 12, a + 13] for a in range(45)])),
        "random tetrahedra": Topology(80, CellKind.TETRA, rng.integers(0, 80, (100, 4))),
        "polygons": Topology(300, CellKind.POLYGON, rng.integers(0, 300, int(sizes.sum())), sizes),
        "edges": Topology(108, CellKind.EDGE, _grid_quads(12, 9)[:, :2]),
    }


@pytest.mark.parametrize("name", list(_meshes()))
def test_every_coding_round_trips_exactly(name):
    _round_trip(_meshes()[name])


def test_empty_topology_round_trips():
    t = Topology(5, CellKind.TRIANGLE, np.zeros((0, 3), np.int32))
    assert decode_topology(encode_topology(t), 5, t.hash_bytes(), "x").n_cells == 0


def test_the_smallest_coding_is_written():
    for t in _meshes().values():
        methods = encode_topology_methods(t)
        assert len(encode_topology(t)) == min(len(p) for p in methods.values())


def test_a_structured_mesh_costs_few_bits_per_triangle():
    t = Topology(60 * 40, CellKind.TRIANGLE, _grid_triangles(60, 40))
    payload = encode_topology(t)
    assert payload[0] == ts.NEW_LAYOUT | CellKind.TRIANGLE.code and payload[1] == ts.METHOD_REFERENCE
    assert 8 * len(payload) / t.n_cells < 2.0
    assert len(payload) < len(ts.encode_topology_v2(t)) / 2


def test_version_2_payloads_still_decode():
    t = _meshes()["grid triangles"]
    legacy = ts.encode_topology_v2(t)
    assert legacy[0] == CellKind.TRIANGLE.code  # the version-2 layout: no method byte
    assert np.array_equal(decode_topology(legacy, t.n_vertices, t.hash_bytes(), "x").cells, t.cells)


def test_the_hash_is_checked():
    t = _meshes()["grid triangles"]
    for payload in encode_topology_methods(t, every=True).values():
        with pytest.raises(StreamError, match="topology hash"):
            decode_topology(payload, t.n_vertices, bytes(32), "x")


def test_every_truncation_is_refused():
    t = _meshes()["tetrahedra"]
    for payload in encode_topology_methods(t, every=True).values():
        for cut in range(len(payload)):
            with pytest.raises(StreamError):
                decode_topology(payload[:cut], t.n_vertices, t.hash_bytes(), "x")


def test_unknown_methods_layouts_and_kinds_are_refused():
    t = _meshes()["quads"]
    ref = encode_topology_methods(t, every=True)["reference"]
    with pytest.raises(StreamError, match="unknown coding method 9"):
        decode_topology(ref[:1] + bytes([9]) + ref[2:], t.n_vertices, t.hash_bytes(), "x")
    with pytest.raises(StreamError, match="unknown connectivity layout 7"):
        decode_topology(ref[:14] + bytes([7]) + ref[15:], t.n_vertices, t.hash_bytes(), "x")
    with pytest.raises(StreamError, match="unknown cell kind 6"):
        decode_topology(bytes([0x86]) + ref[1:], t.n_vertices, t.hash_bytes(), "x")
    with pytest.raises(StreamError, match="trailing"):
        decode_topology(ref + b"\0", t.n_vertices, t.hash_bytes(), "x")


def test_counts_are_checked_before_anything_is_allocated():
    head = bytes([ts.NEW_LAYOUT | 1, ts.METHOD_REFERENCE])
    huge = head + struct.pack("<III", 30, ts.MAX_INDICES // 3 + 1, 3 * (ts.MAX_INDICES // 3 + 1)) + b"\0"
    with pytest.raises(StreamError, match="disagrees"):
        decode_topology(huge, 30, bytes(32), "x")
    with pytest.raises(StreamError, match="disagrees"):  # V differs from the header's
        decode_topology(head + struct.pack("<III", 31, 1, 3) + b"\0", 30, bytes(32), "x")
    with pytest.raises(StreamError, match="cell count"):
        decode_topology(head + struct.pack("<III", 30, 2, 3) + b"\0", 30, bytes(32), "x")


def test_xz_bombs_are_cut_at_the_declared_size():
    t = Topology(4, CellKind.TRIANGLE, np.array([[0, 1, 2]]))
    bomb = lzma.compress(bytes(5_000_000), format=lzma.FORMAT_XZ, check=lzma.CHECK_NONE)
    payload = bytes([ts.NEW_LAYOUT | 1, ts.METHOD_XZ]) + struct.pack("<III", 4, 1, 3) + bomb
    with pytest.raises(StreamError, match="wrong length"):
        decode_topology(payload, 4, t.hash_bytes(), "x")


def _const(value: int) -> bytes:
    return bytes([4]) + struct.pack("<i", value)  # entropy.py's METHOD_CONST block


def test_references_never_point_before_the_first_corner():
    t = Topology(3, CellKind.EDGE, np.array([[0, 1]]))
    head = bytes([ts.NEW_LAYOUT | CellKind.EDGE.code, ts.METHOD_REFERENCE]) + struct.pack("<III", 3, 1, 2)
    empty = bytes([0])
    # both corners in reference mode, distance 1 (bucket 0): corner 0 would refer to corner -1
    body = bytes([cc.LAYOUT_SEPARATE]) + _const(cc.COPY_WINDOW + cc.MODE_REFERENCE) + _const(0) + empty * 3
    body += struct.pack("<I", 0)  # no raw bits
    with pytest.raises(StreamError, match="before the first corner"):
        decode_topology(head + body, 3, t.hash_bytes(), "x")


def _bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_connectivity.py"
    spec = importlib.util.spec_from_file_location("bench_connectivity", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while it executes
    spec.loader.exec_module(mod)
    return mod


def test_fuzzed_sections_decode_exactly_or_are_refused():
    tallies = _bench().fuzz(10_000, seed=2026, time_limit=5.0)
    assert sum(t.tried for t in tallies.values()) == 10_000
    failures = [f for t in tallies.values() for f in t.failures]
    assert not failures, failures[:5]
    assert sum(t.refused for t in tallies.values()) > 9_000
    assert tallies["symbols"].tried > 1_000  # well-formed bodies reach the checks behind the decoder


@pytest.mark.slow
def test_shared_meshes_beat_the_old_coding_and_zstd(shared_data):
    bench = _bench()
    for name, (topo, _) in bench.load_meshes(with_positions=False).items():
        methods = encode_topology_methods(topo, every=True)
        chosen = encode_topology(topo)
        back = decode_topology(chosen, topo.n_vertices, topo.hash_bytes(), name)
        assert np.array_equal(back.cells, topo.cells), name
        assert len(chosen) <= len(methods["v2"]), name
        z = bench.zstd19(topo.cells)
        if z is not None:
            assert len(chosen) <= z, name
        if topo.kind is CellKind.TRIANGLE and name in ("dance", "horse-gallop", "elephant-poses", "face-poses"):
            assert 8 * len(chosen) / topo.n_cells < 12.0, name  # measured 1.2-11.5 (docs/format-topology.md)


def test_the_large_mesh_choice_shortcut_round_trips(monkeypatch):
    monkeypatch.setattr(cc, "FAST_CHOICE_ITEMS", 0)  # what meshes over 2**20 corners take
    for name in ("grid triangles", "tetrahedra", "polygons", "random triangles"):
        _round_trip(_meshes()[name])


def test_copies_before_the_first_item_are_refused():
    t = Topology(3, CellKind.EDGE, np.array([[0, 1]]))
    head = bytes([ts.NEW_LAYOUT | CellKind.EDGE.code, ts.METHOD_REFERENCE]) + struct.pack("<III", 3, 1, 2)
    # both modes "copy the item 1 back": the first corner has none
    body = bytes([cc.LAYOUT_SEPARATE]) + _const(0) + bytes([0]) * 4 + struct.pack("<I", 0)
    with pytest.raises(StreamError, match="copies an item before the first"):
        decode_topology(head + body, 3, t.hash_bytes(), "x")


def test_the_reference_coding_is_capped_on_both_sides(monkeypatch):
    head = bytes([ts.NEW_LAYOUT | 1, ts.METHOD_REFERENCE])
    n_cells = ts.MAX_REFERENCE_INDICES // 3 + 1
    with pytest.raises(StreamError, match="too many corners"):  # refused before any allocation
        decode_topology(head + struct.pack("<III", 30, n_cells, 3 * n_cells) + b"\0", 30, bytes(32), "x")
    t = _meshes()["grid triangles"]
    monkeypatch.setattr(ts, "MAX_REFERENCE_INDICES", t.cells.size - 1)
    methods = encode_topology_methods(t, every=True)
    assert "reference" not in methods and {"adaptive", "v2", "xz"} <= set(methods)
