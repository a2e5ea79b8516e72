"""The autoencoder, its config and the derived hierarchy."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from helpers import grid_topology, shared_path  # noqa: E402

from vcm.models.config import ModelConfig, choose_levels  # noqa: E402
from vcm.models.training import build_model, build_model_hierarchy  # noqa: E402


def test_config_json_round_trip():
    cfg = ModelConfig(channels=[8, 16], latent_channels=5, latent_vertices=[3, 1])
    assert ModelConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError):
        ModelConfig.from_dict({"chanels": [1]})
    assert cfg.block_channels(4) == [3, 8, 16, 16, 5]


def test_choose_levels_prefers_count_nearest_target_in_log_scale():
    assert choose_levels([7061, 1978, 435, 74, 12, 4], 7) == 4     # 12 is nearer 7 than 4
    assert choose_levels([7061, 1978, 435, 74, 20, 6], 7) == 5
    assert choose_levels([10, 3], 7) == 1


def test_block_count_derived_from_mesh_size():
    topo = grid_topology(40, 40)
    h = build_model_hierarchy(topo, ModelConfig())
    assert 3 <= h.latent_vertices.size <= 16
    h2 = build_model_hierarchy(topo, ModelConfig(n_blocks=2))
    assert h2.n_levels == 2


def test_latent_vertices_are_kept():
    topo = grid_topology(20, 20)
    keep = [0, 399, 210]
    h = build_model_hierarchy(topo, ModelConfig(latent_vertices=keep))
    assert set(keep) <= set(h.latent_vertices.tolist())


def test_autoencoder_shapes_and_parameter_count():
    topo = grid_topology(12, 10)
    cfg = ModelConfig(channels=[8, 16], latent_channels=4, basis_size=5, max_neighbors=None)
    h = build_model_hierarchy(topo, cfg)
    ae = build_model(h, cfg)
    x = torch.randn(3, topo.n_vertices, 3)
    z = ae.encode(x)
    assert z.shape == (3, h.latent_vertices.size, 4)
    assert ae.decode(z).shape == x.shape
    expected = 0
    ch = cfg.block_channels(h.n_levels)
    for i, lv in enumerate(h.levels):
        i_c, o_c = ch[i], ch[i + 1]
        res_c = 0 if i_c == o_c else i_c * o_c
        expected += i_c * o_c * 5 + 5 * lv.down_mask.sum() + o_c + lv.down_mask.sum() + res_c
        expected += o_c * i_c * 5 + 5 * lv.up_mask.sum() + i_c + lv.up_mask.sum() + res_c
    assert ae.n_parameters() == expected


def test_no_fully_connected_layer():
    topo = grid_topology(8, 8)
    ae = build_model(build_model_hierarchy(topo, ModelConfig()), ModelConfig())
    assert not any(isinstance(m, torch.nn.Linear) for m in ae.modules())


def test_latent_rows_are_local():
    # Editing one latent row changes the decoded mesh mostly near that latent vertex.
    topo = grid_topology(30, 30)
    # The convolutional network's locality (the PCA linear path is global by construction).
    cfg = ModelConfig(n_blocks=3, channels=[8, 16], latent_channels=4, linear_path=False)
    h = build_model_hierarchy(topo, cfg)
    torch.manual_seed(0)
    ae = build_model(h, cfg).eval()
    z = torch.zeros(1, h.latent_vertices.size, 4)
    with torch.no_grad():
        base = ae.decode(z)
    z2 = z.clone()
    z2[0, 0] += 1.0
    with torch.no_grad():
        diff = (ae.decode(z2) - base).norm(dim=2)[0]
    assert float(diff.max()) > 0
    assert float((diff > 1e-6).float().mean()) < 1.0  # some vertices untouched


@pytest.mark.parametrize("seam", [0, 1, 2])
def test_region_restricted_decoder_confines_a_row_to_its_region_plus_seam(seam):
    # With placed latent vertices the coarse decoder blocks only connect vertices of one
    # latent region, so a row moves nothing farther than the seam's reach from its region:
    # exactly zero change there, for any weights. The unrestricted decoder does move it.
    import numpy as np

    from vcm.models.graph_sampling import latent_regions

    topo = grid_topology(40, 40)
    keep = [0, 39, 1560, 1599, 820]
    base_cfg = ModelConfig(n_blocks=4, channels=[8, 16], latent_channels=4, latent_vertices=keep)
    out = {}
    for name, cfg in (("local", ModelConfig(**{**base_cfg.to_dict(), "seam_levels": seam})),
                      ("full", ModelConfig(**{**base_cfg.to_dict(), "seam_levels": None}))):
        h = build_model_hierarchy(topo, cfg)
        assert set(keep) <= set(h.latent_vertices.tolist())
        torch.manual_seed(0)
        ae = build_model(h, cfg).eval()
        z = torch.randn(1, h.latent_vertices.size, 4)
        row = h.latent_vertices.tolist().index(1599)
        z2 = z.clone()
        z2[0, row] += 3.0
        with torch.no_grad():
            out[name] = (ae.decode(z2) - ae.decode(z)).norm(dim=2)[0].numpy()
        _, hops, _ = latent_regions(topo.n_vertices, topo.edges(), h.latent_vertices)
        out[name + "_hops"] = hops[row]
        assert all(lv.up_mask.any(axis=1).all() for lv in h.levels)  # no empty up row
    # Reach of the free blocks: r hops of graph k, one of which spans <= (2s-1)**k mesh hops.
    reach = sum(2 * 3 ** k for k in range(seam))
    far = out["local_hops"] > reach
    assert far.sum() > 0.5 * topo.n_vertices
    assert np.abs(out["local"][far]).max() == 0.0
    assert out["local"][out["local_hops"] == 0].max() > 0  # its own region does move
    assert out["full"][far].max() > 1e-4


@pytest.mark.parametrize("name,seam", [("warp-softbody-twist", 1), ("chicken-crossing", 2)])
def test_region_restriction_on_tets_and_multi_component_meshes(name, seam):
    # Tetrahedral (wide neighbourhoods) and 41-component meshes: every up row keeps an entry and
    # a row's influence stops at the seam, measured on the linked graph the cells come from.
    # (The 16^3 tet grid is only ~15 hops across, so it gets the 2-hop seam of one free level.)

    from vcm.formats import read_sequence
    from vcm.models.graph_sampling import latent_regions
    from vcm.models.latent_edit import geodesic_extremities

    files = {"warp-softbody-twist": "softgrid_150.npz", "chicken-crossing": "frames.tar.xz"}
    seq = read_sequence(shared_path(name, files[name]))
    rest = seq.read(0, 1)[0]
    keep = [int(v) for v in geodesic_extremities(rest, seq.topology.edges(), 4)]
    cfg = ModelConfig(channels=[8, 8, 16], latent_channels=4, basis_size=4, max_neighbors=10,
                      latent_vertices=keep, seam_levels=seam)
    h = build_model_hierarchy(seq.topology, cfg, rest)
    assert set(keep) <= set(h.latent_vertices.tolist())
    assert all(lv.up_mask.any(axis=1).all() for lv in h.levels)
    torch.manual_seed(0)
    ae = build_model(h, cfg).eval()
    _, hops, _ = latent_regions(seq.n_vertices, h.levels[0].fine_edges, h.latent_vertices)
    z = torch.randn(1, h.latent_vertices.size, 4)
    for row in (h.latent_vertices.tolist().index(keep[1]), h.latent_vertices.tolist().index(keep[0])):
        z2 = z.clone()
        z2[0, row] += 3.0
        with torch.no_grad():
            change = (ae.decode(z2) - ae.decode(z)).norm(dim=2)[0].numpy()
        far = hops[row] > sum(2 * 3 ** k for k in range(seam))
        assert far.any() and float(change[far].max()) == 0.0, (name, row)
        assert float(change[hops[row] == 0].max()) > 0
