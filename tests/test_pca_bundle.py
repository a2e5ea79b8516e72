"""The PCA model kind (.vcmm kind "pca"): round trips, reproducible decoding, hostile files,
and its use by `vcm compress` (-m, --model-kind pca, auto)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from helpers import assert_user_error, grid_faces, run, wave_sequence

from vcm.errors import StreamError, TopologyMismatchError
from vcm.formats import CellKind, MeshSequence, Topology, write_sequence
from vcm.models.bundle import pack_sections, unpack_sections
from vcm.models.pca_bundle import PCABundle, load_model


@pytest.fixture(scope="module")
def seq() -> np.ndarray:
    return wave_sequence(48)


@pytest.fixture(scope="module")
def topo() -> Topology:
    return Topology(24 * 16, CellKind.TRIANGLE, grid_faces())


def test_round_trip_and_reconstruction(seq, topo, tmp_path):
    pca = PCABundle.fit(seq, topo, 12)
    pca.save(tmp_path / "p.vcmm")
    back = load_model(tmp_path / "p.vcmm")
    assert isinstance(back, PCABundle) and back.k == 12 and back.decoder_hash == pca.decoder_hash
    rec = back.decode(back.encode(seq))
    # 12 of 47 components of a smooth wave: small error, and the 12-bit basis costs little.
    exact = np.linalg.svd(seq.reshape(len(seq), -1) - seq.reshape(len(seq), -1).mean(0), compute_uv=False)
    assert np.abs(rec - seq).max() < 0.01
    assert exact[0] > exact[12] * 10


def test_frames_and_latents_of_another_shape_are_refused(seq, topo):
    pca = PCABundle.fit(seq, topo, 8)
    with pytest.raises(TopologyMismatchError, match="384 vertices"):
        pca.encode(seq[:, :300])  # 0.6.0's blocked encode returned latents for these
    with pytest.raises(TopologyMismatchError):
        pca.encode(seq.reshape(len(seq), -1))
    with pytest.raises(ValueError, match="latent shape"):
        pca.decode(np.zeros((3, 1, 7), np.float32))


def test_decoding_is_the_same_bits_in_any_batch(seq, topo):
    pca = PCABundle.fit(seq, topo, 8)
    z = pca.encode(seq)
    whole = pca.decode(z)
    parts = np.concatenate([pca.decode(z[i : i + 5]) for i in range(0, len(z), 5)])
    assert whole.tobytes() == parts.tobytes()


def test_hostile_pca_bundles_are_refused(seq, topo):
    data = PCABundle.fit(seq, topo, 8).to_bytes()
    _, flags, sections = unpack_sections(data, required=("meta",))
    basis = bytearray(sections["basis"])
    struct.pack_into("<I", basis, 0, 1 << 30)  # K far beyond the cap and the bytes
    for bad in ({**sections, "basis": bytes(basis)},
                {**sections, "mean": sections["mean"][:-12]},
                {k: v for k, v in sections.items() if k != "basis"}):
        with pytest.raises(StreamError):
            load_model(pack_sections(bad, flags))
    meta = json.loads(sections["meta"])
    meta["topology"]["hash"] = "0" * 64
    with pytest.raises(StreamError, match="hash"):
        load_model(pack_sections({**sections, "meta": json.dumps(meta).encode()}, flags))


def test_compress_with_pca_models(seq, topo, tmp_path):
    cache = tmp_path / "c.npz"
    write_sequence(MeshSequence.from_arrays(seq, topo), cache)
    code, out, err = run("train", cache, "--pca", "8", "-o", tmp_path / "p.vcmm")
    assert code == 0, err
    code, out, err = run("compress", cache, "-m", tmp_path / "p.vcmm", "-o", tmp_path / "m.vcm")
    assert code == 0 and "pca (given)" in out, err
    assert_user_error(["decompress", tmp_path / "m.vcm", "-o", tmp_path / "x.npz"], "-m")
    code, _, err = run("decompress", tmp_path / "m.vcm", "-m", tmp_path / "p.vcmm", "-o", tmp_path / "a.npz")
    assert code == 0, err
    code, out, err = run("compress", cache, "--model-kind", "pca", "-o", tmp_path / "e.vcm")
    assert code == 0 and "pca K=" in out and "estimated totals" in out, err
    code, _, err = run("decompress", tmp_path / "e.vcm", "-o", tmp_path / "b.npz")  # embedded
    assert code == 0, err
    code, out, err = run("compress", cache, "-o", tmp_path / "n.vcm")  # auto, 48 frames: none
    assert code == 0 and "model: none" in out and "500 frames" in out, err
    from vcm.pipeline import default_max_error

    bound = default_max_error(seq.min(axis=(0, 1)), seq.max(axis=(0, 1)))
    for name in ("a.npz", "b.npz"):
        back = np.load(tmp_path / name)["positions"]
        assert np.abs(back.astype(np.float64) - seq).max() <= bound


def _decode_one_pass(pca: PCABundle, latents: np.ndarray) -> np.ndarray:
    """The decoder as it was before it ran over vertex blocks (pinned: streams carry a CRC of
    its output): the full float64 basis, mean + sum_k z_k basis_k, then one float32 cast."""
    basis = pca._q.astype(np.float64) * pca._scales[:, None].astype(np.float64)
    z = np.asarray(latents, np.float64).reshape(len(latents), pca.k)
    acc = np.broadcast_to(pca.mean.astype(np.float64), (len(z), pca.mean.size)).copy()
    for j in range(pca.k):
        acc += z[:, j : j + 1] * basis[j]
    return acc.astype(np.float32).reshape(len(z), pca.n_vertices, 3)


@pytest.mark.parametrize("block", [1 << 19, 1000])
def test_blocked_decoding_is_the_one_pass_decoding_bit_for_bit(seq, topo, block, monkeypatch):
    from pathlib import Path

    from vcm.models import pca_bundle

    monkeypatch.setattr(pca_bundle, "_BLOCK_VALUES", block)  # 1000: many blocks, a partial last one
    stored = load_model(Path(__file__).parent / "data" / "v1-strip-pca3.vcmm")
    rng = np.random.default_rng(7)
    for pca in (stored, PCABundle.fit(seq, topo, 12)):
        for t in (1, 5, 48):
            z = (rng.standard_normal((t, 1, pca.k)) * rng.choice([1e-3, 1.0, 50.0], pca.k)).astype(np.float32)
            assert pca.decode(z).tobytes() == _decode_one_pass(pca, z).tobytes()
        z = pca.encode(seq[:, : pca.n_vertices] if pca is not stored else _decode_one_pass(pca, z))
        assert pca.decode(z).tobytes() == _decode_one_pass(pca, z).tobytes()


def test_gram_fit_is_the_svd_subspace_and_encode_the_least_squares(seq, topo, monkeypatch):
    from vcm.models import pca_bundle

    x = seq.reshape(len(seq), -1).astype(np.float64)
    _, s, vt = np.linalg.svd(x - x.mean(0), full_matrices=False)
    for block in (1 << 19, 500):
        monkeypatch.setattr(pca_bundle, "_BLOCK_VALUES", block)
        pca = PCABundle.fit(seq, topo, 4)  # the wave's first 4 singular values are well apart
        b = pca.basis
        rows = b / np.linalg.norm(b, axis=1, keepdims=True)
        # Each row is the SVD's direction (up to sign) within the 12-bit rounding.
        cos = np.abs((rows * vt[:4]).sum(axis=1))
        assert np.all(s[:4] > s[1:5] * 2) and np.all(cos > 1 - 1e-5), cos
        # Largest weight positive: a refit gives the same bytes.
        assert PCABundle.fit(seq, topo, 4).to_bytes() == pca.to_bytes()
        z = pca.encode(seq)[:, 0].astype(np.float64)
        ref = (x - pca.mean.astype(np.float64)) @ np.linalg.pinv(b)
        assert np.abs(z - ref).max() <= 1e-5 * np.abs(ref).max()


def test_still_and_low_rank_frames_fit_and_round_trip(topo):
    rng = np.random.default_rng(1)
    base = rng.standard_normal((1, topo.n_vertices, 3)).astype(np.float32)
    still = np.repeat(base, 6, axis=0)
    pca = PCABundle.fit(still, topo, 4)
    z = pca.encode(still)
    assert pca.k == 4 and np.all(np.isfinite(z))
    assert np.abs(pca.decode(z) - still).max() < 1e-5
    # Rank 2 motion asked for 5 components: the extra rows are numerical noise or zero, the
    # reconstruction still exact to float32.
    w = rng.standard_normal((2, topo.n_vertices, 3)).astype(np.float32)
    c = rng.standard_normal((10, 2)).astype(np.float32)
    low = base + np.einsum("tk,kvc->tvc", c, w)
    pca = PCABundle.fit(low, topo, 5)
    assert np.abs(pca.decode(pca.encode(low)) - low).max() < 1e-3 * np.abs(low).max()
