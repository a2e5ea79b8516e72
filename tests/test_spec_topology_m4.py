"""docs/format-topology.md §4.6 (method 4, ranked escapes) is exact: tests/spec_topology_m4.py,
written from the spec alone, decodes vcm's method-4 sections, and whole streams carrying one,
to the very cells. tests/spec_reader.py reads the section's head and hands a method-4 body to
``spec_topology_m4.method4_cells``; until spec_reader dispatches method 4 itself, the
``wired`` fixture makes that one connection for these tests."""

from __future__ import annotations

import numpy as np
import pytest
import spec_reader
from helpers import SHARED_DATA
from spec_topology_m4 import adaptive_cells, method4_cells
from test_spec_topology_m3 import _meshes, check_stream

from vcm.codec.topology_section import encode_topology, encode_topology_methods


@pytest.fixture
def wired(monkeypatch):
    """spec_reader with method 4 dispatched to spec_topology_m4 (its head parsing unchanged)."""
    newer = spec_reader.newer_topology
    if "method4_cells" in newer.__code__.co_names or "method4_cells" in newer.__globals__:
        return  # spec_reader reads method 4 itself

    def newer_topology(payload: bytes):
        if len(payload) < 2 or payload[1] != 4:
            return newer(payload)
        with monkeypatch.context() as m:
            m.setattr(spec_reader, "adaptive_cells", method4_cells)
            return newer(payload[:1] + b"\x03" + payload[2:])  # same head, method-4 body

    monkeypatch.setattr(spec_reader, "newer_topology", newer_topology)


def _check(t, payload: bytes) -> None:
    kind, nv, flat, sizes = spec_reader.topology_cells(payload)
    assert (kind, nv) == (t.kind.code, t.n_vertices)
    assert np.array_equal(flat, t.cells.reshape(-1))
    if t.sizes is not None:
        assert np.array_equal(sizes, t.sizes)


@pytest.mark.parametrize("name", list(_meshes()))
def test_spec_reader_decodes_method_4_sections(name, wired):
    t = _meshes()[name]
    payload = encode_topology_methods(t, every=True)["adaptive"]
    assert payload[0] == 0x80 | t.kind.code and payload[1] == 4
    _check(t, payload)
    with pytest.raises(AssertionError, match="not used exactly"):  # a byte past the coded string
        spec_reader.topology_cells(payload + b"\0")


def test_the_m4_reader_also_reads_method_3():
    t = _meshes()["triangle-shuffled"]
    payload = encode_topology_methods(t, every=True)["adaptive3"]  # head: 14 bytes for a fixed kind
    flat = adaptive_cells(payload[14:], t.n_vertices, [3] * t.n_cells, False, method=3)
    assert np.array_equal(flat, t.cells.reshape(-1))


def test_a_step_past_the_set_is_refused():
    t = _meshes()["triangle-shuffled"]
    body = encode_topology_methods(t, every=True)["adaptive"][14:]
    with pytest.raises(AssertionError):  # fewer vertices than the new-vertex steps reach
        method4_cells(body, t.n_vertices // 2, [3] * t.n_cells, False)


@pytest.mark.parametrize("name", ["triangle-shuffled", "components+isolated-relabelled", "tetra-relabelled",
                                  "quad-relabelled", "polygon-relabelled"])
def test_spec_reader_decodes_streams_with_method_4(name, tmp_path, wired):
    t = _meshes()[name]
    assert encode_topology(t)[1] == 4  # what vcm writes for this mesh
    check_stream(t, tmp_path)


def test_spec_reader_decodes_what_vcm_writes(wired):
    methods = set()
    for t in _meshes().values():
        payload = encode_topology(t)
        methods.add(payload[1])
        _check(t, payload)
    assert methods == {1, 4}  # method 4, or method 1 where it is smaller


def test_spec_reader_decodes_a_shared_mesh(wired):
    src = SHARED_DATA / "elastic-cow" / "frames.tar.xz"
    if not src.is_file():
        pytest.skip(f"shared data not found: {src}")
    from vcm.formats import read_sequence

    t = read_sequence(src).topology
    payload = encode_topology(t)
    assert payload[1] == 4
    _check(t, payload)


def test_the_m4_reader_reads_recency_ranks_and_refuses_one_past(monkeypatch):
    from test_connectivity_adaptive import _BACK_TO_CLOSED, _rank_coded

    assert np.array_equal(method4_cells(_rank_coded(monkeypatch, 0), 10, [3] * 7, False), _BACK_TO_CLOSED)
    with pytest.raises(AssertionError, match="rank past the seen vertices"):
        method4_cells(_rank_coded(monkeypatch, 1), 10, [3] * 7, False)
