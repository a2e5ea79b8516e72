"""The piecewise-rigid model kind (issue 18.3, docs/format-bundle.md §4): region maps as latent
values of their own plus a PCA of what they leave, in a container of format version 2, decoded
in numpy with the same bits everywhere; chosen by ``train`` where it extrapolates better."""

from __future__ import annotations

import hashlib
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from helpers import grid_positions, grid_topology, run

from vcm.errors import StreamError
from vcm.models.container import FLAG_PACKED, pack_sections, unpack_sections
from vcm.models.loader import load_model
from vcm.models.normalisation import matrix_from_rotvec
from vcm.models.pca_bundle import PCABundle
from vcm.models.piecewise_rigid import blend_decay, choose_start, region_weights
from vcm.models.prigid_bundle import (
    KIND,
    PACKED_FORMAT_VERSION,
    PiecewiseRigidBundle,
    matrix_from_mrp,
    mrp_from_matrix,
)

DATA = Path(__file__).parent / "data"
NX, NY = 24, 5


def _parts(n_frames: int, seed: int = 0, parts: int = 3, sources: np.ndarray | None = None
           ) -> tuple[np.ndarray, object, np.ndarray]:
    """A strip cut in ``parts`` pieces (the hop regions of ``parts`` sources along its middle,
    or of ``sources``), each turned and shifted on its own at random every frame: new frames
    are new poses."""
    base = grid_positions(NX, NY, spacing=1 / NX).astype(np.float64)
    base[:, 2] = 0.1 * np.sin(7 * base[:, 0]) * np.cos(9 * base[:, 1])  # not flat: 12 values a part
    topo = grid_topology(NX, NY)
    if sources is None:
        sources = np.array([NY // 2 * NX + int((i + 0.5) * NX / parts) for i in range(parts)])
    parts = len(sources)
    piece = region_weights(topo.n_vertices, topo.edges(), sources, 1e-3)[0]
    rng = np.random.default_rng(seed)
    frames = np.empty((n_frames, *base.shape))
    for t in range(n_frames):
        for r in range(parts):
            sel = piece == r
            c = base[sel].mean(0)
            rot = matrix_from_rotvec(rng.normal(scale=0.5, size=(1, 3)))[0]
            frames[t, sel] = (base[sel] - c) @ rot.T + c + rng.normal(scale=0.05, size=3)
    return frames.astype(np.float32), topo, sources


def _err(b, x) -> float:
    return float(np.linalg.norm(b.decode(b.encode(x)).astype(np.float64) - x, axis=-1).mean())


@pytest.fixture(scope="module")
def fitted():
    x, topo, src = _parts(40)
    decay = blend_decay(topo.n_vertices, topo.edges(), src, 0.01)
    return PiecewiseRigidBundle.fit(x[:30], topo, src, decay, 4), x, topo, src


def test_modified_rodrigues_parameters_round_trip():
    rng = np.random.default_rng(1)
    rot = matrix_from_rotvec(rng.normal(scale=1.5, size=(200, 3)))
    sigma = mrp_from_matrix(rot)
    assert np.abs(sigma).max() <= 1 + 1e-12
    back = matrix_from_mrp(sigma)
    assert np.abs(back - rot).max() < 1e-12
    assert np.allclose(back @ np.swapaxes(back, 1, 2), np.eye(3), atol=1e-12)


def test_blend_weights_match_the_reference_blend():
    from vcm.models.prigid_bundle import blend_weights

    topo = grid_topology(NX, NY)
    src = np.array([10, 40, 70])
    owner, w = blend_weights(topo, src, blend_decay(topo.n_vertices, topo.edges(), src, 0.5))
    own_ref, w_ref = region_weights(topo.n_vertices, topo.edges(), src, 0.5)
    assert np.array_equal(owner, own_ref)
    assert np.allclose(w, w_ref, rtol=1e-9) and np.allclose(w.sum(0), 1)


def test_region_motion_is_reproduced_and_extrapolated(fitted):
    b, x, topo, _ = fitted
    pca = PCABundle.fit(x[:30], topo, b.code_size)
    diag = float(np.linalg.norm(x.reshape(-1, 3).max(0) - x.reshape(-1, 3).min(0)))
    assert b.latent_shape == (1, 6 * 3 + 4)
    assert _err(b, x[30:]) < 0.002 * diag  # unseen frames: rigid parts, their maps
    assert _err(b, x[30:]) < 0.2 * _err(pca, x[30:])  # PCA of the same size cannot turn them


def test_bytes_round_trip_and_same_bits_in_any_chunking(fitted):
    b, x, _, _ = fitted
    data = b.to_bytes()
    assert data[4:6] == struct.pack("<H", 2)  # container format version 2
    c = load_model(data)
    assert isinstance(c, PiecewiseRigidBundle) and c.decoder_hash == b.decoder_hash
    z = b.encode(x)
    full = c.decode(z)
    assert np.array_equal(full, b.decode(z))
    parts = np.concatenate([c.decode(z[i:i + 3]) for i in range(0, len(z), 3)])
    assert np.array_equal(parts, full)  # a frame's bits do not depend on its neighbours
    assert c.info()["kind"] == KIND and c.info()["regions"] == 3


def test_compact_keeps_the_components_that_fit(fitted):
    b, _, _, _ = fitted
    assert b.compact(8) is b
    small = b.compact(8, max_decoder_bytes=len(b.leading(1).to_bytes()))
    assert small.k == 1 and small.metadata["linear_components_kept"] == 1
    assert small.latent_shape == (1, 19)
    assert load_model(small.to_bytes()).k == 1
    assert b.compact(8, components=2).k == 2


def test_pinned_bundles_still_load():
    """A version-1 PCA bundle and a version-2 piecewise-rigid bundle written on 2026-12-25:
    their bytes, model hashes and decoded frames must not change."""
    pca = load_model(DATA / "v1-strip-pca3.vcmm")
    assert isinstance(pca, PCABundle) and pca.k == 3
    pr = load_model(DATA / "v2-strip-prigid.vcmm")
    assert isinstance(pr, PiecewiseRigidBundle) and pr.latent_shape == (1, 22)
    want = json.loads((DATA / "v2-strip-prigid.json").read_text())
    assert pr.decoder_hash == want["model_hash"] and pca.decoder_hash == want["pca_hash"]
    z = np.asarray(want["latents"], np.float32)[:, None, :]
    assert hashlib.sha256(pr.decode(z).tobytes()).hexdigest() == want["decoded_sha256"]


def _sections(b: PiecewiseRigidBundle) -> dict[str, bytes]:
    return unpack_sections(b.to_bytes(), required=("meta",))[2]


def _refused(sections: dict[str, bytes], needle: str, version: int = 2) -> None:
    try:  # the container flag that goes with the layout meta names (a packed one: bit 3)
        packed = json.loads(sections["meta"]).get("format_version") == PACKED_FORMAT_VERSION
    except (KeyError, ValueError, AttributeError):
        packed = False
    with pytest.raises(StreamError, match=needle):
        load_model(pack_sections(sections, FLAG_PACKED if packed else 0, version=version))


def test_the_container_flag_and_the_layout_must_agree(fitted):
    """A packed layout (format_version 3) in a container without flag bit 3, and the zlib
    layout with it, are refused in one line: a reader trusts neither alone."""
    b, _, _, _ = fitted
    version, flags, sections = unpack_sections(b.to_bytes(), required=("meta",))
    assert flags & FLAG_PACKED and json.loads(sections["meta"])["format_version"] == PACKED_FORMAT_VERSION
    with pytest.raises(StreamError, match="disagree with format_version 3"):
        load_model(pack_sections(sections, flags & ~FLAG_PACKED, version=version))
    old = load_model(DATA / "v2-strip-prigid.vcmm")  # the zlib layout of §4
    _, old_flags, old_sections = unpack_sections(old.to_bytes(), required=("meta",))
    assert not old_flags & FLAG_PACKED
    with pytest.raises(StreamError, match="disagree with format_version 2"):
        load_model(pack_sections(old_sections, old_flags | FLAG_PACKED, version=version))


def test_hostile_bundles_are_refused_before_allocating(fitted):
    b, _, _, _ = fitted
    good = _sections(b)
    reg = bytearray(good["regions"])
    struct.pack_into("<I", reg, 0, 10**6)  # a region count the section cannot hold
    _refused({**good, "regions": bytes(reg)}, "region count")
    reg = bytearray(good["regions"])
    struct.pack_into("<I", reg, 4, 6 * 3 + 10**6)  # components past the cap
    _refused({**good, "regions": bytes(reg)}, "code size")
    reg = bytearray(good["regions"])
    struct.pack_into("<I", reg, 16, 10**7)  # a source vertex past the mesh
    _refused({**good, "regions": bytes(reg)}, "sources")
    basis = bytearray(good["basis"])
    struct.pack_into("<I", basis, 4, 3 * 10**8)  # a basis width the mesh does not have
    _refused({**good, "basis": bytes(basis)}, "basis header")
    # An LZMA2 bomb: a template claimed for 2^28 vertices from a few hundred bytes.
    meta = json.loads(good["meta"])
    assert meta["format_version"] == 3  # what fit writes: the packed layout (§5)
    meta["topology"]["n_vertices"] = 1 << 28
    _refused({**good, "meta": json.dumps(meta).encode()}, "too short")
    _refused({**good, "template": struct.pack("<d", 0.01) + b"\0" * 100}, "corrupt|inflate")
    _refused({**good, "template": struct.pack("<d", -1.0) + good["template"][8:]}, "template step")
    _refused({**good, "mean": good["mean"][:12] + good["mean"][12:-3]}, "mean")
    _refused({**good, "basis": good["basis"][:8 + 4 * b.k] + b"\7" + good["basis"][9 + 4 * b.k:]}, "layout")
    _refused({**good, "cells": good["cells"][:-5]}, "cells")
    _refused({k: v for k, v in good.items() if k != "regions"}, "lacks section")
    meta = json.loads(good["meta"])
    meta["format_version"] = 4
    _refused({**good, "meta": json.dumps(meta).encode()}, "format_version")
    # The zlib layout (format_version 2, the pinned bundle's) keeps its own checks.
    old = unpack_sections((DATA / "v2-strip-prigid.vcmm").read_bytes(), required=("meta",))[2]
    meta = json.loads(old["meta"])
    meta["topology"]["n_vertices"] = 1 << 28
    _refused({**old, "meta": json.dumps(meta).encode()}, "too short")
    _refused({**old, "template": zlib.compress(b"\0" * 100)}, "inflate")
    _refused(good, "container of format version 1", version=1)  # a v1 reader would misread it
    with pytest.raises(StreamError, match="newer than this vcm"):
        data = bytearray(b.to_bytes())
        struct.pack_into("<H", data, 4, 3)
        load_model(bytes(data))


def test_choice_takes_the_regions_where_parts_move_and_the_pca_where_motion_is_linear():
    x, topo, src = _parts(60)
    n = 54
    tr, va = np.arange(n - 6), np.arange(n - 6, n)
    art = choose_start(x[:n], topo, src, tr, va, 24)
    assert art.chosen == "piecewise-rigid" and art.log_ratio < -0.5
    # Linear motion: a fixed displacement pattern times a slowly varying amplitude.
    base = grid_positions(NX, NY, spacing=1 / NX).astype(np.float64)
    rng = np.random.default_rng(3)
    modes = rng.normal(scale=0.02, size=(3, *base.shape))
    t = np.arange(60)[:, None]
    amp = np.concatenate([np.sin(t / 7), np.cos(t / 9), np.sin(t / 13)], 1)
    lin = (base[None] + np.einsum("tk,kvi->tvi", amp, modes)).astype(np.float32)
    flat = choose_start(lin[:n], topo, src, tr, va, 24)
    assert flat.chosen == "linear"


def test_choice_refuses_a_lower_mean_bought_with_a_higher_max(monkeypatch):
    """The same articulated strip, but every candidate's reconstruction puts one vertex far
    off: the mean barely moves (1 of 120 vertices), the max grows past the linear start's, so
    with ``max_rule`` the linear start is kept; without the spike the same data picks the
    piecewise model. Without the rule the max is still recorded."""
    import vcm.models.piecewise_rigid as pr

    x, topo, src = _parts(60)
    n = 54
    tr, va = np.arange(n - 6), np.arange(n - 6, n)
    clean = choose_start(x[:n], topo, src, tr, va, 24, max_rule=True)
    assert clean.chosen == "piecewise-rigid" and clean.max_log_ratio <= 0
    fit = pr._fit_bundle

    class Spiky:
        def __init__(self, model):
            self.model = model

        def encode(self, a):
            return self.model.encode(a)

        def decode(self, c):
            rec = np.array(self.model.decode(c), np.float64)
            rec[:, 7] += 0.5  # half the strip's length off, on one vertex
            return rec

    monkeypatch.setattr(pr, "_fit_bundle", lambda *a, **k: Spiky(fit(*a, **k)))
    spiky = choose_start(x[:n], topo, src, tr, va, 24, max_rule=True)
    assert spiky.log_ratio < np.log(1 - pr.MARGIN)  # the blocks' mean ratio still passes the margin
    assert spiky.max_log_ratio > 0 and spiky.chosen == "linear"
    plain = choose_start(x[:n], topo, src, tr, va, 24)
    assert plain.max_log_ratio > 0 and len(plain.block_max["linear"]) == len(plain.block_errors["linear"])
    rec = spiky.to_dict()
    assert rec["block_max"]["linear"] and rec["max_log_ratio"] > 0


def test_train_ships_the_piecewise_model_where_validation_prefers_it():
    pytest.importorskip("torch")
    from vcm.models.config import ModelConfig
    from vcm.models.training import build_model_hierarchy, train

    cfg = ModelConfig(channels=[8, 16], latent_channels=6, target_latent_vertices=4)
    topo = grid_topology(NX, NY)
    # The parts are the regions of the latent vertices the trainer will pick.
    hier = build_model_hierarchy(topo, cfg, grid_positions(NX, NY, spacing=1 / NX))
    x, topo, _ = _parts(60, sources=np.asarray(hier.latent_vertices))
    b = train(x[:50], topo, cfg, epochs=1, progress=False)
    assert isinstance(b, PiecewiseRigidBundle)
    rec = b.metadata["training"]
    assert rec["start"]["chosen"] == "piecewise-rigid" and rec["val_error"] > 0
    linear = train(x[:50], topo, cfg, epochs=0, progress=False, start="linear")
    assert not isinstance(linear, PiecewiseRigidBundle)
    assert _err(b, x[50:]) < 0.5 * _err(linear, x[50:])


@pytest.mark.slow
def test_end_to_end_cli_with_a_piecewise_rigid_bundle(tmp_path):
    from vcm.models.config import ModelConfig
    from vcm.models.training import build_model_hierarchy

    arch = {"channels": [8, 16], "latent_channels": 6, "target_latent_vertices": 4}
    (tmp_path / "arch.json").write_text(json.dumps(arch))
    topo = grid_topology(NX, NY)
    hier = build_model_hierarchy(topo, ModelConfig(**arch), grid_positions(NX, NY, spacing=1 / NX))
    x, topo, _ = _parts(60, sources=np.asarray(hier.latent_vertices))
    frames = tmp_path / "seq.npz"
    np.savez(frames, positions=x, faces=topo.cells)
    model = tmp_path / "m.vcmm"
    code, out, err = run("train", frames, "-o", model, "--epochs", "1", "--config", tmp_path / "arch.json")
    assert code == 0, err
    assert isinstance(load_model(model), PiecewiseRigidBundle)
    code, out, err = run("info", model)
    assert code == 0 and "piecewise-rigid" in out, out + err
    stream = tmp_path / "s.vcm"
    code, _, err = run("compress", frames, "-m", model, "-o", stream, "--lossy")
    assert code == 0, err
    back = tmp_path / "back.npz"
    code, _, err = run("decompress", stream, "-m", model, "-o", back)
    assert code == 0, err
    got = np.load(back)["positions"]
    assert np.linalg.norm(got - x, axis=-1).mean() < 0.01
    code, _, err = run("compress", frames, "-m", model, "-o", tmp_path / "b.vcm", "--max-error", "0.1%")
    assert code == 0, err
    code, _, err = run("decompress", tmp_path / "b.vcm", "-m", model, "-o", tmp_path / "b.npz")
    assert code == 0, err
    diag = float(np.linalg.norm(x.reshape(-1, 3).max(0) - x.reshape(-1, 3).min(0)))
    assert np.abs(np.load(tmp_path / "b.npz")["positions"] - x).max() <= 0.001 * diag * 1.0001
    code, _, err = run("compress", frames, "-m", model, "-o", tmp_path / "p.vcm", "--mean-error", "0.5%")
    assert code == 0, err
    codes = tmp_path / "codes.npz"
    code, _, err = run("encode", frames, "-m", model, "-o", codes)
    assert code == 0, err
    code, _, err = run("decode", codes, "-m", model, "-o", tmp_path / "dec.npz")
    assert code == 0, err
    code, _, err = run("latents", model)  # no per-vertex rows: one line, exit 2
    assert code == 2 and "no latent vertices" in err and len(err.strip().splitlines()) == 1, err
    b = load_model(model)
    assert np.array_equal(np.load(tmp_path / "dec.npz")["positions"],
                          b.decode(np.load(codes)["latents"].reshape(len(x), 1, -1)))
    arch = tmp_path / "archive"
    code, _, err = run("archive", frames, "-o", arch, "-m", model)
    assert code == 0, err
    (entry,) = json.loads((arch / "manifest.json").read_text())["entries"]
    assert entry["verified"] and entry["model"] == str(model)  # -m: the archive uses the bundle given
    code, _, err = run("decompress", arch / entry["stream"], "-m", model, "-o", tmp_path / "a.npz")
    assert code == 0, err
    assert np.abs(np.load(tmp_path / "a.npz")["positions"] - x).max() < 0.01 * diag


def test_streams_with_the_model_are_the_same_bytes_at_any_thread_count(fitted, tmp_path):
    """Error-bounded streams re-decode the model's frames on the reader's side: the bytes and
    the decoded frames must not depend on the coding threads (nor on the BLAS underneath)."""
    from vcm import api

    b, x, topo, _ = fitted
    model = tmp_path / "m.vcmm"
    b.save(model)
    outs = []
    for threads in (1, 2):
        out = tmp_path / f"t{threads}.vcm"
        api.compress(x, out, topo, max_error="0.1%", model=model, threads=threads)
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    got = [api.decompress(tmp_path / "t1.vcm", model=model, threads=t)[0] for t in (1, 2)]
    assert np.array_equal(got[0], got[1])
    diag = float(np.linalg.norm(x.reshape(-1, 3).max(0) - x.reshape(-1, 3).min(0)))
    assert np.abs(got[0] - x).max() <= 0.001 * diag * 1.0001


def test_fit_on_motion_of_lower_rank_than_the_components_asked():
    # Rows of near-zero singular value are dropped by the basis fit: the component count must
    # follow (a still or low-rank sequence once raised IndexError in vcm train / vcm archive).
    x, topo, src = _parts(12)
    still = np.repeat(x[:1], 10, axis=0)
    decay = blend_decay(topo.n_vertices, topo.edges(), src, 0.01)
    b = PiecewiseRigidBundle.fit(still, topo, src, decay, 8)
    assert b.latent_shape[1] < 6 * 3 + 8
    diag = float(np.linalg.norm(x[0].max(0) - x[0].min(0)))
    assert _err(b, still) < 1e-4 * diag


def test_the_encoders_refinement_lowers_the_error_of_blended_maps(monkeypatch):
    """With wide blends the Kabsch map of each region's own vertices is not the code that
    decodes best: the encoder's reweighted Gauss-Newton step must lower the mean distance on
    unseen frames, never raise a frame's, and leave the bundle (what decodes) unchanged."""
    import vcm.models.prigid_bundle as pb

    x, topo, src = _parts(50)
    decay = blend_decay(topo.n_vertices, topo.edges(), src, 0.25)
    b = PiecewiseRigidBundle.fit(x[:40], topo, src, decay, 6)

    def per_frame(steps: int) -> np.ndarray:
        monkeypatch.setattr(pb, "REFINE_STEPS", steps)
        z = b.encode(x[40:])
        return np.linalg.norm(b.decode(z).astype(np.float64) - x[40:], axis=-1).mean(1)

    kabsch, refined = per_frame(0), per_frame(1)
    assert np.all(refined <= kabsch * (1 + 1e-4))
    assert refined.mean() < 0.9 * kabsch.mean()
    assert np.array_equal(per_frame(1), refined)  # deterministic


def test_compact_rounds_coarser_where_that_keeps_more_of_the_energy():
    """Under a budget that cuts components, a coarser rounding of the basis rows keeps more of
    them; compact weighs the energy dropped against the rounding added, and here it must keep
    more components at a lower error than the plain cut. A bundle read back without its
    coefficients' RMS cuts as before."""
    x, topo, src = _parts(40, seed=2)
    decay = blend_decay(topo.n_vertices, topo.edges(), src, 0.25)
    b = PiecewiseRigidBundle.fit(x, topo, src, decay, 30)
    budget = len(b.leading(b.k // 3).to_bytes())
    plain, small = b._fit_leading(budget), b.compact(8, max_decoder_bytes=budget)
    assert len(small.to_bytes()) <= budget and small.k > plain.k
    assert _err(small, x) < 0.8 * _err(plain, x)  # measured: 16 components vs 10, 0.47x the error
    back = load_model(b.to_bytes())
    assert back.compact(8, max_decoder_bytes=budget).k == plain.k
    again = load_model(small.to_bytes())
    assert again.decoder_hash == small.decoder_hash and np.array_equal(again.decode(small.encode(x)),
                                                                       small.decode(small.encode(x)))
