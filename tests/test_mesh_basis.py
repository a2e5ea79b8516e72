"""The mesh layout of a packed basis (``BASIS_MESH``, docs/format-bundle.md §5; 2026-12-25,
session 10): each vertex predicted from its neighbours one breadth-first level nearer the roots.
Exact round trips on every cell kind and on meshes in several parts, the layout chosen where it
packs smaller, bundles of the layouts before it still load unchanged, and hostile input refused
with one error."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from helpers import grid_positions, grid_quads, grid_topology

from vcm.errors import StreamError
from vcm.models import container as c
from vcm.models.container import unpack_sections
from vcm.models.loader import load_model

DATA = Path(__file__).parent / "data"
RNG = np.random.default_rng(1810)


def _smooth_rows(pos: np.ndarray, k: int) -> np.ndarray:
    """``k`` smooth int16 functions of the vertices, three values per vertex (a basis' layout)."""
    x, y = pos[:, 0], pos[:, 1]
    rows = [np.stack([np.sin((j + 1) * x + y), np.cos(x - (j + 2) * y), x * y * (j - 1)], 1).reshape(-1)
            for j in range(k)]
    return np.rint(3000 * np.asarray(rows)).astype(np.int16)


def test_breadth_first_levels_are_the_spec():
    # A path 0-1-2-3 and a separate triangle 4-5-6, an isolated vertex 7.
    cells = np.array([[0, 1, 2], [1, 2, 3], [4, 5, 6]])
    mesh = c.MeshOrder(cells, 3, 8)
    levels = [mesh.order[a:b].tolist() for a, b in zip(mesh.bounds[:-1], mesh.bounds[1:], strict=True)]
    assert levels == [[0, 4, 7], [1, 2, 5, 6], [3]]  # roots: the lowest vertex of each part
    # Vertex 3's parents are 1 and 2 (level 1); 1 and 2 have parent 0: A + (A - B) / 2 at level 2.
    v = np.array([[4, 10, 21, 99, 5, 6, 7, -3]])
    r = mesh.predict_residuals(v)
    a3 = (2 * (10 + 21) + 2) // 4  # round(mean(10, 21)) = 16 (halves round up)
    b3 = 4  # the rounded mean of 1's and 2's own parent means (both vertex 0's value, 4)
    assert a3 == 16 and r[0, mesh.order.tolist().index(3)] == 99 - (a3 + (a3 - b3 + 1) // 2)
    assert r[0, mesh.order.tolist().index(1)] == 10 - 4 and r[0, 0] == 4
    assert np.array_equal(mesh.reconstruct(r), v)


@pytest.mark.parametrize("kind", ["triangle", "quad", "tetra", "polygon", "edge"])
def test_mesh_layout_round_trips_exactly(kind):
    nx, ny = 9, 7
    pos = grid_positions(nx, ny, 0.3).astype(np.float64)
    sizes = None
    if kind in ("triangle", "quad"):
        topo = grid_topology(nx, ny, kind)
        cells, corners = topo.cells, topo.kind.corners
    elif kind == "tetra":
        q = grid_quads(nx, ny)
        cells, corners = np.concatenate([q[:, [0, 1, 2, 3]], q[:, [1, 2, 3, 0]]]), 4
    elif kind == "polygon":
        q = grid_quads(nx, ny)
        tri = np.concatenate([q[:5, :3]])
        cells = np.concatenate([q[5:].reshape(-1), tri.reshape(-1)])
        sizes, corners = np.array([4] * (len(q) - 5) + [3] * 5), None
    else:
        idx = np.arange(nx * ny)
        cells, corners = np.stack([idx[:-1], idx[1:]], 1), 2
    mesh = c.MeshOrder(cells, corners, nx * ny, sizes)
    smooth = _smooth_rows(pos, 4)
    for q in (smooth, RNG.integers(-32768, 32768, (3, 3 * nx * ny)).astype(np.int16),
              np.full((2, 3 * nx * ny), -32768, np.int16), np.full((1, 3 * nx * ny), 32767, np.int16)):
        r = mesh.predict_residuals(q.reshape(len(q), -1, 3).transpose(0, 2, 1).reshape(-1, nx * ny))
        assert r.shape == (3 * len(q), nx * ny)
        blob = c.pack_basis(q, mesh)
        assert np.array_equal(c.unpack_basis(blob, *q.shape, "b", "x", mesh), q)
        forced = bytes([c.BASIS_MESH]) + c.pack_ints(((r + 32768) % 65536) - 32768, 2)
        assert np.array_equal(c.unpack_basis(forced, *q.shape, "b", "x", mesh), q)  # the wrap


def test_mesh_layout_is_smaller_than_vertex_differences_on_a_scrambled_order():
    """A capture's vertex order is not the mesh's: the differences along it are large, the
    neighbours' prediction is not."""
    nx, ny = 30, 24
    perm = RNG.permutation(nx * ny)
    inv = np.argsort(perm)
    topo = grid_topology(nx, ny)
    pos = grid_positions(nx, ny, 0.1).astype(np.float64)[perm]
    q = _smooth_rows(pos, 6)
    mesh = c.MeshOrder(inv[topo.cells], 3, nx * ny)
    packed, delta = c.pack_basis(q, mesh), c.pack_basis(q)
    assert packed[0] == c.BASIS_MESH and len(packed) < 0.85 * len(delta)


def test_hostile_mesh_layouts_are_refused():
    topo = grid_topology(6, 5)
    mesh = c.MeshOrder(topo.cells, 3, 30)
    q = _smooth_rows(grid_positions(6, 5).astype(np.float64), 2)
    r = mesh.predict_residuals(q.reshape(2, -1, 3).transpose(0, 2, 1).reshape(6, -1))
    blob = bytes([c.BASIS_MESH]) + c.pack_ints(((r + 32768) % 65536) - 32768, 2)
    assert np.array_equal(c.unpack_basis(blob, *q.shape, "b", "x", mesh), q)
    with pytest.raises(StreamError, match="needs the bundle's mesh"):
        c.unpack_basis(blob, *q.shape, "b", "x")
    with pytest.raises(StreamError, match="needs the bundle's mesh"):
        c.unpack_basis(blob, *q.shape, "b", "x", c.MeshOrder(topo.cells, 3, 31))  # not its mesh
    with pytest.raises(StreamError, match="not vertices"):
        c.unpack_basis(blob, 2, 89, "b", "x", mesh)
    with pytest.raises(StreamError, match="inflate|corrupt"):
        c.unpack_basis(blob[:-5], *q.shape, "b", "x", mesh)
    with pytest.raises(StreamError, match="outside the mesh"):
        c.MeshOrder(np.array([[0, 1, 30]]), 3, 30)
    with pytest.raises(StreamError, match="outside the mesh"):
        c.MeshOrder(np.array([[0, -1, 2]]), 3, 30)
    with pytest.raises(StreamError, match="polygon sizes"):
        c.MeshOrder(np.arange(7), None, 30, np.array([4, 4]))


def test_a_packed_bundle_of_the_vertex_difference_layout_still_loads():
    """tests/data/v3-grid-prigid-delta.vcmm: a packed piecewise-rigid bundle written by b0087a6
    (basis layout 1, before the mesh layout): the same bytes and hash, the same frames; this
    writer codes the same model's basis in the mesh layout, smaller, and it reloads exactly."""
    from vcm.models.prigid_bundle import PiecewiseRigidBundle

    data = (DATA / "v3-grid-prigid-delta.vcmm").read_bytes()
    want = json.loads((DATA / "v3-grid-prigid-delta.json").read_text())
    old = load_model(data)
    assert isinstance(old, PiecewiseRigidBundle)
    secs = unpack_sections(data, required=("meta",))[2]
    assert secs["basis"][8 + 4 * old.k] == c.BASIS_DELTA
    assert old.to_bytes() == data and old.decoder_hash == want["model_hash"]
    lat = np.asarray(want["latents"], np.float32)
    assert np.allclose(old.decode(lat)[:, ::10], np.asarray(want["decoded_every_10th_vertex"]), atol=1e-6)
    # Written again by this code (a copy that forgets the file's bytes): the mesh layout.
    again = PiecewiseRigidBundle(old.topology, old.template, old.sources, old.decay, old.centres,
                                 old.scales, old._mean_q, old.mean_step, old._basis_q, old.steps,
                                 dict(old.metadata), "<x>", old.template_step)
    new = again.to_bytes()
    new_secs = unpack_sections(new, required=("meta",))[2]
    assert new_secs["basis"][8 + 4 * old.k] == c.BASIS_MESH and len(new) < len(data)
    back = load_model(new)
    assert np.array_equal(back._basis_q, old._basis_q) and back.to_bytes() == new
    assert back.decode(lat).tobytes() == old.decode(lat).tobytes()
    # Hostile: the mesh the basis is predicted along must be the bundle's, whole.
    basis = bytearray(new_secs["basis"])
    basis[-3] ^= 0x55
    from vcm.models.container import FLAG_PACKED, pack_sections

    with pytest.raises(StreamError):
        load_model(pack_sections({**new_secs, "basis": bytes(basis)}, FLAG_PACKED, version=2))
    head = struct.pack("<II", old.k, 3 * old.n_vertices) + new_secs["basis"][8:8 + 4 * old.k]
    short = head + bytes([c.BASIS_MESH])
    with pytest.raises(StreamError, match="piecewise-rigid model bundle is invalid"):
        load_model(pack_sections({**new_secs, "basis": short}, FLAG_PACKED, version=2))
