"""Topology methods 3, 4 and 5 (adaptive coding): the compiled coder and its pure-Python reference
give the same bytes and decode each other's, a method-3 section of vcm 0.4.0 and a method-4 one of
vcm 0.5.0 still decode, and hostile sections are refused cleanly."""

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


_PAYLOAD = {3: "adaptive3", 4: "adaptive4", 5: "adaptive"}


@needs_c
@pytest.mark.parametrize("method", [3, 4, 5])
@pytest.mark.parametrize("name", list(_meshes()))
def test_compiled_and_reference_give_the_same_bytes(name, method, monkeypatch):
    t = _meshes()[name]
    compiled = ts.encode_adaptive(t, method)
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert not ts.compiled()
    assert ts.encode_adaptive(t, method) == compiled
    payload = encode_topology_methods(t, every=True)[_PAYLOAD[method]]
    assert payload[1] == method
    got = decode_topology(payload, t.n_vertices, t.hash_bytes(), name)  # the reference decoder
    assert np.array_equal(got.cells, t.cells)
    monkeypatch.delenv("VCM_KERNELS")
    got = decode_topology(payload, t.n_vertices, t.hash_bytes(), name)  # the compiled decoder
    assert np.array_equal(got.cells, t.cells)
    if t.sizes is not None:
        assert np.array_equal(got.sizes, t.sizes)


#: A method-3 section written by vcm 0.4.0 (its compiled coder): the 198 triangles of a 12 x 10
#: vertex grid in a random order (numpy default_rng(8)), and the topology hash of those cells.
_PINNED_M3 = bytes.fromhex(
    "810378000000c600000052020000003f56724c03ef9364e2f654d5a8687965769394bc24644ac369b49dafb8fe112b"
    "e48699617f90006fb4a08ad86820301bb14870b72c751aaffd9205376acebd1ed7b7c1d2c5a0550ec091e0973741"
    "848dbbb7819098fbde321f08bf8b2d89fc2eb6b3314fa054cad4cebc031c28d3e00f1d34b8d280bb819304c7cd4c"
    "51edde86aa5fc2fdd63bc48b95126d1755c3162a34160aa06ba3c6d22e47b87bc15ab46d9e505d42cd6f7d1dbecd"
    "d87da0dcb6ed593bafef43b8498cf33e55274f6f8fd436376febef559c4bbab2c926ca21f58a1a9bacef10221dd9"
    "d05e6fdada9cb478bf88e4f0bc8da0dc77551576f18e25ee62e688c0f98cb9550e49ec2619b9b31a7f6982e15b61"
    "90ef96fd0eba9873fa3a21f5c521c8629025505646bd2b6ad106616ba630513867f2d135041b74de5f4ee7de36f9"
    "971474a6e86d1215567dc500de0309301fdd8f4d5894c63829419daece250024179f0104c1451f1356c135034e07"
    "c1325755d520a5d3caa563d9d8a22efa7fcfcac454967851c967246af57b0f6d0c48b0f4be65c41ee4c8d303ad68"
    "4b58961ad328e6a1ee77a8429f898bf417b7ad8cf4bef2872af0199b1c0b2286100162aa54ed320b5dd644e6acfb"
    "149de0cf8b7bcd289717f9c67b1a421e7d91ddf280980e32c26055ab93f246a607dc4817")
_PINNED_M3_HASH = bytes.fromhex("c65860e50446303b37d07a29b739daa16757d66ba21d720bfd2d2497ee47f52d")


def _pinned_m3_mesh() -> Topology:
    q = _grid(12, 10)
    tris = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], 1).reshape(-1, 3)
    return Topology(120, CellKind.TRIANGLE, tris[np.random.default_rng(8).permutation(len(tris))])


#: A method-4 section written by vcm 0.5.0 (its compiled coder) of the same mesh.
_PINNED_M4 = bytes.fromhex(
    "810478000000c600000052020000003f5672480fbad9fb9fc8441e0ce75097d353dd5c0671076c1449dc2e01f7e0d0"
    "531a5bb26003f6e2271db16cd8251286d27320afe6bfc2c65ed8f9e1290a9da0fb98b4b65c969952b5780a55d12d3b"
    "247ab360bc7c9ad3c95ab9734290ad0f658c833b2ccbf3fbb9c33fe09e487831d0a944c51f10233424dcefd476cb63"
    "05faeb5c56129da8792cf2113e287876a7114e4377a7abec235d3082bb5884ba41a031e2225240ce0191602cba1c50"
    "14e89ae7d9ef2f6bccbd973b3c23d23c8a5b59e0951ca39b1b276e753ff64e0c195c866994ff2ef20ea8f799193de3"
    "a15837186c8020cdc69c6f214e3527bc504f6f5688c19c4ea0951704c6a27993c2c2e633786601f9a6825460ab895f"
    "68c4d0de088e23f00bb5446758345b17bccb870caac95322dc1544bfa9f850f15984d18014d7291eb264a51d57e246"
    "42fb797e0961571d3364d3c368518464f29d70dc2f196017b7a2acc1fd8b88d1671cbd6e949aa8f477598878b17793"
    "1bbe03f2f273e37c96798585d4304a54ead87f8e280fca7de95d1535d397aa392131ce3b8866e017223c4b5925d943"
    "82efa7a54bd83016be3f129cb4c262da10c5c3041593230439173f2fc26707731baf24c0711219f2886fadafc1a038")


@pytest.mark.parametrize("kernels", ["c", "python"])
@pytest.mark.parametrize(("name", "pinned"), [("adaptive3", _PINNED_M3), ("adaptive4", _PINNED_M4)])
def test_sections_of_vcm_0_4_0_and_0_5_0_still_decode(kernels, name, pinned, monkeypatch):
    """Method 3 (vcm 0.4.0) and method 4 (vcm 0.5.0): decoded, and written byte for byte on request."""
    if kernels == "python":
        monkeypatch.setenv("VCM_KERNELS", "python")
    elif ts._cconnect is None:
        pytest.skip("vcm.codec.kernels._cconnect is not built")
    t = _pinned_m3_mesh()
    assert t.hash_bytes() == _PINNED_M3_HASH
    got = decode_topology(pinned, 120, _PINNED_M3_HASH, "pinned")
    assert np.array_equal(got.cells, t.cells)
    methods = encode_topology_methods(t, every=True)
    assert methods[name] == pinned
    assert methods["adaptive"][1] == 5
    # 198 shuffled triangles: too few for method 5's contexts to learn; the writer also tries method 4
    assert len(methods["adaptive4"]) < len(methods["adaptive"]) < len(_PINNED_M3)
    assert len(encode_topology(t)) <= len(methods["adaptive4"])


def test_method_5_is_smaller_where_candidates_repeat_their_age():
    """A traversal (a grid's rows) revisits each row's vertices a fixed number of cells later:
    method 5's candidate contexts learn that, method 4's cannot."""
    q = _grid(40, 30)
    t = Topology(1200, CellKind.TRIANGLE, np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], 1).reshape(-1, 3))
    methods = encode_topology_methods(t, every=True)
    assert len(methods["adaptive"]) < 0.95 * len(methods["adaptive4"])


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


def _head(kind: CellKind, nv: int, n_cells: int, n: int, method: int = ts.METHOD_ADAPTIVE) -> bytes:
    return bytes([ts.NEW_LAYOUT | kind.code, method]) + struct.pack("<III", nv, n_cells, n)


@pytest.mark.parametrize("method", [3, 4, 5])
def test_hostile_counts_are_refused_before_allocating(method):
    with pytest.raises(StreamError, match="too many corners"):
        n_cells = ts.MAX_ADAPTIVE_INDICES // 3 + 1
        head = _head(CellKind.TRIANGLE, 30, n_cells, 3 * n_cells, method)
        decode_topology(head + b"\0" * 8, 30, bytes(32), "x")
    with pytest.raises(StreamError, match="too many corners"):  # V may pass N by 2**16 at most
        nv = 3 + ts.MAX_ADAPTIVE_SPARE_VERTICES + 1
        decode_topology(_head(CellKind.TRIANGLE, nv, 1, 3, method) + b"\0" * 8, nv, bytes(32), "x")
    t = Topology(300 + ts.MAX_ADAPTIVE_SPARE_VERTICES + 1, CellKind.TRIANGLE, np.tile([[0, 1, 2]], (100, 1)))
    assert "adaptive" not in encode_topology_methods(t, every=True)  # the writer keeps to that
    with pytest.raises(StreamError, match="no cells"):
        decode_topology(_head(CellKind.TRIANGLE, 3, 0, 0, method), 3, bytes(32), "x")
    with pytest.raises(StreamError, match="unknown coding method 6"):
        decode_topology(_head(CellKind.TRIANGLE, 3, 1, 3, 6) + b"\0" * 8, 3, bytes(32), "x")
    with pytest.raises(StreamError):  # a header claiming many cells over a few bytes: refused, no hang
        decode_topology(_head(CellKind.TRIANGLE, 1000, 100_000, 300_000) + b"\0" * 9, 1000, bytes(32), "x")


def _refusal(payload: bytes, nv: int, what: str) -> str:
    with pytest.raises(StreamError) as e:
        decode_topology(payload, nv, bytes(32), what)
    return str(e.value)


@pytest.mark.parametrize("method", [3, 4, 5])
def test_a_section_read_past_its_end_is_refused_at_once_on_both_paths(method, monkeypatch):
    """A valid string is read exactly to its end (docs/format-topology.md §4.1): the decoders
    stop at the first corner that reads past it, with the same refusal compiled and pure."""
    import time

    n_idx = 3 << 16  # 196,608 corners over 16 zero bytes (the pure decoder took 10.6 s to refuse)
    payload = _head(CellKind.TRIANGLE, n_idx, n_idx // 3, n_idx, method) + bytes(16)
    paths = ["python"] + (["compiled"] if ts._cconnect is not None else [])
    for path in paths:
        if path == "python":
            monkeypatch.setenv("VCM_KERNELS", "python")
        else:
            monkeypatch.delenv("VCM_KERNELS", raising=False)
        t = time.process_time()
        assert "data is truncated" in _refusal(payload, n_idx, path)
        assert time.process_time() - t < 1.0, path
    from spec_topology_m4 import adaptive_cells  # the independent reader keeps the same rule

    t = time.process_time()
    with pytest.raises(AssertionError, match="read past its end"):
        adaptive_cells(bytes(16), 3 << 12, [3] * (1 << 12), False, method)
    assert time.process_time() - t < 1.0
    # every cut of real sections: the same refusal on both paths
    for name, t in _meshes().items():
        if name == "far indices":
            continue  # its 65k-vertex rings make every input slow in the reference decoder
        full = encode_topology_methods(t, every=True)[_PAYLOAD[method]]
        cuts = sorted({len(full) - d for d in (1, 2, 3, 5, 8)} | {14 + (len(full) - 14) // 2, 15})
        for cut in cuts:
            got = set()
            for path in paths:
                if path == "python":
                    monkeypatch.setenv("VCM_KERNELS", "python")
                else:
                    monkeypatch.delenv("VCM_KERNELS", raising=False)
                got.add(_refusal(full[:cut], t.n_vertices, "x"))
            assert len(got) == 1, (name, cut, got)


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


def _fuzz(n: int, seed: int, method: str = "adaptive") -> tuple[int, int]:
    rng = random.Random(seed)
    decoded = refused = 0
    for name, t in _meshes().items():
        if name == "far indices":
            continue  # its 65k-vertex rings make every input slow in the reference decoder
        payload = encode_topology_methods(t, every=True)[method]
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
@pytest.mark.parametrize(("method", "n"), [("adaptive", 600), ("adaptive4", 200), ("adaptive3", 200)])
def test_fuzzed_adaptive_sections_decode_exactly_or_are_refused_compiled(method, n):
    decoded, refused = _fuzz(n, seed=16, method=method)
    assert refused > 0.9 * (decoded + refused)


@pytest.mark.parametrize("method", ["adaptive", "adaptive4", "adaptive3"])
def test_fuzzed_adaptive_sections_decode_exactly_or_are_refused_reference(method, monkeypatch):
    monkeypatch.setenv("VCM_KERNELS", "python")
    decoded, refused = _fuzz(40, seed=19, method=method)
    assert refused > 0.9 * (decoded + refused)


def test_the_reference_decoder_reports_corruption_as_value_error():
    starts = np.arange(3) * 3
    data = ca.encode(np.array([0, 1, 2, 2, 1, 3]), starts, 4, False)
    assert np.array_equal(ca.decode(data, starts, 4, False), [0, 1, 2, 2, 1, 3])
    with pytest.raises(ValueError):
        ca.decode(data + b"\0", starts, 4, False)
    with pytest.raises(ValueError):
        ca.decode(data, starts, 2, False)  # vertices 2 and 3 out of range
    data4 = ca.encode(np.array([0, 1, 2, 2, 1, 3]), starts, 4, False, 4)
    assert np.array_equal(ca.decode(data4, starts, 4, False, 4), [0, 1, 2, 2, 1, 3])
    with pytest.raises(ValueError, match="steps past"):  # three new vertices, only two unseen
        ca.decode(data4, starts, 3, False, 4)
    with pytest.raises(ValueError, match="unknown"):
        ca.decode(data4, starts, 4, False, 6)


@needs_c
def test_the_compiled_decoder_refuses_a_step_past_its_set():
    starts = np.arange(3) * 3
    data4 = ca.encode(np.array([0, 1, 2, 2, 1, 3]), starts, 4, False, 4)
    out = np.empty(6, np.int32)
    ts._cconnect.decode(data4, out, 4, 3, None, False, 4)
    assert out.tolist() == [0, 1, 2, 2, 1, 3]
    with pytest.raises(ValueError, match="out-of-range"):
        ts._cconnect.decode(data4, out, 3, 3, None, False, 4)
    with pytest.raises(ValueError, match="unknown adaptive method"):
        ts._cconnect.decode(data4, out, 4, 3, None, False, 2)
    with pytest.raises(ValueError, match="unknown adaptive method"):
        ts._cconnect.decode(data4, out, 4, 3, None, False, 6)


#: A closed tetrahedron's surface (its 4 vertices end with no open edge, so they are not live),
#: two loose triangles, then a cell reaching back to vertex 0: a distance row, the only escape
#: that can code a seen vertex which is not live (docs/format-topology.md §4.6).
_BACK_TO_CLOSED = np.array([0, 1, 2, 0, 2, 3, 0, 3, 1, 1, 3, 2, 4, 5, 6, 7, 8, 9, 0, 5, 9])


def _rank_coded(monkeypatch, shift: int, seen: list | None = None) -> bytes:
    """_BACK_TO_CLOSED through the reference encoder with every recency rank ``shift`` larger
    (the true ranks appended to ``seen``)."""
    recency = ca._Ranks.recency

    def shifted(self, v: int) -> int:
        r = recency(self, v)
        if seen is not None:
            seen.append((v, r))
        return r + shift

    with monkeypatch.context() as m:
        m.setattr(ca._Ranks, "recency", shifted)
        return ca.encode(_BACK_TO_CLOSED, np.arange(8) * 3, 10, False, 4)


def test_a_recency_rank_past_the_seen_vertices_is_refused(monkeypatch):
    starts = np.arange(8) * 3
    data4 = ca.encode(_BACK_TO_CLOSED, starts, 10, False, 4)
    seen: list = []
    assert data4 == _rank_coded(monkeypatch, 0, seen)
    assert np.array_equal(ca.decode(data4, starts, 10, False, 4), _BACK_TO_CLOSED)
    # vertex 0's rank: after the 6 live vertices 4..9, the closed ones used since (1, 3, 2)
    assert seen == [(0, 9)]
    past = _rank_coded(monkeypatch, 1)  # rank 10 of 10 seen vertices
    with pytest.raises(ValueError, match="ranks past its seen vertices"):
        ca.decode(past, starts, 10, False, 4)
    if ts._cconnect is not None:
        out = np.empty(21, np.int32)
        ts._cconnect.decode(data4, out, 10, 3, None, False, 4)
        assert np.array_equal(out, _BACK_TO_CLOSED)
        with pytest.raises(ValueError, match="ranks past its seen vertices"):
            ts._cconnect.decode(past, out, 10, 3, None, False, 4)
        assert ts._cconnect.encode(_BACK_TO_CLOSED.astype(np.int32), 10, 3, None, False, 4) == data4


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
        if name in ("dance", "face-poses", "warp-cloth-bunny", "elephant-poses", "lion-poses", "cat-poses",
                    "horse-gallop", "horse-gallop subdivided"):
            assert bits <= 8.0, (name, bits)  # measured 4.65 0.29 0.38 6.90 7.05 6.92 7.43 (method 5)
        assert bits < 13.6, (name, bits)  # samba 13.34 (method 5), the largest (docs/format-topology.md §5)
