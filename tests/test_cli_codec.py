"""train -> compress -> decompress through the CLI on the bundled cloth cache, and the ways it
must refuse bad input (another mesh's model, truncated streams, wrong frames)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO, assert_user_error, run

from vcm.formats import MeshSequence, Topology, read_sequence, write_sequence

pytest.importorskip("torch")
# Every test here uses the module's trained model (30 epochs, and seconds more for --train).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A 24-frame slice of the cloth cache and a quickly trained model for it."""
    d = tmp_path_factory.mktemp("cli_codec")
    with np.load(DEMO) as z:
        np.savez(d / "cloth.npz", positions=z["positions"][::5][:24], faces=z["faces"])
    code, out, err = run("train", d / "cloth.npz", "-o", d / "m.vcmm", "--epochs", "30")
    assert code == 0, err
    return d


def _frames(path: Path) -> np.ndarray:
    return read_sequence([path]).positions


def test_autoencoder_only_roundtrip(work: Path) -> None:
    code, out, err = run("compress", work / "cloth.npz", "-m", work / "m.vcmm", "-o", work / "a.vcm")
    assert code == 0, err
    assert "bits/vertex/frame" in out
    code, _, err = run("decompress", work / "a.vcm", "-m", work / "m.vcmm", "-o", work / "a.npz")
    assert code == 0, err
    src, dec = _frames(work / "cloth.npz"), _frames(work / "a.npz")
    assert dec.shape == src.shape
    with np.load(work / "a.npz") as z, np.load(work / "cloth.npz") as s:
        np.testing.assert_array_equal(z["cells"], s["faces"])  # registered: same faces
    # A model trained for seconds is coarse, but must be far better than the frames' spread.
    err_mean = np.linalg.norm(dec - src, axis=-1).mean()
    spread = np.linalg.norm(src - src.mean(axis=0), axis=-1).mean()
    assert err_mean < 0.6 * spread


def test_max_error_bound_holds_on_every_coordinate(work: Path) -> None:
    e = 0.003
    code, _, err = run("compress", work / "cloth.npz", "-m", work / "m.vcmm", "-o", work / "b.vcm",
                       "--max-error", e)
    assert code == 0, err
    code, _, err = run("decompress", work / "b.vcm", "-m", work / "m.vcmm", "-o", work / "frames")
    assert code == 0, err
    dec = _frames(work / "frames")
    assert np.abs(dec - _frames(work / "cloth.npz")).max() <= e
    # A frame range decodes exactly the same frames.
    code, _, err = run("decompress", work / "b.vcm", "-m", work / "m.vcmm", "-o", work / "part.npz",
                       "--frames", "5:9")
    assert code == 0, err
    np.testing.assert_array_equal(_frames(work / "part.npz"), dec[5:9])
    code, out, _ = run("info", work / "b.vcm", "--json")
    assert code == 0 and '"max_error": 0.003' in out


def test_self_contained_stream(work: Path) -> None:
    code, _, err = run("compress", work / "cloth.npz", "--train", "--time-budget", "5", "-o",
                       work / "self.vcm", "--max-error", "0.01")
    assert code == 0, err
    code, _, err = run("decompress", work / "self.vcm", "-o", work / "self.npz")
    assert code == 0, err
    assert np.abs(_frames(work / "self.npz") - _frames(work / "cloth.npz")).max() <= 0.01


def test_model_of_another_mesh_is_refused(work: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.npz"
    v = np.random.default_rng(0).normal(size=(3, 5, 3)).astype(np.float32)
    np.savez(other, positions=v, faces=np.array([[0, 1, 2], [2, 3, 4]], np.int32))
    assert_user_error(["compress", other, "-m", work / "m.vcmm", "-o", tmp_path / "x.vcm"],
                      "another mesh", "other.npz")
    assert not (tmp_path / "x.vcm").exists()


def test_stream_with_another_model_is_refused(work: Path, tmp_path: Path) -> None:
    assert run("compress", work / "cloth.npz", "-m", work / "m.vcmm", "-o", tmp_path / "a.vcm")[0] == 0
    # Another split of the frames: a model of the same mesh that differs (training is
    # deterministic where `vcm train` ships the piecewise-rigid model, whatever the seed).
    code, _, err = run("train", work / "cloth.npz", "-o", tmp_path / "m2.vcmm", "--epochs", "1",
                       "--seed", "3", "--val-fraction", "0.4")
    assert code == 0, err
    assert_user_error(["decompress", tmp_path / "a.vcm", "-m", tmp_path / "m2.vcmm", "-o",
                       tmp_path / "out"], "different model")
    assert not (tmp_path / "out").exists()


def test_truncated_and_flipped_streams(work: Path, tmp_path: Path) -> None:
    code, _, err = run("compress", work / "cloth.npz", "-m", work / "m.vcmm", "-o",
                       tmp_path / "a.vcm", "--max-error", "0.01")
    assert code == 0, err
    data = (tmp_path / "a.vcm").read_bytes()
    for cut in (10, len(data) // 3, len(data) - 5):
        (tmp_path / "t.vcm").write_bytes(data[:cut])
        assert_user_error(["decompress", tmp_path / "t.vcm", "-m", work / "m.vcmm", "-o",
                           tmp_path / "out.npz"], "t.vcm")
        assert not (tmp_path / "out.npz").exists()
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x10
    (tmp_path / "f.vcm").write_bytes(bytes(flipped))
    assert_user_error(["decompress", tmp_path / "f.vcm", "-m", work / "m.vcmm", "-o",
                       tmp_path / "out.npz"], "f.vcm")


def test_damaged_model_is_refused(work: Path, tmp_path: Path) -> None:
    data = bytearray((work / "m.vcmm").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "bad.vcmm").write_bytes(bytes(data))
    assert_user_error(["compress", work / "cloth.npz", "-m", tmp_path / "bad.vcmm", "-o",
                       tmp_path / "x.vcm"], "bad.vcmm")


def test_frames_with_another_vertex_count(work: Path, tmp_path: Path) -> None:
    seq = read_sequence([work / "cloth.npz"])
    frames = tmp_path / "frames"
    write_sequence(MeshSequence.from_arrays(seq.read(0, 3), seq.topology), frames)
    bad = MeshSequence.from_arrays(np.zeros((1, 3, 3), np.float32),
                                   Topology(3, "triangle", np.array([[0, 1, 2]])))
    write_sequence(bad, tmp_path / "bad")
    (tmp_path / "bad" / "frame_00001.obj").rename(frames / "frame_00004.obj")
    assert_user_error(["compress", frames, "-m", work / "m.vcmm", "-o", tmp_path / "x.vcm"],
                      "frame_00004.obj")
    assert not (tmp_path / "x.vcm").exists()


def test_mean_error_preview_weighs_the_trained_model(work: Path, tmp_path: Path) -> None:
    # The autoencoder is a candidate, its decoder counted; whichever wins, the stream decodes
    # on its own within the target.
    out = tmp_path / "p.vcm"
    code, stdout, err = run("compress", work / "cloth.npz", "-m", work / "m.vcmm", "-o", out,
                            "--mean-error", "2%")
    assert code == 0, err
    assert "ae latents" in stdout and "ae + residual" in stdout
    assert sum(line.startswith("*") for line in stdout.splitlines()) == 1
    code, _, err = run("decompress", out, "-o", tmp_path / "p.npz")
    assert code == 0, err
    src = _frames(work / "cloth.npz").astype(np.float64)
    diag = np.linalg.norm(src.max(axis=(0, 1)) - src.min(axis=(0, 1)))
    assert np.linalg.norm(_frames(tmp_path / "p.npz") - src, axis=-1).mean() <= 0.02 * diag
