"""The preview mode (``vcm compress --mean-error``): the chosen stream meets the target as
decoded, its size is the file's, a model wins only where it pays for itself, a target finer
than the coder resolves is explained, and ``vcm compress`` no longer writes over a file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import assert_user_error, grid_triangles, run, wave_sequence

from vcm.errors import InputError
from vcm.formats import MeshSequence, Topology, read_sequence
from vcm.pipeline import compress_to_mean_error, fit_pca, open_decoded


def _low_rank(n_frames: int = 200, nx: int = 8, ny: int = 6, rank: int = 3, seed: int = 0) -> MeshSequence:
    """Frames that are exactly a mean plus ``rank`` fixed shapes with random weights: neither
    smooth in time nor in space (so prediction from earlier frames or neighbours does poorly),
    but a PCA basis of ``rank`` components reproduces them."""
    rng = np.random.default_rng(seed)
    v = nx * ny
    base = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy"), -1).reshape(v, 2)
    mean = np.concatenate([base, np.zeros((v, 1))], axis=1)
    shapes = rng.normal(size=(rank, v, 3))
    weights = rng.normal(size=(n_frames, rank))
    pos = (mean + np.einsum("tk,kvc->tvc", weights, shapes)).astype(np.float32)
    return MeshSequence.from_arrays(pos, Topology(v, "triangle", grid_triangles(nx, ny)))


def _wave(n_frames: int = 24) -> MeshSequence:
    topology = Topology(24 * 16, "triangle", grid_triangles(24, 16))
    return MeshSequence.from_arrays(wave_sequence(n_frames), topology)


def _mean_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a.astype(np.float64) - b, axis=-1).mean())


def test_no_model_wins_on_a_short_sequence_at_the_coarsest_bound(tmp_path: Path) -> None:
    seq = _wave()
    out = tmp_path / "w.vcm"
    res = compress_to_mean_error(seq, out, "0.5%")
    assert res.chosen.kind == "none" and res.chosen.met
    # The file is the self-contained size: nothing else is needed to decode it.
    assert out.stat().st_size == res.chosen.total_bytes and res.chosen.model_bytes == 0
    decoded = open_decoded(out).positions
    err = _mean_error(decoded, seq.positions)
    assert err <= res.target and err == pytest.approx(res.checked_mean_error, rel=1e-6)
    # "Coarsest": within the search tolerance below the target, not far under it.
    assert err >= 0.9 * res.target
    # A PCA basis costs more than the whole model-free stream here: skipped with that reason.
    pca = [c for c in res.candidates if c.kind == "pca"]
    assert pca and all(not c.met for c in pca) and "more than the best so far" in pca[0].note
    # Relative and absolute targets are the same thing.
    lo, hi = seq.bbox()
    absolute = 0.005 * float(np.linalg.norm(hi.astype(np.float64) - lo))
    assert res.target == pytest.approx(absolute)


def test_pca_wins_where_the_sequence_is_low_rank(tmp_path: Path) -> None:
    seq = _low_rank()
    out = tmp_path / "p.vcm"
    res = compress_to_mean_error(seq, out, "0.2%", pca_components=(4, 8))
    none = next(c for c in res.candidates if c.kind == "none")
    assert res.chosen.kind == "pca", res.table()
    assert res.chosen.total_bytes < none.total_bytes and none.met
    assert out.stat().st_size == res.chosen.total_bytes
    # The basis is inside the stream (counted once) and as large as the bundle the pipeline embeds.
    k = int(res.chosen.name.split("K=")[1].split()[0])
    assert res.chosen.model_bytes == len(fit_pca(seq, k=k).decoder_only_bytes())
    assert res.chosen.total_bytes > res.chosen.model_bytes
    # `vcm decompress` alone decodes it, within the target.
    code, _, err = run("decompress", out, "-o", tmp_path / "p.npz")
    assert code == 0, err
    assert _mean_error(read_sequence([tmp_path / "p.npz"]).positions, seq.positions) <= res.target


def test_a_latents_only_candidate_below_its_floor_is_explained(tmp_path: Path) -> None:
    seq = _low_rank(rank=6)
    res = compress_to_mean_error(seq, tmp_path / "f.vcm", "0.05%", kinds=("none", "pca"), pca_components=(4,))
    latents = next(c for c in res.candidates if c.name == "pca K=4 latents")
    assert not latents.met and "reconstruction error" in latents.note
    assert res.chosen.met and res.checked_mean_error <= res.target


def test_a_given_model_is_a_candidate_and_counted(tmp_path: Path) -> None:
    seq = _low_rank()
    given = fit_pca(seq, k=3)
    res = compress_to_mean_error(seq, tmp_path / "m.vcm", "0.2%", model=given, kinds=("none", "ae"))
    assert res.chosen.kind == "ae", res.table()
    assert res.chosen.model_bytes == len(given.decoder_only_bytes())
    assert (tmp_path / "m.vcm").stat().st_size == res.chosen.total_bytes


def test_too_tight_a_target_is_explained(tmp_path: Path) -> None:
    seq = _wave(8)
    with pytest.raises(InputError, match="--lossless"):
        compress_to_mean_error(seq, tmp_path / "t.vcm", 1e-9)
    assert not (tmp_path / "t.vcm").exists()
    with pytest.raises(InputError, match="positive"):
        compress_to_mean_error(seq, tmp_path / "t.vcm", "0%")


def test_cli_preview_and_refusals(tmp_path: Path) -> None:
    seq = _wave(16)
    src = tmp_path / "w.npz"
    np.savez(src, positions=seq.positions, faces=seq.topology.cells)
    out = tmp_path / "w.vcm"
    code, stdout, err = run("compress", src, "-o", out, "--mean-error", "1%")
    assert code == 0, err
    assert "* none" in stdout and "pca K=" in stdout and "decoded mean error" in stdout
    assert_user_error(["compress", src, "-o", tmp_path / "x.vcm", "--mean-error", "1%", "--max-error", "1%"],
                      "--max-error")
    assert_user_error(["compress", src, "-o", tmp_path / "x.vcm", "--mean-error", "1%", "--model-kind", "ae"],
                      "vcm train")
    assert not (tmp_path / "x.vcm").exists()


def test_compress_refuses_an_existing_output_unless_forced(tmp_path: Path) -> None:
    seq = _wave(8)
    src = tmp_path / "w.npz"
    np.savez(src, positions=seq.positions, faces=seq.topology.cells)
    out = tmp_path / "w.vcm"
    out.write_bytes(b"keep me")
    assert_user_error(["compress", src, "-o", out], "w.vcm", "--force")
    assert out.read_bytes() == b"keep me"
    assert_user_error(["compress", src, "-o", out, "--mean-error", "1%"], "--force")
    assert out.read_bytes() == b"keep me"
    code, _, err = run("compress", src, "-o", out, "--force")
    assert code == 0, err
    assert open_decoded(out).n_frames == 8


def test_decompress_convert_and_train_refuse_an_existing_file_unless_forced(tmp_path: Path) -> None:
    seq = _wave(8)
    src = tmp_path / "w.npz"
    np.savez(src, positions=seq.positions, faces=seq.topology.cells)
    stream = tmp_path / "w.vcm"
    assert run("compress", src, "-o", stream)[0] == 0
    for command in (["decompress", stream], ["convert", src], ["train", src, "--pca", "2"]):
        target = tmp_path / ("out.vcmm" if command[0] == "train" else "out.pc2")
        target.write_bytes(b"keep me")
        assert_user_error([*command, "-o", target], target.name, "--force")
        assert target.read_bytes() == b"keep me"
        code, _, err = run(*command, "-o", target, "--force")
        assert code == 0, (command, err)
        assert target.read_bytes() != b"keep me"


def test_cli_preview_with_a_given_model_decodes_without_it(tmp_path: Path) -> None:
    seq = _low_rank()
    src = tmp_path / "r.npz"
    np.savez(src, positions=seq.positions, faces=seq.topology.cells)
    code, _, err = run("train", src, "--pca", "3", "-o", tmp_path / "r.vcmm")
    assert code == 0, err
    out = tmp_path / "r.vcm"
    code, stdout, err = run("compress", src, "-m", tmp_path / "r.vcmm", "-o", out, "--mean-error", "0.2%",
                            "--model-kind", "auto")
    assert code == 0, err
    chosen = next(line for line in stdout.splitlines() if line.startswith("*"))
    assert "given pca K=3" in chosen, stdout
    code, _, err = run("decompress", out, "-o", tmp_path / "r-out.npz")  # the decoder is in the stream
    assert code == 0, err
    lo, hi = seq.bbox()
    target = 0.002 * float(np.linalg.norm(hi.astype(np.float64) - lo))
    assert _mean_error(read_sequence([tmp_path / "r-out.npz"]).positions, seq.positions) <= target
