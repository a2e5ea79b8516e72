"""Localized latent codes on real models: latent vertices at chosen places, region mixing,
and the ``vcm latents`` / ``mix`` / ``interpolate`` commands.

The dance test trains a small network (about a minute on one CPU core) with latent vertices at
the geodesic extremities (torso, head, hands, feet) and checks that taking one body part's
latent row from another frame moves that part and leaves the rest of the body within the
model's own reconstruction error. See docs/localized.md for the measurements behind the
thresholds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO, assert_user_error, run, shared_path

from vcm.formats import MeshSequence, Topology, read_sequence, write_sequence
from vcm.models.config import ModelConfig
from vcm.models.graph_sampling import latent_regions
from vcm.models.latent_edit import (
    body_part_labels,
    geodesic_extremities,
    mix_report,
    receptive_fields,
)

pytest.importorskip("torch")  # every test here builds or trains a network

#: The light network of benchmarks/bench_locality.py: trains in about a minute on one core.
# Pinned (equal to the ModelConfig defaults today) so these tests keep their cost when the
# defaults grow.
LIGHT = dict(channels=[16, 16, 32, 32], basis_size=8, max_neighbors=12)


def _train(positions, topology, config, **kw):
    """Train on one torch thread (the machines running the tests are shared)."""
    import torch

    from vcm.models.training import train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return train(positions, topology, config, progress=False, **kw)
    finally:
        torch.set_num_threads(threads)


# --------------------------------------------------------------------------- dance
@pytest.fixture(scope="module")
def dance_sequence() -> tuple[MeshSequence, np.ndarray]:
    """The dance sequence (frames read on demand) and the geodesic extremities of its first
    frame."""
    seq = read_sequence(shared_path("dance", "frames.tar.xz"))
    return seq, geodesic_extremities(seq.read(0, 1)[0], seq.topology.edges(), 5)


@pytest.fixture(scope="module")
def dance(dance_sequence):
    """All dance frames and a light network trained on every 4th of them."""
    seq, ext = dance_sequence
    pos, topo = seq.positions, seq.topology
    cfg = ModelConfig(latent_vertices=[int(v) for v in ext], **LIGHT)
    # 60 epochs on every 4th frame: ~45-75 s on one shared core; the time budget bounds slower
    # machines (they get fewer epochs and a larger reconstruction error, which the criteria
    # below are relative to).
    bundle = _train(pos[::4], topo, cfg, epochs=60, time_budget=110.0, batch_size=8)
    return pos, topo, ext, bundle


@pytest.mark.slow
def test_mixing_one_body_part_changes_only_that_part(dance) -> None:
    pos, topo, ext, bundle = dance
    lv = [int(v) for v in bundle.latent_vertices]
    assert all(int(v) in lv for v in ext), (ext, lv)
    assert bundle.metadata["config"]["seam_levels"] == "auto"  # placed: region-restricted decoder
    labels = body_part_labels(pos[0], ext)
    assert labels[0] == "torso" and sorted(labels[1:]) == ["foot 1", "foot 2", "hand 1",
                                                          "hand 2", "head"]
    # The head is the top of the body and the feet its bottom (y is up in dance).
    heights = {lab: pos[0][int(v), 1] for lab, v in zip(labels, ext, strict=True)}
    assert heights["head"] > max(heights["hand 1"], heights["hand 2"], heights["torso"])
    assert max(heights["foot 1"], heights["foot 2"]) < heights["torso"]

    recon = bundle.decode(bundle.encode(pos))
    err = np.linalg.norm(recon - pos, axis=2)
    recon_mean, recon_p95 = float(err.mean()), float(np.percentile(err, 95))
    fields = receptive_fields(bundle)
    _, hops, _ = latent_regions(topo.n_vertices, topo.edges(), bundle.latent_vertices)
    a = 0
    centred = pos - pos.mean(axis=1, keepdims=True)
    b = int(np.linalg.norm(centred - centred[a], axis=2).mean(axis=1).argmax())  # far pose
    diag = float(np.linalg.norm(np.ptp(pos.reshape(-1, 3), axis=0)))

    for lab, v in zip(labels[1:], ext[1:], strict=True):
        row = lv.index(int(v))
        rep = mix_report(bundle, pos[a], pos[b], [row], fields)
        s = rep.summary()
        # The region moves, by most of what replacing every row would move it ...
        assert s["inside_mean"] > 0.5 * s["inside_target_mean"], (lab, s)
        assert s["inside_mean"] > 20 * s["outside_mean"], (lab, s)
        # ... and the rest of the body stays within the model's reconstruction error: its
        # mean change is a small fraction of the mean error, 95 % of it is below the error's
        # 95th percentile. (Measured on a 240 s model: outside mean 0.01-0.07x the mean
        # error, outside p95 0; docs/localized.md.)
        assert s["outside_mean"] < 0.25 * recon_mean, (lab, s, recon_mean)
        assert s["outside_p95"] < 0.5 * recon_p95, (lab, s, recon_p95)
        # Beyond the seam (8 hops from the row's geodesic region: the reach of the two
        # finest decoder blocks) nothing moves at all, by construction of the decoder.
        far = hops[row] > 8
        assert far.sum() > 0.5 * topo.n_vertices
        assert float(rep.change[far].max()) < 1e-5 * diag, (lab, float(rep.change[far].max()))

    # Control: taking every latent row from B moves the rest of the body, and breaks the
    # bounds above, so they can tell a local edit from a global one.
    head = lv.index(int(ext[labels.index("head")]))
    all_rows = mix_report(bundle, pos[a], pos[b], range(bundle.n_latent_vertices), fields)
    outside_all = float(all_rows.change[fields.owner != head].mean())
    assert outside_all > recon_mean, (outside_all, recon_mean)


def test_unrestricted_decoder_leaks_everywhere(dance_sequence) -> None:
    """Without the region restriction (the paper's decoder) one row reaches the whole mesh."""
    import torch

    from vcm.models.training import build_model, build_model_hierarchy

    seq, ext = dance_sequence
    topo = seq.topology
    for seam, expect_far_zero in ((None, False), ("auto", True)):
        cfg = ModelConfig(latent_vertices=[int(v) for v in ext], seam_levels=seam, **LIGHT)
        h = build_model_hierarchy(topo, cfg)
        torch.manual_seed(0)
        ae = build_model(h, cfg).eval()
        row = h.latent_vertices.tolist().index(int(ext[1]))
        z = torch.randn(1, h.latent_vertices.size, cfg.latent_channels)
        z2 = z.clone()
        z2[0, row] += 1.0
        with torch.no_grad():
            change = (ae.decode(z2) - ae.decode(z)).norm(dim=2)[0].numpy()
        _, hops, _ = latent_regions(topo.n_vertices, topo.edges(), h.latent_vertices)
        far = hops[row] > 8
        assert (float(change[far].max()) == 0.0) == expect_far_zero, (seam, change[far].max())


# --------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> tuple[Path, Path, Path, int, int]:
    """An untrained bundle for 16 bunny-cloth frames, and two frames as OBJ."""
    tmp = tmp_path_factory.mktemp("localized-cli")
    with np.load(DEMO) as z:
        positions, faces = z["positions"][::8].astype(np.float32), z["faces"]
    topo = Topology(positions.shape[1], "triangle", faces)
    ext = geodesic_extremities(positions[0], topo.edges(), 3)
    cfg = ModelConfig(latent_vertices=[int(v) for v in ext], channels=[8, 16], basis_size=8,
                      max_neighbors=9)
    # Untrained (no epoch runs): these tests drive the command line, not the quality.
    from vcm.models.training import Trainer

    trainer = Trainer(positions, topo, cfg, batch_size=8)
    trainer.fit(epochs=0, progress=False)
    bundle = trainer.bundle()
    model = tmp / "tiny.vcmm"
    bundle.save(model)
    paths = []
    for name, t in (("A.obj", 0), ("B.obj", len(positions) - 1)):
        write_sequence(MeshSequence.from_arrays(positions[t:t + 1], topo), tmp / name)
        paths.append(tmp / name)
    return model, paths[0], paths[1], topo.n_vertices, bundle.n_latent_vertices


def test_cli_latents_mix_interpolate(tiny_model, tmp_path: Path) -> None:
    model, a, b, n_vertices, n_lv = tiny_model
    code, out, err = run("latents", model)
    assert code == 0, err
    assert len(out.strip().splitlines()) == n_lv + 1  # header + one line per latent vertex

    code, out, err = run("latents", model, "--json")
    assert code == 0, err
    rows = json.loads(out)
    assert [r["latent"] for r in rows] == list(range(n_lv))
    assert sum(r["region_vertices"] for r in rows) == n_vertices

    ply = tmp_path / "receptive.ply"
    code, out, err = run("latents", model, "--export", ply)
    assert code == 0, err
    assert ply.is_file() and (tmp_path / "receptive.png").is_file()
    seq = read_sequence(ply)
    assert seq.n_vertices == n_vertices
    rgb = seq.attributes["rgb"]
    assert rgb.shape[-2:] == (n_vertices, 3)
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) >= 2  # regions get distinct colours

    mixed = tmp_path / "mixed.obj"
    code, out, err = run("mix", a, b, "--take", "0,1", "-m", model, "-o", mixed)
    assert code == 0, err
    assert read_sequence(mixed).positions.shape == (1, n_vertices, 3)

    frames = tmp_path / "interp"
    code, out, err = run("interpolate", a, b, "--vertices", "1", "--steps", "4", "-m", model,
                         "-o", frames)
    assert code == 0, err
    seq = read_sequence(frames)
    assert seq.positions.shape == (4, n_vertices, 3)


@pytest.mark.parametrize("args", [
    ["mix", "{a}", "{b}", "--take", "99"],
    ["interpolate", "{a}", "{b}", "--vertices", "99", "-o", "{tmp}/x"],
    ["interpolate", "{a}", "{b}", "--vertices", "0", "--steps", "1", "-o", "{tmp}/x"],
    ["mix", "{a}", "{b}", "--take", "a,b"],
])
def test_cli_bad_latent_vertex_is_one_line_exit_2(tiny_model, tmp_path: Path, args) -> None:
    model, a, b, _, _ = tiny_model
    argv = [x.format(a=a, b=b, tmp=tmp_path) for x in args] + ["-m", model]
    if argv[0] == "mix":
        argv += ["-o", tmp_path / "m.obj"]
    assert_user_error(argv)
    assert not (tmp_path / "m.obj").exists() and not (tmp_path / "x").exists()


def test_cli_encode_edit_decode_latent_file(tiny_model, tmp_path: Path) -> None:
    from vcm.formats.latent_file import read_latents
    from vcm.models.bundle import ModelBundle

    model, a, b, n_vertices, n_lv = tiny_model
    bundle = ModelBundle.load(model)
    codes = tmp_path / "codes.npz"
    code, out, err = run("encode", a, b, "-m", model, "-o", codes)
    assert code == 0, err
    lat = read_latents(codes)
    assert lat.latents.shape == (2, *bundle.latent_shape)
    assert lat.model_hash == bundle.decoder_hash and lat.global_row == bundle.has_global_row
    np.testing.assert_array_equal(lat.latent_vertices, bundle.latent_vertices)
    assert lat.frame_names is not None and len(lat.frame_names) == 2
    frames = np.concatenate([read_sequence(p).positions for p in (a, b)])
    np.testing.assert_allclose(lat.latents, bundle.encode(frames), atol=1e-6)
    code, out, err = run("info", codes)
    assert code == 0 and "vcm latent codes" in out, (out, err)

    # Edit with numpy (B's row 1 into A), decode: the same shape `vcm mix --take 1` gives.
    with np.load(codes) as d:
        arrays = {k: d[k] for k in d.files}
    arrays["latents"][0, 1] = arrays["latents"][1, 1]
    edited = tmp_path / "edited.npz"
    np.savez(edited, **arrays)
    decoded = tmp_path / "decoded.npz"
    code, out, err = run("decode", edited, "-m", model, "-o", decoded)
    assert code == 0, err
    mixed = tmp_path / "mixed.obj"
    assert run("mix", a, b, "--take", "1", "-m", model, "-o", mixed)[0] == 0
    np.testing.assert_allclose(read_sequence(decoded).positions[0],
                               read_sequence(mixed).positions[0], atol=1e-4)  # OBJ digits


def test_cli_decode_rejects_foreign_or_broken_latent_files(tiny_model, tmp_path: Path) -> None:
    model, a, b, _, _ = tiny_model
    codes = tmp_path / "codes.npz"
    assert run("encode", a, "-m", model, "-o", codes)[0] == 0
    with np.load(codes) as d:
        arrays = {k: d[k] for k in d.files}
    cases = {}
    cases["other-model"] = {**arrays, "model_hash": np.asarray("0" * 64)}
    cases["version"] = {**arrays, "version": np.asarray(2, np.int64)}
    cases["nan"] = {**arrays, "latents": np.full_like(arrays["latents"], np.nan)}
    cases["rows"] = {**arrays, "latents": arrays["latents"][:, :-1]}
    for name, content in cases.items():
        np.savez(tmp_path / f"{name}.npz", **content)
    (tmp_path / "truncated.npz").write_bytes(codes.read_bytes()[:200])
    expect = {"other-model": "another model", "version": "version 2", "nan": "NaN",
              "rows": "shape", "truncated": "cannot read"}
    for name, words in expect.items():
        out_dir = tmp_path / f"out-{name}"
        assert_user_error(["decode", tmp_path / f"{name}.npz", "-m", model, "-o", out_dir],
                          words, f"{name}.npz")
        assert not out_dir.exists()


@pytest.mark.slow  # runs vcm train
def test_cli_named_latent_vertices(tmp_path: Path) -> None:
    # A landmarks file names the latent vertices; `vcm latents` shows the names and
    # `mix` / `interpolate` accept them in place of row numbers.
    with np.load(DEMO) as z:
        positions, faces = z["positions"][::8].astype(np.float32), z["faces"]
    topo = Topology(positions.shape[1], "triangle", faces)
    ext = [int(v) for v in geodesic_extremities(positions[0], topo.edges(), 2)]
    landmarks = tmp_path / "landmarks.txt"
    landmarks.write_text(f"# cloth corners\n{ext[0]} centre\n{ext[1]} corner_a  # first\n"
                         f"{ext[2]}\n")
    seq_path = tmp_path / "seq.npz"
    write_sequence(MeshSequence.from_arrays(positions, topo), seq_path)
    model = tmp_path / "named.vcmm"
    code, out, err = run("train", seq_path, "-o", model, "--latent-vertices", f"@{landmarks}",
                         "--epochs", "1", "--config", _light_config(tmp_path))
    assert code == 0, err
    from vcm.models.bundle import ModelBundle

    bundle = ModelBundle.load(model)
    rows = {n: i for i, n in enumerate(bundle.latent_names) if n}
    assert set(rows) == {"centre", "corner_a"}
    assert int(bundle.latent_vertices[rows["corner_a"]]) == ext[1]
    code, out, err = run("latents", model, "--json")
    assert code == 0, err
    assert {r["name"] for r in json.loads(out)} >= {"centre", "corner_a"}

    a, b = tmp_path / "a.obj", tmp_path / "b.obj"
    for path, t in ((a, 0), (b, len(positions) - 1)):
        write_sequence(MeshSequence.from_arrays(positions[t:t + 1], topo), path)
    by_name, by_row = tmp_path / "by_name.obj", tmp_path / "by_row.obj"
    assert run("mix", a, b, "--take", "corner_a", "-m", model, "-o", by_name)[0] == 0
    assert run("mix", a, b, "--take", str(rows["corner_a"]), "-m", model, "-o", by_row)[0] == 0
    np.testing.assert_array_equal(read_sequence(by_name).positions,
                                  read_sequence(by_row).positions)
    code, out, err = run("mix", a, b, "--take", "elbow", "-m", model, "-o", tmp_path / "x.obj")
    assert code == 2 and "elbow" in err and "corner_a" in err, err
    assert not (tmp_path / "x.obj").exists()

    # Inline names, and names that cannot work, at training time.
    code, out, err = run("train", seq_path, "-o", tmp_path / "bad.vcmm", "--latent-vertices",
                         f"{ext[0]}=a,{ext[1]}=a", "--epochs", "1")
    assert code == 2 and "twice" in err and not (tmp_path / "bad.vcmm").exists(), err
    code, out, err = run("train", seq_path, "-o", tmp_path / "bad.vcmm", "--latent-vertices",
                         f"{ext[0]}=3d", "--epochs", "1")
    assert code == 2 and "not a usable name" in err, err


def _light_config(tmp_path: Path) -> Path:
    path = tmp_path / "light.json"
    path.write_text(json.dumps({"channels": [8, 16], "basis_size": 8, "max_neighbors": 9}))
    return path
