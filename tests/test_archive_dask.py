"""`vcm archive --workers/--scheduler`: the same archive as in-process, a worker killed while it
runs a task is retried, and a broken cache fails alone on the cluster too."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("distributed")

from test_archive import flag_sequence  # noqa: E402

from vcm.archive import archive  # noqa: E402
from vcm.archive.dask_pool import worker_threads  # noqa: E402

# Every test here trains a model or runs a cluster (issue 13: slow marks).
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "data" / "warp-cloth-bunny-121.npz"
LIGHT = {"channels": [8, 16], "basis_size": 8, "max_neighbors": 9}


@pytest.fixture(scope="module")
def caches(tmp_path_factory) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("caches")
    with np.load(DEMO) as z:
        p, f = z["positions"][::3], z["faces"]
    out = {}
    for name, block in (("shot_a", p[:20]), ("shot_b", p[20:])):
        out[name] = str(tmp / f"{name}.npz")
        np.savez(out[name], positions=block, faces=f)
    gp, gf = flag_sequence(frames=24, n=9)
    out["grid"] = str(tmp / "grid.npz")
    np.savez(out["grid"], positions=gp, faces=gf)
    bad = p[:8].copy()
    bad[3, 5, 0] = np.nan
    out["nan"] = str(tmp / "nan.npz")
    np.savez(out["nan"], positions=bad, faces=f)
    out["vtu"] = str(tmp / "broken.vtu")  # meshio calls sys.exit on this one
    Path(out["vtu"]).write_text('<VTKFile type="UnstructuredGrid"><garbage')
    return out


@pytest.fixture(scope="module")
def grid_model(caches, tmp_path_factory) -> str:
    """A given model for the grid topology (its streams must be bit-identical)."""
    from vcm.formats import read_sequence
    from vcm.models.config import ModelConfig
    from vcm.models.training import train

    seq = read_sequence(caches["grid"])
    bundle = train(seq.positions, seq.topology, ModelConfig.from_dict(LIGHT), epochs=1,
                   progress=False)
    path = str(tmp_path_factory.mktemp("models") / "grid.vcmm")
    bundle.save(path)
    return path


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def test_local_cluster_gives_the_in_process_archive(caches, grid_model, tmp_path: Path) -> None:
    import torch

    from vcm.models.bundle import ModelBundle

    srcs = [caches["shot_a"], caches["shot_b"], caches["grid"]]
    opts = dict(models=[grid_model], epochs=2, config=LIGHT, model_kind="ae")
    # The same torch threads here as on the workers, so that seeded training does the same
    # arithmetic.
    threads = torch.get_num_threads()
    torch.set_num_threads(worker_threads(2))
    try:
        local = archive(srcs, tmp_path / "local", **opts)
    finally:
        torch.set_num_threads(threads)
    lines: list[str] = []
    dist = archive(srcs, tmp_path / "dask", workers=2, log=lines.append, **opts)
    assert not local.failed and not dist.failed, (local.failed, dist.failed)
    assert any("local cluster of 2 worker" in m for m in lines), lines
    assert any(m.startswith("[3 done, 0 failed, 0 left;") for m in lines), lines
    a, b = manifest(tmp_path / "local"), manifest(tmp_path / "dask")
    # The trained bundle records its training time, so its hash (and the file name, and the
    # model hash inside the streams) differs; its decoder network must not.
    ea, eb = ({e["name"]: e for e in m["entries"]}["shot_a"] for m in (a, b))
    topo = ea["topology_hash"]
    ma = ModelBundle.load(tmp_path / "local" / ea["model"])
    mb = ModelBundle.load(tmp_path / "dask" / eb["model"])
    assert ma.section("decoder") == mb.section("decoder")
    assert len(local.trained) == len(dist.trained) == 1 and a["failed"] == b["failed"] == []

    # Seeded training for fixed epochs records no wall-clock figures: the same model bytes,
    # so the same model hash, and bit-identical streams for every cache.
    assert ma.decoder_hash == mb.decoder_hash and ea["model"] == eb["model"]

    def comparable(e: dict) -> dict:
        return {k: v for k, v in e.items() if k not in ("seconds", "verify_seconds")}

    assert [comparable(e) for e in a["entries"]] == [comparable(e) for e in b["entries"]]
    for x, y in zip(a["entries"], b["entries"], strict=True):
        sa = (tmp_path / "local" / x["stream"]).read_bytes()
        sb = (tmp_path / "dask" / y["stream"]).read_bytes()
        assert sa == sb, x["name"]
        if x["topology_hash"] != topo:
            assert x["model"] == y["model"] == grid_model
    # Only the decoder stays in the archive; the encoder kept for a crash is gone.
    assert [p.name for p in (tmp_path / "dask" / "models").iterdir()] == [Path(eb["model"]).name]


def _killer(marker: str):
    """A worker plugin that SIGKILLs its worker the first time a compress task starts there
    (``marker`` records which task, so the restarted worker lets the retry run)."""
    from distributed import WorkerPlugin

    class KillFirstCompress(WorkerPlugin):
        def transition(self, key, start, finish, **kwargs):
            if finish == "executing" and "vcm-compress" in str(key):
                with open(marker + ".log", "a") as f:
                    f.write(f"{key}\n")
                if not os.path.exists(marker):
                    Path(marker).write_text(str(key))
                    os.kill(os.getpid(), signal.SIGKILL)

    return KillFirstCompress()


def test_killed_worker_is_retried_and_broken_caches_fail_alone(caches, grid_model,
                                                              tmp_path: Path) -> None:
    import dask
    from distributed import Client, LocalCluster

    from vcm.formats import read_sequence
    from vcm.models.config import ModelConfig
    from vcm.models.training import train

    seq = read_sequence(caches["shot_a"])
    shot_model = str(tmp_path / "shot.vcmm")
    train(seq.positions, seq.topology, ModelConfig.from_dict(LIGHT), epochs=1,
          progress=False).save(shot_model)
    marker = str(tmp_path / "killed")
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               dashboard_address=None)
    try:
        with Client(cluster) as client:
            client.register_plugin(_killer(marker))
            srcs = [caches[k] for k in ("shot_a", "vtu", "shot_b", "nan", "grid")]
            res = archive(srcs, tmp_path / "out", scheduler=cluster.scheduler_address,
                          models=[grid_model, shot_model])
    finally:
        cluster.close()
    killed = Path(marker).read_text()
    started = Path(marker + ".log").read_text().split()
    assert started.count(killed) == 2, started  # killed once, then run again elsewhere
    failed = dict(res.failed)
    assert set(failed) == {caches["vtu"], caches["nan"]}, failed
    assert "broken.vtu" in failed[caches["vtu"]] and "NaN" in failed[caches["nan"]], failed
    assert not any("\n" in reason for reason in failed.values()), failed
    m = manifest(tmp_path / "out")
    assert sorted(e["name"] for e in m["entries"]) == ["grid", "shot_a", "shot_b"]
    assert sorted(f["source"] for f in m["failed"]) == sorted([caches["vtu"], caches["nan"]])
    for e in m["entries"]:
        assert e["max_error"] <= e["max_error_bound"] * (1 + 1e-6)
        assert (tmp_path / "out" / e["stream"]).stat().st_size == e["stream_bytes"]
    assert not list((tmp_path / "out").glob(".*partial"))


def test_workers_that_cannot_see_the_files_are_named(tmp_path: Path) -> None:
    from vcm.archive.tasks import probe_worker

    (tmp_path / "models").mkdir()
    (tmp_path / ".token").write_text("abc")
    assert probe_worker([str(tmp_path / ".token")], str(tmp_path), ".token", "abc") == []
    problems = probe_worker([str(tmp_path / "missing.npz"), str(tmp_path / "gone.npz")],
                            str(tmp_path), ".token", "xyz")
    assert problems[0] == f"cannot read {tmp_path / 'missing.npz'} (and 1 more)"
    assert "another folder" in problems[1] and len(problems) == 2, problems
