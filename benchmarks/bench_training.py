"""Training and inference speed of the autoencoder layers on this machine.

Cases (each in its own subprocess so peak memory is per case):

- ``sidebyside``: the default network on samba (9,971 vertices), batch 16, trained with the
  sparse (CSR) aggregation (today's training path) and with the previous index_select + bmm
  path, steps interleaved in one process so both see the same machine load; prints steps/s
  of each, the ratio, and a profile table (top operators by self CPU time) of each.
- ``step``: one forward+backward+Adam step, batch 16, on a ~10k-vertex mesh (samba, 9,971
  vertices; a synthetic grid when the shared data is absent), default config; also the same
  network with the paper prototype's formulation (one padded table, ``W`` built by einsum,
  einsum contraction) for a same-machine comparison with the paper's 1.7 s.
- ``large``: batch 4 forward+backward on a 150k-vertex synthetic grid (peak memory).
- ``decode``: onnxruntime decoder frames/s on the 10k mesh (chunks of 64 frames).

    python benchmarks/bench_training.py [--json out.json] [--threads N]
    python benchmarks/bench_training.py --only sidebyside --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tarfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _data import DATA, _parse_obj  # noqa: E402


def grid_faces(nx: int, ny: int) -> np.ndarray:
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)]).astype(np.int32)


def mesh_10k() -> tuple[np.ndarray, np.ndarray, str]:
    tar = DATA / "samba" / "frames.tar.xz"
    if tar.exists():
        with tarfile.open(tar, "r:xz") as tf:
            for m in tf:
                if m.isfile() and re.search(r"\d+\.obj$", m.name):
                    v, f = _parse_obj(tf.extractfile(m).read().decode())
                    return v, np.asarray(f, np.int32), "samba (9,971 vertices)"
    u, v = np.meshgrid(np.linspace(0, 1, 100), np.linspace(0, 1, 100))
    pos = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1).astype(np.float32)
    return pos, grid_faces(100, 100), "grid 100x100"


def naive_forward(ae, x):
    """The paper prototype's formulation: full padding, einsum for W and for the contraction."""
    import torch

    def conv(c, h):
        a = c.alpha_dense()
        w = torch.einsum("nkm,mio->nkio", a, c.basis)
        idx = torch.zeros(c.n_out, c.k, dtype=torch.long)
        for g in range(c.n_groups):
            rows = c._buf("rows", g)
            idx[rows, :c.widths[g]] = c._buf("index", g).view(len(rows), -1).long()
        xg = h[idx]                                           # [N, K, B, I]
        return torch.einsum("nkbi,nkio->nbo", xg, w) + c.bias

    def res(r, h):
        p = r.pool
        idx = torch.zeros(p.n_out, p.k, dtype=torch.long)
        for g in range(p.n_groups):
            rows = p._buf("rows", g)
            idx[rows, :p.widths[g]] = p._buf("index", g).view(len(rows), -1).long()
        y = torch.einsum("nk,nkbc->nbc", p.density_dense(), h[idx])
        return y if r.c is None else y @ r.c

    h = x.transpose(0, 1)
    for blocks in (ae.encoder_blocks, ae.decoder_blocks):
        for b in blocks:
            h = b.act(conv(b.conv, h)) + res(b.res, h)
    return h.transpose(0, 1)


def use_legacy_path(ae) -> None:
    """Switch a model to the pre-CSR training path: index_select + bmm per width group, with
    the contraction order the old cost model picked."""
    from vcm.models.vc_conv import ORDERS, VCConv
    from vcm.models.vd_pool import VDPool

    for m in ae.modules():
        if isinstance(m, VCConv):
            m.order = m.cheapest(training=True, orders=ORDERS)
        if isinstance(m, VDPool):
            m.use_csr = False


def _profile_rows(step, n: int = 3, top: int = 8) -> list[tuple[str, float, float]]:
    """``(op, self ms per step, % of self time)`` of the ``top`` operators over ``n`` steps."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(n):
            step()
    ev = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in ev)
    ev.sort(key=lambda e: -e.self_cpu_time_total)
    return [(e.key, e.self_cpu_time_total / 1000 / n, 100 * e.self_cpu_time_total / total)
            for e in ev[:top]]


def case_sidebyside(batch: int, rounds: int) -> dict:
    """Old vs new training path on the same network and weights, steps interleaved."""
    import torch

    from vcm.formats import Topology
    from vcm.models.config import ModelConfig
    from vcm.models.training import build_model, build_model_hierarchy

    pos, faces, name = mesh_10k()
    topo = Topology(len(pos), "triangle", faces)
    cfg = ModelConfig()
    h = build_model_hierarchy(topo, cfg, pos)
    models = {}
    for kind in ("new", "old"):
        torch.manual_seed(0)
        ae = build_model(h, cfg, pos)
        if kind == "old":
            use_legacy_path(ae)
        models[kind] = (ae, torch.optim.Adam(ae.parameters(), 1e-3))
    x = torch.randn(batch, len(pos), 3)

    def stepper(kind):
        ae, opt = models[kind]

        def step():
            y = ae(x)
            loss = (y - x).abs().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            return float(loss)
        return step

    steps = {k: stepper(k) for k in models}
    with torch.no_grad():  # same weights, same function: outputs agree
        diff = float((models["new"][0](x) - models["old"][0](x)).abs().max())
    for k in steps:
        steps[k]()
    times: dict[str, list[float]] = {k: [] for k in steps}
    for _ in range(rounds):
        for k in ("old", "new"):
            t0 = time.perf_counter()
            steps[k]()
            times[k].append(time.perf_counter() - t0)
    sec = {k: float(np.median(v)) for k, v in times.items()}
    return {"mesh": name, "batch": batch, "threads": torch.get_num_threads(),
            "rounds": rounds, "old_seconds_per_step": sec["old"],
            "new_seconds_per_step": sec["new"], "old_steps_per_s": 1 / sec["old"],
            "new_steps_per_s": 1 / sec["new"], "speedup": sec["old"] / sec["new"],
            "max_output_difference": diff,
            "orders": [m.order for m in models["new"][0].modules() if hasattr(m, "order")],
            "profile_old": _profile_rows(steps["old"]), "profile_new": _profile_rows(steps["new"])}


def print_sidebyside(r: dict) -> None:
    print(f"\n{r['mesh']}, batch {r['batch']}, {r['threads']} thread(s), median of "
          f"{r['rounds']} interleaved steps")
    print("| path | s/step | steps/s |\n|---|---|---|")
    print(f"| old (index_select + bmm) | {r['old_seconds_per_step']:.3f} | "
          f"{r['old_steps_per_s']:.2f} |")
    print(f"| new (CSR sparse products) | {r['new_seconds_per_step']:.3f} | "
          f"{r['new_steps_per_s']:.2f} |")
    print(f"speed-up {r['speedup']:.2f}x; max |new - old| output {r['max_output_difference']:.2e}")
    for kind in ("old", "new"):
        print(f"\nprofile, {kind} path (self CPU per step)\n| op | ms | % |\n|---|---|---|")
        for op, ms, pct in r[f"profile_{kind}"]:
            print(f"| {op} | {ms:.1f} | {pct:.0f} |")


def case_step(naive: bool, batch: int, large: bool) -> dict:
    import torch

    from vcm.formats import Topology
    from vcm.models.config import ModelConfig
    from vcm.models.training import build_model, build_model_hierarchy

    if large:
        pos = None
        faces = grid_faces(388, 388)
        n = 388 * 388
        name = "grid 388x388 (150,544 vertices)"
    else:
        pos, faces, name = mesh_10k()
        n = len(pos)
    topo = Topology(n, "triangle", faces)
    cfg = ModelConfig()
    t0 = time.perf_counter()
    h = build_model_hierarchy(topo, cfg, pos)
    torch.manual_seed(0)
    ae = build_model(h, cfg)
    setup = time.perf_counter() - t0
    opt = torch.optim.Adam(ae.parameters(), 1e-3)
    x = torch.randn(batch, n, 3)
    times = []
    for _ in range(2 if large else 6):
        t0 = time.perf_counter()
        y = naive_forward(ae, x) if naive else ae(x)
        loss = (y - x).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return {"mesh": name, "vertices": n, "batch": batch, "naive_einsum": naive,
            "seconds_per_step": float(np.median(times[1:])), "setup_seconds": setup,
            "parameters": ae.n_parameters(), "vertex_counts": h.vertex_counts,
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def case_decode() -> dict:
    import torch

    from vcm.formats import Topology
    from vcm.models.config import ModelConfig
    from vcm.models.export import export_decoder
    from vcm.models.inference import make_session, run_chunked
    from vcm.models.training import build_model, build_model_hierarchy

    pos, faces, name = mesh_10k()
    topo = Topology(len(pos), "triangle", faces)
    cfg = ModelConfig()
    torch.manual_seed(0)
    ae = build_model(build_model_hierarchy(topo, cfg, pos), cfg)
    dec = export_decoder(ae)
    sess = make_session(dec)
    z = np.random.default_rng(0).standard_normal((256, ae.n_latent, 9)).astype(np.float32)
    run_chunked(sess, z[:64])
    t0 = time.perf_counter()
    run_chunked(sess, z, 64)
    dt = time.perf_counter() - t0
    return {"mesh": name, "frames": len(z), "chunk": 64, "decoder_fps": len(z) / dt,
            "decoder_onnx_bytes": len(dec),
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--skip-naive", action="store_true")
    ap.add_argument("--only", default=None,
                    help="run one case, e.g. step:naive:16:small or sidebyside")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads per case (default: all cores)")
    ap.add_argument("--rounds", type=int, default=8, help="interleaved steps (sidebyside)")
    args = ap.parse_args()
    if args.case:
        import torch

        torch.set_num_threads(args.threads or len(os.sched_getaffinity(0)))
        kind, *rest = args.case.split(":")
        if kind == "sidebyside":
            out = case_sidebyside(16, args.rounds)
        elif kind == "step":
            out = case_step(rest[0] == "naive", int(rest[1]), rest[2] == "large")
        else:
            out = case_decode()
        print("RESULT " + json.dumps(out))
        return
    cases = ["sidebyside", "step:fast:16:small"]
    if not args.skip_naive:
        cases.append("step:naive:16:small")
    if not args.skip_large:
        cases.append("step:fast:4:large")
    cases.append("decode")
    if args.only:
        cases = [args.only]
    results = []
    for c in cases:
        cmd = [sys.executable, __file__, "--case", c, "--rounds", str(args.rounds)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
        if res.returncode or not line:
            print(f"{c}: failed\n{res.stderr[-2000:]}")
            continue
        r = json.loads(line[0][7:])
        r["case"] = c
        results.append(r)
        if c == "sidebyside":
            print_sidebyside(r)
        else:
            print(json.dumps(r), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
