"""Topology method 3 (adaptive coding): the compiled coder and its pure-Python reference give
the same bytes and decode each other's, and hostile sections are refused cleanly."""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest

from vcm.codec import connectivity_adaptive as ca
from vcm.codec import topology_section as ts
from vcm.codec.topology_section import decode_topology, encode_topology, encode_topology_methods
from vcm.errors import StreamError
from vcm.formats.topology import CellKind, Topology

needs_c = pytest.mark.skipif(ts._cconnect is None, reason="vcm.codec.kernels._cconnect is not built")


def _grid(nx: int, ny: int) -> np.ndarray:
    return np.array([[y * nx + x, y * nx + x + 1, (y + 1) * nx + x + 1, (y + 1) * nx + x]
                     for y in range(ny - 1) for x in range(nx - 1)], np.int32)


def _meshes() -> dict[str, Topology]:
    rng = np.random.default_rng(5)
    q = _grid(14, 10)
    tris = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], 1).reshape(-1, 3)
    sizes = rng.integers(3, 9, 60).astype(np.int32)
    return {
        "grid": Topology(140, CellKind.TRIANGLE, tris),
        "shuffled, rotated": Topology(140, CellKind.TRIANGLE, np.roll(tris, 1, 1)[rng.permutation(len(tris))]),
        "random": Topology(700, CellKind.TRIANGLE, rng.integers(0, 700, (400, 3))),
        "degenerate": Topology(10, CellKind.TRIANGLE, [[0, 0, 1], [1, 1, 1], [0, 1, 0], [2, 0, 0]]),
        "far indices": Topology(2**16 + 6, CellKind.TRIANGLE,
                                np.array([[2**16 + 5, 0, 2**15], [0, 1, 2**16 + 5]])),
        "quads": Topology(140, CellKind.QUAD, q),
        "tetrahedra": Topology(80, CellKind.TETRA, np.array([[a, a + 1, a + 14, a + 15] for a in range(60)])),
        "random tetrahedra": Topology(90, CellKind.TETRA, rng.integers(0, 90, (120, 4))),
        "polygons": Topology(300, CellKind.POLYGON, rng.integers(0, 300, int(sizes.sum())), sizes),
        "long polygon": Topology(50, CellKind.POLYGON, np.tile(np.arange(50), 9)[:401], np.array([3, 398])),
        "edges": Topology(140, CellKind.EDGE, q[:, :2]),
    }


@needs_c
@pytest.mark.parametrize("name", list(_meshes()))
def test_compiled_and_reference_give_the_same_bytes(name, monkeypatch):
    t = _meshes()[name]
    compiled = ts.encode_adaptive(t)
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert not ts.compiled()
    assert ts.encode_adaptive(t) == compiled
    payload = encode_topology_methods(t, every=True)["adaptive"]
    got = decode_topology(payload, t.n_vertices, t.hash_bytes(), name)  # the reference decoder
    assert np.array_equal(got.cells, t.cells)
    monkeypatch.delenv("VCM_KERNELS")
    got = decode_topology(payload, t.n_vertices, t.hash_bytes(), name)  # the compiled decoder
    assert np.array_equal(got.cells, t.cells)
    if t.sizes is not None:
        assert np.array_equal(got.sizes, t.sizes)


def test_a_traversal_costs_few_bits_and_wins():
    t = _meshes()["grid"]
    methods = encode_topology_methods(t, every=True)
    # 5.0 on these 234 triangles (the probabilities are still learning)
    assert 8 * len(methods["adaptive"]) / t.n_cells < 6.0
    assert len(encode_topology(t)) <= len(methods["adaptive"])


@needs_c
def test_the_compiled_coder_checks_what_it_is_given():
    with pytest.raises(ValueError, match="out of range"):
        ts._cconnect.encode(np.array([0, 1, 5], np.int32), 5, 3, None, False)
    with pytest.raises(ValueError, match="multiple"):
        ts._cconnect.encode(np.array([0, 1, 2, 3], np.int32), 5, 3, None, False)
    with pytest.raises(ValueError, match="span"):
        ts._cconnect.encode(np.array([0, 1, 2, 3], np.int32), 5, 0, np.array([0, 3], np.int64), False)
    with pytest.raises(ValueError, match="int32"):
        ts._cconnect.decode(b"\0" * 5, np.zeros(3, np.int64), 5, 3, None, False)


def _head(kind: CellKind, nv: int, n_cells: int, n: int) -> bytes:
    return bytes([ts.NEW_LAYOUT | kind.code, ts.METHOD_ADAPTIVE]) + struct.pack("<III", nv, n_cells, n)


def test_hostile_counts_are_refused_before_allocating():
    with pytest.raises(StreamError, match="too many corners"):
        n_cells = ts.MAX_ADAPTIVE_INDICES // 3 + 1
        decode_topology(_head(CellKind.TRIANGLE, 30, n_cells, 3 * n_cells) + b"\0" * 8, 30, bytes(32), "x")
    with pytest.raises(StreamError, match="too many corners"):  # V may pass N by 2**16 at most
        nv = 3 + ts.MAX_ADAPTIVE_SPARE_VERTICES + 1
        decode_topology(_head(CellKind.TRIANGLE, nv, 1, 3) + b"\0" * 8, nv, bytes(32), "x")
    t = Topology(300 + ts.MAX_ADAPTIVE_SPARE_VERTICES + 1, CellKind.TRIANGLE, np.tile([[0, 1, 2]], (100, 1)))
    assert "adaptive" not in encode_topology_methods(t, every=True)  # the writer keeps to that
    with pytest.raises(StreamError, match="no cells"):
        decode_topology(_head(CellKind.TRIANGLE, 3, 0, 0), 3, bytes(32), "x")
    with pytest.raises(StreamError):  # a header claiming many cells over a few bytes: refused, no hang
        decode_topology(_head(CellKind.TRIANGLE, 1000, 100_000, 300_000) + b"\0" * 9, 1000, bytes(32), "x")


def _mutations(payload: bytes, rng: random.Random, n: int):
    body = 14  # kind, method, three u32 counts (fixed kinds)
    for _ in range(n):
        b = bytearray(payload)
        r = rng.random()
        if r < 0.3:
            b = b[: rng.randrange(len(b))]
        elif r < 0.6:
            for _ in range(rng.randint(1, 4)):
                p = rng.randrange(len(b))
                b[p] ^= 1 << rng.randrange(8)
        elif r < 0.75:
            p = rng.randrange(2, body)
            b[p] = rng.choice((0, 1, 0x7F, 0x80, 0xFF))
        elif r < 0.9:
            b = b[:body] + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
        else:
            p = rng.randrange(body, len(b))
            b[p:] = bytes(rng.randrange(256) for _ in range(len(b) - p))
        yield bytes(b)


def _fuzz(n: int, seed: int) -> tuple[int, int]:
    rng = random.Random(seed)
    decoded = refused = 0
    for name, t in _meshes().items():
        if name == "far indices":
            continue  # its 65k-vertex rings make every input slow in the reference decoder
        payload = encode_topology_methods(t, every=True)["adaptive"]
        for bad in _mutations(payload, rng, n):
            try:
                got = decode_topology(bad, t.n_vertices, t.hash_bytes(), "fuzz")
            except StreamError:
                refused += 1
                continue
            assert np.array_equal(got.cells, t.cells)  # the hash check leaves no other success
            decoded += 1
    return decoded, refused


@needs_c
def test_fuzzed_adaptive_sections_decode_exactly_or_are_refused_compiled():
    decoded, refused = _fuzz(600, seed=16)
    assert refused > 0.9 * (decoded + refused)


def test_fuzzed_adaptive_sections_decode_exactly_or_are_refused_reference(monkeypatch):
    monkeypatch.setenv("VCM_KERNELS", "python")
    decoded, refused = _fuzz(40, seed=19)
    assert refused > 0.9 * (decoded + refused)


def test_the_reference_decoder_reports_corruption_as_value_error():
    starts = np.arange(3) * 3
    data = ca.encode(np.array([0, 1, 2, 2, 1, 3]), starts, 4, False)
    assert np.array_equal(ca.decode(data, starts, 4, False), [0, 1, 2, 2, 1, 3])
    with pytest.raises(ValueError):
        ca.decode(data + b"\0", starts, 4, False)
    with pytest.raises(ValueError):
        ca.decode(data, starts, 2, False)  # vertices 2 and 3 out of range


@pytest.mark.slow
def test_shared_triangle_meshes_take_few_bits(shared_data):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_connectivity.py"
    spec = importlib.util.spec_from_file_location("bench_connectivity_t", path)
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench
    spec.loader.exec_module(bench)
    for name, (topo, _) in bench.load_meshes(with_positions=False).items():
        if topo.kind is not CellKind.TRIANGLE:
            continue
        bits = 8 * len(encode_topology(topo)) / topo.n_cells
        if name in ("dance", "face-poses", "warp-cloth-bunny", "elephant-poses", "lion-poses", "cat-poses"):
            assert bits <= 8.0, (name, bits)  # measured 5.92 0.29 0.46 7.50 7.71 7.90 (docs/format-topology.md)
        assert bits < 16.0, (name, bits)  # samba 15.00, the largest
