"""The PCA model kind (.vcmm kind "pca"): round trips, reproducible decoding, hostile files,
and its use by `vcm compress` (-m, --model-kind pca, auto)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from helpers import assert_user_error, grid_faces, run, wave_sequence

from vcm.errors import StreamError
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
