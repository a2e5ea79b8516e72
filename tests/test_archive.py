"""Batch archival (`vcm archive`): one model per topology, verified error-bounded streams, a
restartable manifest, and a bad cache that fails alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from vcm.cli.main import main

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "data" / "warp-cloth-bunny-121.npz"


def run(*args) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.stdout, result.stderr


def flag_sequence(frames: int = 30, n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    t = np.linspace(0, 3, frames)[:, None]
    z = np.sin(0.5 * x.ravel()[None] + t)
    pos = np.stack([np.broadcast_to(x.ravel(), z.shape), np.broadcast_to(y.ravel(), z.shape), z], -1)
    return pos.astype(np.float32), faces


@pytest.fixture()
def caches(tmp_path: Path) -> dict[str, Path]:
    with np.load(DEMO) as z:
        p, f = z["positions"][::2], z["faces"]
    out = {}
    for name, block in (("shot_a", p[:30]), ("shot_b", p[30:])):
        out[name] = tmp_path / f"{name}.npz"
        np.savez(out[name], positions=block, faces=f)
    fp, ff = flag_sequence()
    out["flag"] = tmp_path / "flag.npz"
    np.savez(out["flag"], positions=fp, faces=ff)
    bad = p[:8].copy()
    bad[3, 5, 0] = np.nan
    out["broken"] = tmp_path / "broken.npz"
    np.savez(out["broken"], positions=bad, faces=f)
    (tmp_path / "light.json").write_text(
        json.dumps({"channels": [8, 16], "basis_size": 8, "max_neighbors": 9}))
    return out


def test_archive_groups_by_topology_verifies_and_resumes(caches, tmp_path: Path) -> None:
    out = tmp_path / "archive"
    args = ["archive", caches["shot_a"], caches["shot_b"], caches["flag"], caches["broken"],
            "-o", out, "--time-budget", "4", "--config", tmp_path / "light.json"]
    code, stdout, err = run(*args)
    # The NaN cache fails alone (exit 2, one line naming it); the others are archived.
    assert code == 2, (stdout, err)
    failed = [line for line in err.splitlines() if line.startswith("vcm: failed:")]
    assert len(failed) == 1 and "broken.npz" in failed[0] and "NaN" in failed[0], err
    assert not (out / "broken.vcm").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == "vcm-archive" and manifest["version"] == 1
    entries = {e["name"]: e for e in manifest["entries"]}
    assert set(entries) == {"shot_a", "shot_b", "flag"}
    # Two topologies, two trained models; the shots share one.
    assert len(manifest["models"]) == 2 and len(list((out / "models").glob("*.vcmm"))) == 2
    assert entries["shot_a"]["model"] == entries["shot_b"]["model"] != entries["flag"]["model"]
    # The archive keeps what decoding needs: decoder-only float16 bundles.
    from vcm.models.bundle import ModelBundle

    for rel in manifest["models"].values():
        b = ModelBundle.load(out / rel)
        assert b.decoder_only and b.float16

    # Each stream decodes (model found in models/ by its hash) within its bound.
    for name, src in (("shot_a", caches["shot_a"]), ("flag", caches["flag"])):
        e = entries[name]
        assert e["max_error"] <= e["max_error_bound"] * (1 + 1e-6)
        assert np.isclose(e["max_error_bound"], 1e-3 * e["bbox_diagonal"])  # default 0.1 %
        dec = tmp_path / f"{name}-decoded.npz"
        code, _, err = run("decompress", out / e["stream"], "-m", out / "models", "-o", dec)
        assert code == 0, err
        with np.load(src) as z, np.load(dec) as d:
            worst = float(np.abs(d["positions"].astype(np.float64) - z["positions"]).max())
        assert worst <= e["max_error_bound"] * (1 + 1e-6), (name, worst)

    # A rerun trains nothing and rewrites nothing; a changed source is archived again.
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.vcm")}
    code, stdout, err = run("archive", caches["shot_a"], caches["shot_b"], caches["flag"], "-o",
                            out)  # without the broken cache
    assert code == 0, err
    assert "0 archived, 3 unchanged" in stdout and "0 model(s) trained" in stdout, stdout
    assert stamps == {p.name: p.stat().st_mtime_ns for p in out.glob("*.vcm")}
    fp, ff = flag_sequence(frames=20)
    np.savez(caches["flag"], positions=fp, faces=ff)
    # (Its archived model has no encoder, so the flag topology gets a new model.)
    code, stdout, err = run("archive", caches["flag"], caches["shot_a"], "-o", out,
                            "--time-budget", "2", "--config", tmp_path / "light.json")
    assert code == 0 and "1 archived, 1 unchanged" in stdout, (stdout, err)
    assert "1 model(s) trained" in stdout and "has no encoder" in err, (stdout, err)
    entries = {e["name"]: e for e in json.loads((out / "manifest.json").read_text())["entries"]}
    assert entries["flag"]["frames"] == 20 and set(entries) == {"shot_a", "shot_b", "flag"}


def test_archive_keep_encoders_adds_caches_without_training(caches, tmp_path: Path) -> None:
    out = tmp_path / "archive"
    code, stdout, err = run("archive", caches["flag"], "-o", out, "--keep-encoders",
                            "--time-budget", "2", "--config", tmp_path / "light.json")
    assert code == 0 and "1 model(s) trained" in stdout, (stdout, err)
    fp, ff = flag_sequence(frames=25)
    other = tmp_path / "flag_take2.npz"
    np.savez(other, positions=fp[::-1], faces=ff)
    code, stdout, err = run("archive", caches["flag"], other, "-o", out)
    assert code == 0 and "1 archived, 1 unchanged" in stdout, (stdout, err)
    assert "0 model(s) trained" in stdout, stdout


def test_archive_with_given_model_and_absolute_bound(caches, tmp_path: Path) -> None:
    model = tmp_path / "flag.vcmm"
    code, _, err = run("train", caches["flag"], "-o", model, "--epochs", "3", "--config",
                       tmp_path / "light.json")
    assert code == 0, err
    out = tmp_path / "archive"
    code, stdout, err = run("archive", caches["flag"], "-o", out, "-m", model,
                            "--max-error", "0.002", "--embed-model")
    assert code == 0, err
    assert "0 model(s) trained" in stdout and not list((out / "models").glob("*.vcmm"))
    e = json.loads((out / "manifest.json").read_text())["entries"][0]
    assert e["max_error_bound"] == 0.002 and e["max_error"] <= 0.002 * (1 + 1e-6)
    # Embedded decoder: decompresses with no model at all.
    code, _, err = run("decompress", out / e["stream"], "-o", tmp_path / "x.npz")
    assert code == 0, err


def test_archive_refuses_a_foreign_manifest_and_bad_bounds(caches, tmp_path: Path) -> None:
    out = tmp_path / "archive"
    out.mkdir()
    (out / "manifest.json").write_text('{"format": "something-else"}')
    code, _, err = run("archive", caches["flag"], "-o", out)
    assert code == 2 and "not a vcm archive manifest" in err and err.count("\n") == 1, err
    (out / "manifest.json").write_text('{"format": "vcm-archive", "version": 1, "models": {}, '
                                       '"entries": [{"source": "x", "colour": 3}]}')
    code, _, err = run("archive", caches["flag"], "-o", out)
    assert code == 2 and "manifest is invalid" in err and err.count("\n") == 1, err
    code, _, err = run("archive", caches["flag"], "-o", tmp_path / "a2", "--max-error", "-1")
    assert code == 2 and "must be positive" in err, err


def test_archive_names_are_readable_and_unique() -> None:
    from vcm.archive import archive_name

    taken: set[str] = set()
    names = []
    for src in ("/d/elastic-cow/frames.tar.xz", "/d/chicken/frames.tar.xz", "/d/a/shot.npz",
                "/d/b/shot.npz", "/d/c/shot.pc2", "/d/shots/s010/"):
        names.append(archive_name(src, taken))
        taken.add(names[-1])
    assert names == ["elastic-cow", "chicken", "shot", "b-shot", "c-shot", "s010"]
