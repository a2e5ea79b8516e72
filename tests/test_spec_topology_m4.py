"""docs/format-topology.md §4.6 (method 4, ranked escapes) and §4.7 (method 5, candidate bits by
the candidate's liveness and age) are exact: tests/spec_topology_m4.py and _m5.py, written from
the spec alone, decode vcm's method-4 and method-5 sections, and whole streams carrying one, to
the very cells. tests/spec_reader.py reads the section's head and hands a method-4 body to
``spec_topology_m4.method4_cells``, a method-5 one to ``spec_topology_m5.method5_cells``."""

from __future__ import annotations

import numpy as np
import pytest
import spec_reader
from helpers import SHARED_DATA
from spec_topology_m4 import adaptive_cells, method4_cells
from spec_topology_m5 import method5_cells
from test_spec_topology_m3 import _meshes, check_stream

from vcm.codec import connectivity_adaptive as ca
from vcm.codec import topology_section as ts
from vcm.codec.topology_section import encode_topology, encode_topology_methods

#: method -> (the name encode_topology_methods gives its payload, the spec reader of its body)
_METHODS = {4: ("adaptive4", method4_cells), 5: ("adaptive", method5_cells)}


@pytest.fixture(params=[4, 5])
def written(request, monkeypatch):
    """The adaptive method the writer uses: 5 (vcm now, without its trial of method 4 on small
    meshes), or 4 (vcm 0.5.0's writer: same choices otherwise)."""
    monkeypatch.setattr(ts, "_ADAPTIVE_WRITTEN", request.param)
    monkeypatch.setattr(ts, "_BOTH_ADAPTIVE", 0)
    return request.param


def _check(t, payload: bytes) -> None:
    kind, nv, flat, sizes = spec_reader.topology_cells(payload)
    assert (kind, nv) == (t.kind.code, t.n_vertices)
    assert np.array_equal(flat, t.cells.reshape(-1))
    if t.sizes is not None:
        assert np.array_equal(sizes, t.sizes)


@pytest.mark.parametrize("method", [4, 5])
@pytest.mark.parametrize("name", list(_meshes()))
def test_spec_reader_decodes_method_4_and_5_sections(name, method):
    t = _meshes()[name]
    payload = encode_topology_methods(t, every=True)[_METHODS[method][0]]
    assert payload[0] == 0x80 | t.kind.code and payload[1] == method
    _check(t, payload)
    with pytest.raises(AssertionError, match="not used exactly"):  # a byte past the coded string
        spec_reader.topology_cells(payload + b"\0")


def test_the_m4_reader_also_reads_method_3():
    t = _meshes()["triangle-shuffled"]
    payload = encode_topology_methods(t, every=True)["adaptive3"]  # head: 14 bytes for a fixed kind
    flat = adaptive_cells(payload[14:], t.n_vertices, [3] * t.n_cells, False, method=3)
    assert np.array_equal(flat, t.cells.reshape(-1))


@pytest.mark.parametrize("method", [4, 5])
def test_a_step_past_the_set_is_refused(method):
    t = _meshes()["triangle-shuffled"]
    name, reader = _METHODS[method]
    body = encode_topology_methods(t, every=True)[name][14:]
    with pytest.raises(AssertionError):  # fewer vertices than the new-vertex steps reach
        reader(body, t.n_vertices // 2, [3] * t.n_cells, False)


def test_the_candidate_key_is_what_method_5_changes():
    """A method-5 body read with method 4's candidate probabilities does not give the cells."""
    t = _meshes()["triangle-shuffled"]
    body = encode_topology_methods(t, every=True)["adaptive"][14:]
    assert np.array_equal(method5_cells(body, t.n_vertices, [3] * t.n_cells, False), t.cells.reshape(-1))
    try:
        wrong = method4_cells(body, t.n_vertices, [3] * t.n_cells, False)
    except AssertionError:
        return
    assert not np.array_equal(wrong, t.cells.reshape(-1))


@pytest.mark.parametrize("name", ["triangle-shuffled", "components+isolated-relabelled", "tetra-relabelled",
                                  "quad-relabelled", "polygon-relabelled"])
def test_spec_reader_decodes_streams_with_methods_4_and_5(name, tmp_path, written):
    t = _meshes()[name]
    assert encode_topology(t)[1] == written  # what the writer writes for this mesh
    check_stream(t, tmp_path)


def test_spec_reader_decodes_what_vcm_writes(written):
    methods = set()
    for t in _meshes().values():
        payload = encode_topology(t)
        methods.add(payload[1])
        _check(t, payload)
    assert methods == {1, written}  # method 4 or 5, or method 1 where it is smaller


def test_spec_reader_decodes_a_shared_mesh(written):
    src = SHARED_DATA / "elastic-cow" / "frames.tar.xz"
    if not src.is_file():
        pytest.skip(f"shared data not found: {src}")
    from vcm.formats import read_sequence

    t = read_sequence(src).topology
    payload = encode_topology(t)
    assert payload[1] == written
    _check(t, payload)


@pytest.mark.parametrize("method", [4, 5])
def test_the_readers_read_recency_ranks_and_refuse_one_past(method, monkeypatch):
    from test_connectivity_adaptive import _BACK_TO_CLOSED

    reader = _METHODS[method][1]
    recency = ca._Ranks.recency
    starts = np.arange(8) * 3
    body = ca.encode(_BACK_TO_CLOSED, starts, 10, False, method)
    assert np.array_equal(reader(body, 10, [3] * 7, False), _BACK_TO_CLOSED)
    monkeypatch.setattr(ca._Ranks, "recency", lambda self, v: recency(self, v) + 1)
    past = ca.encode(_BACK_TO_CLOSED, starts, 10, False, method)  # vertex 0's rank 10 of 10 seen vertices
    with pytest.raises(AssertionError, match="rank past the seen vertices"):
        reader(past, 10, [3] * 7, False)
