"""Batch archival (`vcm archive`): one model per topology, verified error-bounded streams, a
restartable manifest, and a bad cache that fails alone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO, run

# Every test here trains a model or runs a cluster (issue 13: slow marks).
pytestmark = pytest.mark.slow

pytest.importorskip("torch")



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
            "-o", out, "--time-budget", "4", "--config", tmp_path / "light.json", "--model-kind", "ae"]
    code, stdout, err = run(*args)
    # The NaN cache fails alone (exit 2, one line naming it); the others are archived.
    assert code == 2, (stdout, err)
    failed = [line for line in err.splitlines() if line.startswith("vcm: failed:")]
    assert len(failed) == 1 and "broken.npz" in failed[0] and "NaN" in failed[0], err
    assert not (out / "broken.vcm").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == "vcm-archive" and manifest["version"] == 2
    assert {row["kind"] for row in manifest["topologies"].values()} == {"ae"}
    entries = {e["name"]: e for e in manifest["entries"]}
    assert set(entries) == {"shot_a", "shot_b", "flag"}
    # Two topologies, two trained models; the shots share one.
    assert len(manifest["models"]) == 2 and len(list((out / "models").glob("*.vcmm"))) == 2
    assert entries["shot_a"]["model"] == entries["shot_b"]["model"] != entries["flag"]["model"]
    # The archive keeps what decoding needs: the decoder-only compact (8-bit) bundles the
    # streams were coded with.
    from vcm.models.bundle import ModelBundle

    for rel in manifest["models"].values():
        b = ModelBundle.load(out / rel)
        assert b.decoder_only and "int8" in repr(b), repr(b)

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
                            "--time-budget", "2", "--config", tmp_path / "light.json",
                            "--model-kind", "ae")
    assert code == 0 and "1 archived, 1 unchanged" in stdout, (stdout, err)
    assert "1 model(s) trained" in stdout and "has no encoder" in err, (stdout, err)
    entries = {e["name"]: e for e in json.loads((out / "manifest.json").read_text())["entries"]}
    assert entries["flag"]["frames"] == 20 and set(entries) == {"shot_a", "shot_b", "flag"}


def test_archive_keep_encoders_adds_caches_without_training(caches, tmp_path: Path) -> None:
    out = tmp_path / "archive"
    code, stdout, err = run("archive", caches["flag"], "-o", out, "--keep-encoders",
                            "--time-budget", "2", "--config", tmp_path / "light.json",
                            "--model-kind", "ae")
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


# --------------------------------------------------------------------------- failures, locks, crashes
def light(tmp_path: Path) -> list[str]:
    return ["--config", str(tmp_path / "light.json"), "--model-kind", "ae"]


def vcm_process(*args, stderr) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "vcm", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=stderr, text=True)


def test_a_broken_vtu_or_an_exiting_reader_fails_alone(caches, tmp_path: Path, monkeypatch) -> None:
    vtu = tmp_path / "broken.vtu"
    vtu.write_text('<VTKFile type="UnstructuredGrid"><garbage')
    out = tmp_path / "archive"
    code, stdout, err = run("archive", caches["flag"], vtu, caches["shot_a"], "-o", out,
                            "--epochs", "1", *light(tmp_path))
    assert code == 2, (stdout, err)
    failed = [line for line in err.splitlines() if line.startswith("vcm: failed:")]
    assert len(failed) == 1 and "broken.vtu" in failed[0], err
    assert "2 archived, 0 unchanged, 1 failed" in stdout, stdout
    m = json.loads((out / "manifest.json").read_text())
    assert sorted(e["name"] for e in m["entries"]) == ["flag", "shot_a"]
    assert [f["source"] for f in m["failed"]] == [str(vtu)] and "\n" not in m["failed"][0]["reason"]

    # A reader that calls sys.exit (as meshio does on some files) is one failure too.
    from vcm.archive import tasks

    real = tasks.read_sequence

    def exiting(path, **kw):
        if "shot_b" in str(path):
            sys.exit(1)
        return real(path, **kw)

    monkeypatch.setattr(tasks, "read_sequence", exiting)
    code, stdout, err = run("archive", caches["flag"], caches["shot_b"], "-o", out)
    assert code == 2 and "0 archived, 1 unchanged, 1 failed" in stdout, (stdout, err)
    assert "shot_b.npz" in err and "sys.exit(1)" in err, err
    m = json.loads((out / "manifest.json").read_text())
    assert sorted(f["source"] for f in m["failed"]) == sorted([str(vtu), str(caches["shot_b"])])
    # Fixing the vtu later clears its failure; the archived entries are kept.
    vtu.unlink()
    monkeypatch.setattr(tasks, "read_sequence", real)
    code, stdout, err = run("archive", caches["shot_b"], "-o", out, "--epochs", "1",
                            *light(tmp_path))
    assert code == 0, err
    m = json.loads((out / "manifest.json").read_text())
    assert [f["source"] for f in m["failed"]] == [str(vtu)]
    assert sorted(e["name"] for e in m["entries"]) == ["flag", "shot_a", "shot_b"]


def test_two_runs_at_once_wait_for_each_other_and_keep_every_entry(caches, tmp_path: Path) -> None:
    from vcm.archive import archive_lock
    from vcm.formats import read_sequence
    from vcm.models.config import ModelConfig
    from vcm.models.training import train

    model_args = []
    for name in ("flag", "shot_a"):
        seq = read_sequence(caches[name])
        path = tmp_path / f"{name}.vcmm"
        train(seq.positions, seq.topology, ModelConfig.load(tmp_path / "light.json"), epochs=1,
              progress=False).save(path)
        model_args += ["-m", path]
    out = tmp_path / "archive"
    out.mkdir()
    logs = [tmp_path / "run1.err", tmp_path / "run2.err"]
    # Hold the folder while both start, so that they surely overlap.
    with archive_lock(str(out)):
        procs = []
        for log, srcs in zip(logs, ([caches["flag"], caches["shot_a"]], [caches["shot_b"]]),
                             strict=True):
            with open(log, "w") as f:
                procs.append(vcm_process("archive", *srcs, "-o", out, *model_args, stderr=f))
        deadline = time.monotonic() + 60
        while not all("waiting for another vcm archive" in p.read_text() for p in logs):
            assert time.monotonic() < deadline, [p.read_text() for p in logs]
            assert all(p.poll() is None for p in procs), [p.read_text() for p in logs]
            time.sleep(0.2)
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [p.read_text() for p in logs]
    assert "2 archived" in results[0][0] and "1 archived" in results[1][0], results
    m = json.loads((out / "manifest.json").read_text())
    assert sorted(e["name"] for e in m["entries"]) == ["flag", "shot_a", "shot_b"]


def test_a_model_written_before_a_crash_is_reused(caches, tmp_path: Path) -> None:
    from vcm.archive import tasks
    from vcm.formats import read_sequence

    out = tmp_path / "archive"
    (out / "models").mkdir(parents=True)
    # What a run leaves when it dies right after training: the model files, no manifest.
    settings = tasks.Settings(epochs=1, config=json.loads((tmp_path / "light.json").read_text()),
                              model_kind="ae")
    topo = read_sequence(caches["flag"]).topology.hash()
    res = tasks.choose_model_task(topo, [(str(caches["flag"]), "flag", [1, 2, 3])], str(out),
                                  settings)
    assert res["ok"] and res["kind"] == "ae", res
    assert not (out / "manifest.json").exists() and (out / res["encoder"]).is_file()
    code, stdout, err = run("archive", caches["flag"], "-o", out)
    assert code == 0, err
    assert "1 archived" in stdout and "0 model(s) trained" in stdout, stdout
    assert "reusing the model an interrupted run trained" in err, err
    m = json.loads((out / "manifest.json").read_text())
    assert list(m["models"].values()) == [res["model"]] == [m["entries"][0]["model"]]
    # The decoder stays, the encoder kept for the crash is removed: nothing orphaned.
    assert [p.name for p in (out / "models").iterdir()] == [Path(res["model"]).name]


def test_kill_9_then_rerun_resumes(caches, tmp_path: Path) -> None:
    out = tmp_path / "archive"
    with open(tmp_path / "run.err", "w") as f:
        proc = vcm_process("archive", caches["flag"], caches["shot_a"], caches["shot_b"], "-o",
                           out, "--time-budget", "8", *light(tmp_path), stderr=f)
    manifest = out / "manifest.json"
    deadline = time.monotonic() + 90
    while not (manifest.exists() and json.loads(manifest.read_text())["entries"]):
        assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "run.err").read_text()
        time.sleep(0.1)
    assert proc.poll() is None, "finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {e["name"]: e for e in json.loads(manifest.read_text())["entries"]}
    stamps = {n: (out / e["stream"]).stat().st_mtime_ns for n, e in before.items()}
    models_before = {p.name for p in (out / "models").glob("*.vcmm")}
    code, stdout, err = run("archive", caches["flag"], caches["shot_a"], caches["shot_b"], "-o",
                            out, "--time-budget", "4", *light(tmp_path))
    assert code == 0, err
    assert f"{3 - len(before)} archived, {len(before)} unchanged" in stdout, stdout
    m = json.loads(manifest.read_text())
    assert sorted(e["name"] for e in m["entries"]) == ["flag", "shot_a", "shot_b"]
    assert stamps == {n: (out / before[n]["stream"]).stat().st_mtime_ns for n in before}
    # Every model file is the manifest's (those written before the kill were reused).
    files = {p.name for p in (out / "models").iterdir()}
    assert files == {Path(r).name for r in m["models"].values()} and len(files) == 2, files
    assert models_before <= files
