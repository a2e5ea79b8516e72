"""`vcm archive` stores a model only where it pays (issue 17): the model choice per topology,
its estimates in the manifest, streams identical to `vcm compress` when no model is chosen, and
a shared PCA model when many shots of one mesh make it pay. Quick: no training here."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO, run

from vcm.formats import read_sequence


def grid_faces(n: int) -> np.ndarray:
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def wave(frames: int, n: int = 12, phase: float = 0.0) -> np.ndarray:
    """A flag waving: two modes only, so a small PCA basis reconstructs it almost exactly."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    t = phase + np.linspace(0, 6, frames)[:, None]
    z = np.sin(0.5 * x.ravel()[None] + t) + 0.5 * np.cos(0.3 * y.ravel()[None] - 2 * t)
    xy = np.broadcast_to(np.stack([x.ravel(), y.ravel()], -1), (frames, n * n, 2))
    return np.concatenate([xy, z[..., None]], -1).astype(np.float32)


@pytest.fixture()
def demo_shots(tmp_path: Path) -> list[Path]:
    with np.load(DEMO) as z:
        p, f = z["positions"], z["faces"]
    out = []
    for i, (a, b) in enumerate(((0, 40), (40, 70), (70, 90))):
        out.append(tmp_path / f"shot{i}.npz")
        np.savez(out[-1], positions=p[a:b], faces=f)
    return out


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def test_auto_without_a_paying_model_writes_exactly_the_plain_streams(demo_shots, tmp_path) -> None:
    out = tmp_path / "archive"
    code, stdout, err = run("archive", *demo_shots, "-o", out)
    assert code == 0, err
    m = manifest(out)
    assert m["version"] == 2 and m["models"] == {} and not list((out / "models").glob("*.vcmm"))
    [(topo, row)] = m["topologies"].items()
    assert row["kind"] == "none" and row["model"] is None and row["caches"] == 3
    kinds = {e["kind"]: e for e in row["estimates"]}
    # No model can pay here: neither is fitted, and the estimate says why.
    assert kinds["none"]["total_bytes"] > 0
    assert kinds["pca"]["total_bytes"] is None and "basis alone" in kinds["pca"]["note"]
    assert kinds["ae"]["total_bytes"] is None and "at best" in kinds["ae"]["note"]
    # The choice is in the progress output and in the summary on stdout.
    assert f"topology {topo[:12]} (3 cache(s)): none ~" in err and "-> none" in err, err
    assert f"topology {topo[:12]}: none" in stdout, stdout
    # Every stream is the one `vcm compress --model-kind none` writes at the recorded bound.
    for e in m["entries"]:
        assert e["model"] == "" and e["max_error"] <= e["max_error_bound"] * (1 + 1e-6)
        plain = tmp_path / f"{e['name']}-plain.vcm"
        src = next(p for p in demo_shots if p.stem == e["name"])
        code, _, err = run("compress", src, "-o", plain, "--model-kind", "none", "--max-error",
                           repr(e["max_error_bound"]))
        assert code == 0, err
        assert (out / e["stream"]).read_bytes() == plain.read_bytes(), e["name"]
    # The estimate is of the same order as what was written (it scales the largest cache).
    written = sum(e["stream_bytes"] for e in m["entries"])
    assert 0.5 * written < kinds["none"]["total_bytes"] < 2 * written


def test_many_shots_of_one_mesh_share_a_pca_model_that_pays(tmp_path: Path) -> None:
    faces = grid_faces(10)
    shots = []
    for i in range(10):
        shots.append(tmp_path / f"take{i:02d}.npz")
        np.savez(shots[-1], positions=wave(60, n=10, phase=0.7 * i), faces=faces)
    out = tmp_path / "archive"
    code, stdout, archive_err = run("archive", *shots, "-o", out, "--max-error", "0.001")
    assert code == 0, archive_err
    m = manifest(out)
    [row] = m["topologies"].values()
    assert row["kind"] == "pca", row
    est = {e["kind"]: e["total_bytes"] for e in row["estimates"]}
    assert est["pca"] < est["none"]
    # The PCA total is below any autoencoder decoder's floor: none is trained.
    assert est["ae"] is None and row["training_seconds"] is None, row
    [model] = m["models"].values()
    assert {e["model"] for e in m["entries"]} == {model} and len(m["entries"]) == 10
    # Smaller than the sum of the self-contained plain streams, and the run says by how much.
    plain_total = 0
    for src in shots:
        plain = tmp_path / f"{src.stem}-plain.vcm"
        code, _, err = run("compress", src, "-o", plain, "--model-kind", "none", "--max-error",
                           "0.001")
        assert code == 0, err
        plain_total += plain.stat().st_size
    stored = sum(e["stream_bytes"] for e in m["entries"]) + (out / model).stat().st_size
    assert stored < plain_total, (stored, plain_total)
    assert "saved)" in archive_err and "pca model" in archive_err, archive_err
    # A stream decodes with the model found by hash, within the bound.
    e = m["entries"][3]
    dec = tmp_path / "dec.npz"
    code, _, err = run("decompress", out / e["stream"], "-m", out / "models", "-o", dec)
    assert code == 0, err
    with np.load(dec) as d, np.load(out.parent / Path(e["source"]).name) as s:
        assert np.abs(d["positions"].astype(np.float64) - s["positions"]).max() <= 0.001 * (1 + 1e-6)


def test_forced_pca_and_none_and_the_rerun(tmp_path: Path) -> None:
    faces = grid_faces(8)
    shots = []
    for i in range(3):
        shots.append(tmp_path / f"s{i}.npz")
        np.savez(shots[-1], positions=wave(20, n=8, phase=i), faces=faces)
    out = tmp_path / "archive"
    code, stdout, err = run("archive", shots[0], shots[1], "-o", out, "--model-kind", "pca")
    assert code == 0, err
    m = manifest(out)
    [row] = m["topologies"].values()
    assert row["kind"] == "pca" and "ae" in {e["kind"] for e in row["estimates"]}
    assert [e for e in row["estimates"] if e["kind"] == "ae"][0]["note"] == "model kind pca"
    assert all(e["model"] == row["model"] for e in m["entries"])
    # A PCA model encodes as well as decodes: a later run adds a cache without choosing again.
    code, stdout, err = run("archive", *shots, "-o", out)
    assert code == 0 and "1 archived, 2 unchanged" in stdout, (stdout, err)
    assert {e["model"] for e in manifest(out)["entries"]} == {row["model"]}
    # --model-kind none: no estimate, no model.
    out2 = tmp_path / "archive2"
    code, stdout, err = run("archive", shots[2], "-o", out2, "--model-kind", "none")
    assert code == 0, err
    [row2] = manifest(out2)["topologies"].values()
    assert row2["kind"] == "none" and row2["estimates"] == []


def test_bad_options_and_manifest_versions(demo_shots, tmp_path: Path) -> None:
    from vcm.archive import MANIFEST_VERSION, load_manifest
    from vcm.cli.archive import MODEL_KINDS as CLI_KINDS
    from vcm.model_choice import MODEL_KINDS

    assert CLI_KINDS == MODEL_KINDS
    code, _, err = run("archive", demo_shots[0], "-o", tmp_path / "a", "--model-kind", "big")
    assert code == 2 and "big" in err
    code, _, err = run("archive", demo_shots[0], "-o", tmp_path / "a", "--lossless",
                       "--max-error", "0.1")
    assert code == 2 and "lossless" in err and err.count("\n") == 1, err
    out = tmp_path / "old"
    out.mkdir()
    (out / "manifest.json").write_text('{"format": "vcm-archive", "version": 1, "models": {}, '
                                       '"entries": [], "failed": []}')
    assert load_manifest(out)["topologies"] == {}  # version 1 still reads
    (out / "manifest.json").write_text('{"format": "vcm-archive", "version": 3, "models": {}}')
    code, _, err = run("archive", demo_shots[0], "-o", out)
    assert code == 2 and "version 3 is not supported" in err and err.count("\n") == 1, err
    (out / "manifest.json").write_text(json.dumps({
        "format": "vcm-archive", "version": MANIFEST_VERSION, "models": {}, "entries": [],
        "topologies": {"ab": {"kind": "magic"}}}))
    code, _, err = run("archive", demo_shots[0], "-o", out)
    assert code == 2 and "manifest is invalid" in err, err


def test_estimates_from_a_stream(demo_shots, tmp_path: Path) -> None:
    from vcm.model_choice import (
        AE_MIN_SECONDS,
        ae_time_budget,
        measure_stream,
        pca_floor_bytes,
        spread_frames,
        trial_chunk_bytes,
    )
    from vcm.pipeline import compress_sequence

    seq = read_sequence(demo_shots[0])
    path = tmp_path / "s.vcm"
    compress_sequence(seq, path, model_kind="none", max_error=0.005, chunk_frames=16)
    sizes = measure_stream(path)
    assert sizes.frames == 40 and sizes.total_bytes == path.stat().st_size
    assert 0 < sizes.topology_bytes < sizes.fixed_bytes < sizes.total_bytes
    # The trial frames are the middle 16; coded alone they take about their share of the
    # payload (a chunk of their own: one more intra frame).
    assert (sizes.trial_first, sizes.trial_frames) == (12, 16)
    trial = seq.read(12, 28)
    alone = trial_chunk_bytes(trial, seq.topology, None, 0.005)
    assert 0.3 * sizes.payload_bytes * 16 / 40 < alone < 3 * sizes.payload_bytes * 16 / 40
    assert sizes.none_bytes(40) == sizes.total_bytes
    assert sizes.model_bytes(40, 1.0) == sizes.total_bytes - sizes.topology_bytes
    assert pca_floor_bytes(seq.topology) > 12 * seq.n_vertices
    assert ae_time_budget(10) == AE_MIN_SECONDS and ae_time_budget(10**9, cap=30) == 30
    assert ae_time_budget(2_000_000) == pytest.approx(120.0)
    picked = spread_frames([5, 0, 10], 4)
    assert picked == [[0], [], [0, 4, 9]]


def test_fit_and_trial_frames_are_capped_in_bytes_at_large_meshes(demo_shots, tmp_path: Path) -> None:
    """At 1.2M vertices the fit holds 18 frames (not 64: 0.9 GB) and the trial 4 (not 16);
    small meshes keep 64 and 16; the stream's chunk length is what trials are coded in."""
    from vcm.model_choice import (
        PCA_FIT_FRAMES,
        TRIAL_FRAMES,
        fit_frames,
        measure_stream,
        trial_chunk_bytes,
        trial_frames,
    )
    from vcm.pipeline import compress_sequence

    assert fit_frames(1_216_158) == 18 and fit_frames(2145) == PCA_FIT_FRAMES
    assert fit_frames(50_000_000) == 8
    assert trial_frames(1000, 1_216_158) == 4 and trial_frames(1000, 2145) == TRIAL_FRAMES
    assert trial_frames(3, 2145) == 3 and trial_frames(1000, 50_000_000) == 2
    seq = read_sequence(demo_shots[0])
    path = tmp_path / "s.vcm"
    compress_sequence(seq, path, model_kind="none", max_error=0.005, chunk_frames=8)
    sizes = measure_stream(path)
    assert sizes.chunk_frames == 8
    trial = seq.read(sizes.trial_first, sizes.trial_first + sizes.trial_frames)
    one = trial_chunk_bytes(trial, seq.topology, None, 0.005)
    two = trial_chunk_bytes(trial, seq.topology, None, 0.005, chunk_frames=8)
    assert two > one  # two chunks of 8: one more intra frame


def test_the_archive_imports_only_the_pipeline_formats_and_errors() -> None:
    import vcm.archive as pkg

    allowed = ("vcm.pipeline", "vcm.formats", "vcm.errors", "vcm.model_choice", "vcm.archive")
    for path in Path(pkg.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                if name.startswith("vcm"):
                    assert name.startswith(allowed), (path.name, name)


def test_lossless_archive_is_bit_exact(demo_shots, tmp_path: Path) -> None:
    from vcm.archive.batch import lossless_supported

    if not lossless_supported():
        pytest.skip("this codec writes no lossless streams yet")
    out = tmp_path / "archive"
    code, stdout, err = run("archive", demo_shots[2], "-o", out, "--lossless", "--threads", "1")
    assert code == 0, err
    m = manifest(out)
    [e] = m["entries"]
    assert e["max_error_bound"] == 0.0 and e["max_error"] == 0.0 and e["model"] == ""
    assert [row["kind"] for row in m["topologies"].values()] == ["none"]
    dec = tmp_path / "dec.npz"
    code, _, err = run("decompress", out / e["stream"], "-o", dec)
    assert code == 0, err
    with np.load(dec) as d, np.load(demo_shots[2]) as s:
        assert np.array_equal(d["positions"], s["positions"])
    code, _, err = run("archive", demo_shots[2], "-o", tmp_path / "a2", "--lossless",
                       "--model-kind", "pca")
    assert code == 2 and "without a model" in err and err.count("\n") == 1, err


def test_archive_streams_take_the_automatic_chunk_length(demo_shots, tmp_path: Path, monkeypatch) -> None:
    """Where the codec's chunk budget cuts chunks short (large meshes; here a budget of 8
    frames of the demo), the archive writes the stream `vcm compress` writes (it passed 64
    frames explicitly, and failed every cache over the decoding cap: 677k vertices)."""
    import vcm.codec.params as params
    from vcm.archive import archive
    from vcm.codec import open_stream
    from vcm.pipeline import compress_sequence

    seq = read_sequence(demo_shots[0])
    monkeypatch.setattr(params, "CHUNK_BUDGET_VALUES", 8 * 3 * seq.n_vertices)
    out = tmp_path / "a"
    archive([str(demo_shots[0])], str(out), model_kind="none", threads=1)
    [entry] = manifest(out)["entries"]
    plain = tmp_path / "plain.vcm"
    compress_sequence(seq, plain, model_kind="none", max_error=entry["max_error_bound"], threads=1)
    assert open_stream(plain).header.chunk_frames == 8
    assert (out / entry["stream"]).read_bytes() == plain.read_bytes()
