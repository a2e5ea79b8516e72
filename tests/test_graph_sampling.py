"""Tests for vcm.models.graph_sampling, checked against brute-force BFS distances."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components, dijkstra

from vcm.formats.topology import CellKind, Topology
from vcm.models.graph_sampling import (
    Hierarchy,
    SamplingLevel,
    adjacency_from_edges,
    build_hierarchy,
    k_ring,
    latent_regions,
    link_components,
    sample_vertices,
    suggest_levels,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


# --------------------------------------------------------------------------- fixtures/helpers
def tri_grid(nx: int, ny: int, offset=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated nx-by-ny vertex grid: (positions [V,3], faces [F,3])."""
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
    pos = np.stack([x.ravel() + offset[0], y.ravel() + offset[1], np.zeros(nx * ny)], 1)
    return pos, faces


def quad_grid(nx: int, ny: int) -> np.ndarray:
    idx = np.arange(nx * ny).reshape(ny, nx)
    return np.stack([idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(),
                     idx[1:, :-1].ravel()], 1)


def read_obj(text: str) -> tuple[np.ndarray, list[list[int]]]:
    verts, faces = [], []
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(t) for t in parts[1:4]])
        elif parts[0] == "f":
            faces.append([int(t.split("/")[0]) - 1 for t in parts[1:]])
    return np.asarray(verts), faces


def first_frame(folder: str) -> tuple[np.ndarray, list[list[int]]]:
    path = DATA / folder / "frames.tar.xz"
    if not path.exists():
        pytest.skip(f"shared data {path} not available")
    with tarfile.open(path, "r:xz") as tar:
        for member in tar:  # 1.obj is the first member; stop there (no full decompression)
            if member.name.endswith("/1.obj"):
                return read_obj(tar.extractfile(member).read().decode())
    raise AssertionError("no frame 1.obj")


def polygon_edges(n: int, faces: list[list[int]]) -> np.ndarray:
    sizes = np.array([len(f) for f in faces])
    cells = np.concatenate([np.asarray(f) for f in faces])
    return Topology(n, CellKind.POLYGON, cells, sizes).edges()


def check_level(lv: SamplingLevel, keep: np.ndarray | None = None) -> None:
    """Every documented property of one level against brute-force hop distances."""
    s, r = lv.stride, lv.radius
    n, m = lv.n_in, lv.n_out
    sel = lv.selected
    assert sel.dtype == np.int64 and sel.shape == (m,)
    assert np.all(np.diff(sel) > 0) and sel.min() >= 0 and sel.max() < n
    adj = adjacency_from_edges(n, lv.fine_edges)
    reach = max(r, 2 * s - 1, s)
    dist = dijkstra(adj, unweighted=True, indices=sel, limit=reach + 0.5)  # [m, n]

    # Covering: every vertex within s-1 hops of a selected vertex.
    assert np.all(dist.min(axis=0) <= s - 1)
    # Separation: selected vertices pairwise >= s hops apart, except pairs of keep vertices.
    dsel = dist[:, sel].copy()
    np.fill_diagonal(dsel, np.inf)
    close = np.argwhere(dsel < s)
    if keep is None or keep.size == 0:
        assert close.size == 0, f"selected vertices closer than {s}: {close[:5]}"
    else:
        is_keep = np.isin(sel, keep)
        assert np.all(is_keep[close[:, 0]] & is_keep[close[:, 1]])

    # Down table: row i == r-ring of sel[i], itself first, mask exact, padding 0, K tight.
    assert lv.down_index.shape == lv.down_mask.shape and lv.down_index.shape[0] == m
    assert lv.down_index.dtype == np.int64 and lv.down_mask.dtype == bool
    assert np.all(lv.down_index[:, 0] == sel) and lv.down_mask[:, 0].all()
    assert np.all(lv.down_index[~lv.down_mask] == 0)
    # Valid entries form a prefix of each row (mask monotone), and the widest row is full.
    assert np.all(lv.down_mask[:, :-1] >= lv.down_mask[:, 1:])
    assert lv.down_mask[:, -1].any()
    got = np.zeros((m, n), bool)
    rows = np.nonzero(lv.down_mask)[0]
    got[rows, lv.down_index[lv.down_mask]] = True
    assert lv.down_mask.sum() == got.sum(), "duplicate entries in down rows"
    np.testing.assert_array_equal(got, dist <= r)
    np.testing.assert_array_equal(lv.down_dist[lv.down_mask],
                                  dist[rows, lv.down_index[lv.down_mask]])

    # Up table: row j == coarse indices of selected vertices within r hops of fine vertex j.
    assert lv.up_index.shape == lv.up_mask.shape and lv.up_index.shape[0] == n
    assert lv.up_index.dtype == np.int64 and lv.up_mask.dtype == bool
    assert np.all(lv.up_index[~lv.up_mask] == 0)
    assert np.all(lv.up_mask[:, :-1] >= lv.up_mask[:, 1:]) and lv.up_mask[:, -1].any()
    assert lv.up_mask[:, 0].all()  # r >= s-1: every fine vertex sees a coarse vertex
    got = np.zeros((n, m), bool)
    rows = np.nonzero(lv.up_mask)[0]
    got[rows, lv.up_index[lv.up_mask]] = True
    assert lv.up_mask.sum() == got.sum(), "duplicate entries in up rows"
    np.testing.assert_array_equal(got, (dist <= r).T)
    d_up = lv.up_dist
    assert np.all(d_up[:, :-1][lv.up_mask[:, 1:]] <= d_up[:, 1:][lv.up_mask[:, 1:]])  # nearest 1st

    # Coarse edges: selected pairs within 2s-1 hops.
    want = np.argwhere(np.triu(dsel <= 2 * s - 1, 1))
    ce = lv.coarse_edges
    assert ce.dtype == np.int64
    np.testing.assert_array_equal(ce.reshape(-1, 2), want.reshape(-1, 2))


def check_hierarchy(h: Hierarchy, keep=None) -> None:
    k = None if keep is None else np.asarray(keep, np.int64)
    orig = np.arange(h.levels[0].n_in)
    for i, lv in enumerate(h.levels):
        if i:
            assert lv.n_in == h.levels[i - 1].n_out
            np.testing.assert_array_equal(lv.fine_edges, h.levels[i - 1].coarse_edges)
        check_level(lv, keep=k)
        if k is not None:
            assert np.all(np.isin(k, lv.selected)), f"keep vertex dropped at level {i}"
            k = np.searchsorted(lv.selected, k)
        orig = orig[lv.selected]
    np.testing.assert_array_equal(h.latent_vertices, orig)


def n_components(n: int, edges: np.ndarray) -> int:
    return connected_components(adjacency_from_edges(n, edges), directed=False)[0]


# --------------------------------------------------------------------------- synthetic meshes
@pytest.mark.parametrize("stride,radius", [(2, 2), (2, 1), (3, 2), (3, 3), (2, 3)])
def test_triangle_grid_properties(stride, radius):
    pos, faces = tri_grid(23, 19)
    e = Topology(len(pos), CellKind.TRIANGLE, faces).edges()
    h = build_hierarchy(len(pos), e, 3, stride=stride, radius=radius, positions=pos)
    check_hierarchy(h)
    assert h.vertex_counts[-1] < h.vertex_counts[0]


def test_quad_grid_and_per_level_parameters():
    faces = quad_grid(17, 15)
    n = 17 * 15
    e = Topology(n, CellKind.QUAD, faces).edges()
    h = build_hierarchy(n, e, 3, stride=[2, 1, 3], radius=[2, 1, 2])
    check_hierarchy(h)
    assert [lv.stride for lv in h.levels] == [2, 1, 3]
    s1 = h.levels[1]  # stride 1: same-resolution conv, every vertex kept, same graph
    np.testing.assert_array_equal(s1.selected, np.arange(s1.n_in))
    np.testing.assert_array_equal(s1.coarse_edges, s1.fine_edges)


def test_nonmanifold_fin_dangling_edge_and_isolated_vertex():
    # Three triangles sharing edge (0,1) (a fin), a dangling edge 2-5, a tail 5-6-7, and the
    # unreferenced vertex 8.
    edges = np.array([[0, 1], [0, 2], [1, 2], [0, 3], [1, 3], [0, 4], [1, 4],
                      [2, 5], [5, 6], [6, 7]])
    for connect in (False, True):
        h = build_hierarchy(9, edges, 3, connect_components=connect, positions=np.eye(9, 3))
        check_hierarchy(h)
    h = build_hierarchy(9, edges, 3, connect_components=False)
    assert 8 in h.latent_vertices  # isolated vertex: its own component, always selected


def test_keep_vertices_survive_every_level_even_when_adjacent():
    pos, faces = tri_grid(30, 30)
    e = Topology(len(pos), CellKind.TRIANGLE, faces).edges()
    keep = [0, 1, 31, 899, 450]  # 0, 1 and 31 are mutually adjacent: closer than s allowed
    h = build_hierarchy(len(pos), e, 5, keep=keep, positions=pos)
    check_hierarchy(h, keep=keep)
    assert set(keep) <= set(h.latent_vertices.tolist())
    # The appendix selects keep vertices first; with no keep the latent set is smaller.
    assert len(h.latent_vertices) >= len(keep)


def test_sample_vertices_direct():
    pos, faces = tri_grid(12, 12)
    adj = adjacency_from_edges(len(pos), Topology(len(pos), CellKind.TRIANGLE, faces).edges())
    sel = sample_vertices(adj, 2, keep=[5], seed=3)
    assert 5 in sel and sel.dtype == np.int64
    np.testing.assert_array_equal(sample_vertices(adj, 1), np.arange(len(pos)))
    d = dijkstra(adj, unweighted=True, indices=sel)
    assert np.all(d.min(axis=0) <= 1)
    h = build_hierarchy(len(pos), adj_edges(adj), 1, keep=[5], seed=3)
    np.testing.assert_array_equal(h.levels[0].selected, sel)


def adj_edges(adj):
    coo = sp.triu(adj, 1).tocoo()
    return np.stack([coo.row, coo.col], 1)


def test_k_ring_matches_bfs():
    pos, faces = tri_grid(9, 7)
    adj = adjacency_from_edges(len(pos), Topology(len(pos), CellKind.TRIANGLE, faces).edges())
    d = dijkstra(adj, unweighted=True)
    for k in range(4):
        np.testing.assert_array_equal(k_ring(adj, k).toarray() > 0, d <= k)
    # One-directional, weighted input with an explicit zero: same undirected rings.
    tri = sp.triu(adj, 1).tocoo()
    upper = sp.csr_matrix((np.append(tri.data * 2.5, 0.0), (np.append(tri.row, 0),
                                                            np.append(tri.col, 0))), adj.shape)
    assert upper.nnz == tri.nnz + 1  # the explicit zero is stored
    np.testing.assert_array_equal(k_ring(upper, 2).toarray() > 0, d <= 2)


def test_determinism_and_seed_dependence():
    pos, faces = tri_grid(25, 25)
    e = Topology(len(pos), CellKind.TRIANGLE, faces).edges()
    a = build_hierarchy(len(pos), e, 3, seed=7).to_arrays()
    b = build_hierarchy(len(pos), e, 3, seed=7).to_arrays()
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    others = [build_hierarchy(len(pos), e, 1, seed=s).levels[0].selected for s in (1, 2, 3)]
    assert any(not np.array_equal(o, a["sampling.level0.selected"]) for o in others)


def test_round_trip_arrays_and_npz():
    pos, faces = tri_grid(15, 11)
    e = Topology(len(pos), CellKind.TRIANGLE, faces).edges()
    h = build_hierarchy(len(pos), e, 3, stride=[2, 2, 3], radius=[2, 1, 2], keep=[7])
    buf = io.BytesIO()
    np.savez(buf, other_weight=np.ones(3), **h.to_arrays())
    buf.seek(0)
    with np.load(buf) as z:
        h2 = Hierarchy.from_arrays(z)
    assert h2.n_levels == h.n_levels and h2.vertex_counts == h.vertex_counts
    np.testing.assert_array_equal(h2.latent_vertices, h.latent_vertices)
    for l1, l2 in zip(h.levels, h2.levels, strict=True):
        for name in SamplingLevel._ARRAYS + SamplingLevel._SCALARS:
            np.testing.assert_array_equal(getattr(l1, name), getattr(l2, name))
            assert np.asarray(getattr(l1, name)).dtype == np.asarray(getattr(l2, name)).dtype


def test_target_latent_and_suggest_levels():
    pos, faces = tri_grid(40, 40)
    e = Topology(len(pos), CellKind.TRIANGLE, faces).edges()
    h = build_hierarchy(len(pos), e, None, target_latent=10)
    assert h.vertex_counts[-1] <= 10 < h.vertex_counts[-2]
    assert suggest_levels(len(pos), e, 10) == h.n_levels
    assert build_hierarchy(len(pos), e, 0, target_latent=10000).n_levels == 0
    # Stride 1 never shrinks: stop instead of looping to the cap.
    assert build_hierarchy(len(pos), e, None, stride=1, radius=1, target_latent=10).n_levels == 1


def test_invalid_arguments():
    e = np.array([[0, 1], [1, 2]])
    with pytest.raises(ValueError, match="radius"):
        build_hierarchy(3, e, 1, stride=3, radius=1)
    with pytest.raises(ValueError, match="n_levels"):
        build_hierarchy(3, e, 2, stride=[2, 2, 2])
    with pytest.raises(ValueError, match="radius has 1 entries"):
        build_hierarchy(3, e, None, stride=[2, 2], radius=[2])
    with pytest.raises(ValueError, match="out of range"):
        build_hierarchy(3, np.array([[0, 3]]), 1)
    with pytest.raises(ValueError, match="keep"):
        build_hierarchy(3, e, 1, keep=[5])


# --------------------------------------------------------------------------- components
def many_pieces(n_pieces: int = 12):
    pos_all, faces_all, off = [], [], 0
    rng = np.random.default_rng(0)
    for i in range(n_pieces):
        nx, ny = rng.integers(3, 9, size=2)
        p, f = tri_grid(int(nx), int(ny), offset=(12.0 * (i % 4), 12.0 * (i // 4)))
        pos_all.append(p)
        faces_all.append(f + off)
        off += len(p)
    return np.concatenate(pos_all), np.concatenate(faces_all)


def test_link_components_connects_with_nearest_pairs():
    pos, faces = many_pieces()
    n = len(pos)
    e = Topology(n, CellKind.TRIANGLE, faces).edges()
    c0 = n_components(n, e)
    assert c0 == 12
    linked = link_components(n, e, pos)
    assert n_components(n, linked) == 1
    assert len(linked) == len(e) + c0 - 1  # a spanning tree of components: no redundant link
    added = linked[~(linked[:, None, :] == e[None]).all(-1).any(1)]
    # Two pieces far apart: the added edge is the globally closest vertex pair.
    p2 = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [10.5, 3, 0], [11, 0, 0]], float)
    e2 = np.array([[0, 1], [2, 3], [3, 4]])
    np.testing.assert_array_equal(link_components(5, e2, p2), [[0, 1], [1, 2], [2, 3], [3, 4]])
    assert len(added) == c0 - 1
    no_pos = link_components(n, e, None)
    assert n_components(n, no_pos) == 1 and len(no_pos) == len(e) + c0 - 1


def test_components_connected_vs_separate():
    pos, faces = many_pieces()
    n = len(pos)
    e = Topology(n, CellKind.TRIANGLE, faces).edges()
    h_sep = build_hierarchy(n, e, 4, connect_components=False)
    check_hierarchy(h_sep)
    # Separate components are each sampled: every level keeps >= 1 vertex per component.
    labels = connected_components(adjacency_from_edges(n, e), directed=False)[1]
    assert len(np.unique(labels[h_sep.latent_vertices])) == 12
    h_con = build_hierarchy(n, e, 4, positions=pos)
    check_hierarchy(h_con)
    assert h_con.vertex_counts[-1] < 12 <= h_sep.vertex_counts[-1]
    assert n_components(n, h_con.levels[0].fine_edges) == 1


# --------------------------------------------------------------------------- real data
def test_warp_cloth_bunny_triangles():
    path = DATA / "warp-cloth-bunny" / "cloth_euler_300.npz"
    if not path.exists():
        pytest.skip(f"shared data {path} not available")
    with np.load(path) as z:
        faces, pos = z["faces"], z["positions"][0]
    t = Topology(len(pos), CellKind.TRIANGLE, faces)
    h = build_hierarchy(t.n_vertices, t.edges(), 4, positions=pos, keep=[0, 100])
    check_hierarchy(h, keep=[0, 100])


def test_softgrid_tets():
    path = DATA / "warp-softbody-twist" / "softgrid_150.npz"
    if not path.exists():
        pytest.skip(f"shared data {path} not available")
    with np.load(path) as z:
        tets, pos = z["tets"], z["positions"][0]
    t = Topology(len(pos), CellKind.TETRA, tets)
    h = build_hierarchy(t.n_vertices, t.edges(), 3, positions=pos)
    check_hierarchy(h)


def test_lowpoly_cat_mixed_quads():
    folder = DATA / "lowpoly-cat-run" / "frames"
    if not folder.exists():
        pytest.skip(f"shared data {folder} not available")
    verts, faces = read_obj((folder / "cat_000001.obj").read_text())
    assert any(len(f) == 4 for f in faces)
    e = polygon_edges(len(verts), faces)
    h = build_hierarchy(len(verts), e, 3, positions=verts)
    check_hierarchy(h)


def test_chicken_crossing_components():
    verts, faces = first_frame("chicken-crossing")
    n = len(verts)
    e = Topology(n, CellKind.TRIANGLE, np.asarray(faces)).edges()
    assert n_components(n, e) == 41
    h_con = build_hierarchy(n, e, 5, positions=verts)
    check_hierarchy(h_con)
    h_sep = build_hierarchy(n, e, 5, connect_components=False)
    check_level(h_sep.levels[-1])
    assert h_sep.vertex_counts[-1] >= 41 > h_con.vertex_counts[-1]


def test_sparse_input_not_modified():
    pos, faces = tri_grid(6, 6)
    adj = adjacency_from_edges(len(pos), Topology(len(pos), CellKind.TRIANGLE, faces).edges())
    before = adj.copy()
    sample_vertices(adj, 2)
    k_ring(adj, 2)
    assert (adj != before).nnz == 0 and sp.isspmatrix_csr(adj)


def test_prefix_equals_shallower_build():
    pos, faces = tri_grid(30, 20)
    e = Topology(len(pos), CellKind.TRIANGLE, faces).edges()
    deep = build_hierarchy(len(pos), e, None, target_latent=5, keep=[3], positions=pos)
    assert deep.n_levels >= 3
    cut = deep.prefix(2)
    shallow = build_hierarchy(len(pos), e, 2, keep=[3], positions=pos)
    a, b = cut.to_arrays(), shallow.to_arrays()
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert deep.prefix(0).n_levels == 0 and deep.prefix(0).latent_vertices.size == len(pos)


def test_positions_sequence_uses_first_frame():
    pos, faces = many_pieces(4)
    e = Topology(len(pos), CellKind.TRIANGLE, faces).edges()
    seq = np.stack([pos, pos[::-1]])
    np.testing.assert_array_equal(link_components(len(pos), e, seq),
                                  link_components(len(pos), e, pos))


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 60),
    p=st.floats(0.0, 0.15),
    stride=st.integers(1, 3),
    extra_r=st.integers(0, 2),
    n_keep=st.integers(0, 4),
    connect=st.booleans(),
    seed=st.integers(0, 2**31 - 1),
)
def test_random_graphs(n, p, stride, extra_r, n_keep, connect, seed):
    """Sparse random graphs: many components, isolated vertices, arbitrary keep sets."""
    rng = np.random.default_rng(seed)
    iu = np.argwhere(np.triu(rng.random((n, n)) < p, 1))
    keep = rng.choice(n, size=min(n_keep, n), replace=False)
    pos = rng.random((n, 3)) if rng.random() < 0.5 else None
    radius = max(stride - 1, 0) + extra_r
    h = build_hierarchy(n, iu, 3, stride=stride, radius=radius, keep=keep,
                        connect_components=connect, positions=pos, seed=seed)
    check_hierarchy(h, keep=keep)
    if connect:
        assert n_components(n, h.levels[0].fine_edges) == 1


def _component_mst_length(n, edges, pos):
    from scipy.sparse.csgraph import minimum_spanning_tree
    from scipy.spatial.distance import cdist

    _, labels = connected_components(adjacency_from_edges(n, edges), directed=False)
    c = labels.max() + 1
    dmin = np.zeros((c, c))
    for i in range(c):
        for j in range(i + 1, c):
            dmin[i, j] = cdist(pos[labels == i], pos[labels == j]).min()
    return minimum_spanning_tree(sp.csr_matrix(dmin + np.triu(np.full((c, c), 1e-12), 1))).sum()


def test_link_components_is_exact_where_knn_misses():
    # Two dense 10x10 patches (spacing 0.01) 0.5 apart, each with a tail vertex far away; the two
    # tails are 0.6 apart. Every patch point's 9 nearest neighbours are in its own patch, so the
    # k-NN candidates only offer the 0.6 tail link; the exact fallback must find the 0.5 one.
    g = np.stack(np.meshgrid(np.arange(10) * 0.01, np.arange(10) * 0.01), -1).reshape(-1, 2)
    patch = np.c_[g, np.zeros(100)]
    pos = np.concatenate([patch, patch + [0.59, 0, 0], [[0.2, 5, 0], [0.8, 5, 0]]])
    _, faces = tri_grid(10, 10)
    pe = Topology(100, CellKind.TRIANGLE, faces).edges()
    e = np.concatenate([pe, pe + 100, [[0, 200], [100, 201]]])
    assert n_components(202, e) == 2
    linked = link_components(202, e, pos)
    new = {tuple(r) for r in linked.tolist()} - {tuple(r) for r in np.sort(e, 1).tolist()}
    assert len(new) == 1
    (a, b), = new
    assert a < 100 <= b < 200 and np.isclose(np.linalg.norm(pos[a] - pos[b]), 0.5)


@settings(max_examples=25, deadline=None)
@given(n_clusters=st.integers(2, 9), seed=st.integers(0, 2**31 - 1))
def test_link_components_random_clusters_mst(n_clusters, seed):
    rng = np.random.default_rng(seed)
    pos_all, edges, off = [], [], 0
    for _ in range(n_clusters):
        m = int(rng.integers(1, 30))
        centre = rng.random(3) * 4
        pos_all.append(centre + rng.normal(scale=rng.choice([0.01, 0.3]), size=(m, 3)))
        edges.append(np.stack([np.arange(m - 1), np.arange(1, m)], 1) + off)  # a chain
        off += m
    pos, e = np.concatenate(pos_all), np.concatenate(edges)
    n = len(pos)
    linked = link_components(n, e, pos)
    assert n_components(n, linked) == 1 and len(linked) == len(e) + n_clusters - 1
    new = linked[~(linked[:, None, :] == np.sort(e, 1)[None]).all(-1).any(1)]
    length = np.linalg.norm(pos[new[:, 0]] - pos[new[:, 1]], axis=1).sum()
    assert np.isclose(length, _component_mst_length(n, e, pos), rtol=1e-9, atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(st.integers(8, 60), st.floats(0.05, 0.4), st.integers(1, 5), st.integers(0, 2**31 - 1))
def test_latent_regions_are_the_hop_voronoi_cells(n, p, n_src, seed):
    rng = np.random.default_rng(seed)
    a = sp.random(n, n, density=p, random_state=rng, format="coo")
    edges = np.stack([a.row, a.col], axis=1)
    src = rng.choice(n, size=min(n_src, n), replace=False)
    owner, hops, radius = latent_regions(n, edges, src)
    d = dijkstra(adjacency_from_edges(n, edges), unweighted=True, indices=src)
    reach = np.isfinite(d.min(axis=0))
    assert (owner[~reach] == -1).all()
    # Each reachable vertex belongs to a nearest source (the lowest index among ties).
    np.testing.assert_array_equal(owner[reach], d[:, reach].argmin(axis=0))
    assert (owner[src] == np.arange(len(src))).all()
    for k in range(len(src)):
        members = owner == k
        assert (hops[k, members] == 0).all()
        # Outside: the distance to the nearest member, by brute force.
        dm = dijkstra(adjacency_from_edges(n, edges), unweighted=True,
                      indices=np.nonzero(members)[0]).min(axis=0)
        np.testing.assert_array_equal(hops[k], dm.astype(np.float32))
        assert radius[k] == d[k, members].max()


# --------------------------------------------------------------------------- neighbour cap
def _grid_level(n: int = 9):
    """A planar triangulated ``n x n`` grid (all diagonals one way: centrally symmetric at every
    interior vertex), its level-0 tables and positions."""
    from vcm.formats import Topology

    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])
    topo = Topology(n * n, "triangle", tris)
    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    pos = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], 1)
    h = build_hierarchy(n * n, topo.edges(), 1, stride=1, radius=2)
    return h.levels[0], pos


def _offsets(index, mask, pos, centers, row):
    return {tuple(np.round(pos[j] - centers[row], 6)[:2]) for j in index[row][mask[row]]}


@pytest.mark.parametrize("cap", [9, 12, 13])
def test_distance_cap_keeps_symmetric_neighbourhoods_on_a_grid(cap):
    from vcm.models.graph_sampling import cap_table

    lv, pos = _grid_level()
    centre = 4 * 9 + 4  # interior: its full 2-ring (19 vertices) is centrally symmetric
    full = _offsets(lv.down_index, lv.down_mask, pos, pos, centre)
    assert len(full) == 19 and all((-x, -y) in full for x, y in full)
    idx, msk = cap_table(lv.down_index, lv.down_mask, cap, pos, pos, "distance")
    assert idx.shape[1] == cap and msk.sum(1).max() == cap and idx[centre, 0] == centre
    kept = _offsets(idx, msk, pos, pos, centre)
    assert len(kept) == cap and kept <= full
    imbalance = np.linalg.norm(np.sum([k for k in kept], 0))
    dist = sorted(np.hypot(*k) for k in kept)
    # The nearest ones by distance (1, 4 at 1, 4 at sqrt 2, then the 4 at 2 ...).
    assert dist == sorted(np.hypot(*k) for k in full)[:cap]
    if cap in (9, 13):   # a symmetric choice exists: it is the one made
        assert all((-x, -y) in kept for x, y in kept), kept
        assert imbalance == 0
    else:                # 12 = 9 + 3 of the 4 at distance 2: one unmatched, no whole side lost
        assert imbalance == pytest.approx(2.0)
        assert {np.sign(x) for x, _ in kept} == {-1, 0, 1}
        assert {np.sign(y) for _, y in kept} == {-1, 0, 1}
    # Regression: the old "first 12 in table order" cap is one-sided on the same grid.
    old_i, old_m = cap_table(lv.down_index, lv.down_mask, cap, pos, pos, "index")
    old = _offsets(old_i, old_m, pos, pos, centre)
    if cap == 12:
        assert np.linalg.norm(np.sum([k for k in old], 0)) > 2.5


def test_distance_cap_on_up_tables_and_padding():
    from vcm.models.graph_sampling import cap_table

    n = 11
    from vcm.formats import Topology

    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])
    h = build_hierarchy(n * n, Topology(n * n, "triangle", tris).edges(), 1, stride=2, radius=2)
    lv = h.levels[0]
    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    pos = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], 1)
    coarse = pos[lv.selected]
    cap = 3
    ci, cm = cap_table(lv.up_index, lv.up_mask, cap, pos, coarse, "distance")
    for r in range(lv.n_in):
        valid = lv.up_index[r][lv.up_mask[r]]
        kept = ci[r][cm[r]]
        assert set(kept) <= set(valid) and len(kept) == min(cap, valid.size)
        dk = np.linalg.norm(coarse[kept] - pos[r], axis=1)
        dv = np.sort(np.linalg.norm(coarse[valid] - pos[r], axis=1))
        np.testing.assert_allclose(np.sort(dk), dv[:len(kept)])
        assert np.all(np.diff(dk) >= -1e-12)          # nearest first
        assert not cm[r, len(kept):].any()            # left-packed
    # No cap: the table comes back as it was (not truncated to the widest kept row).
    full_index, full_mask = cap_table(lv.up_index, lv.up_mask, None, pos, coarse)
    assert np.array_equal(full_index, lv.up_index) and np.array_equal(full_mask, lv.up_mask)
    with pytest.raises(ValueError):
        cap_table(lv.up_index, lv.up_mask, 3, pos, coarse, "bogus")


def test_hops_cap_keeps_whole_rings_then_nearest_balanced():
    from vcm.models.graph_sampling import cap_table

    lv, pos = _grid_level()
    centre = 4 * 9 + 4
    idx, msk = cap_table(lv.down_index, lv.down_mask, 12, pos, pos, "hops", lv.down_dist)
    kept = _offsets(idx, msk, pos, pos, centre)
    ring1 = {(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (0, 0)}
    assert ring1 <= kept and len(kept) == 12
    rest = kept - ring1   # 5 of the 2-ring: both at sqrt 2, then 3 of the 4 at distance 2
    assert {(1, -1), (-1, 1)} <= rest
    assert sorted(np.hypot(*k) for k in rest) == pytest.approx([2 ** 0.5] * 2 + [2.0] * 3)
    assert np.linalg.norm(np.sum(list(kept), 0)) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        cap_table(lv.down_index, lv.down_mask, 12, pos, pos, "hops")
