"""Ablations of the learned model at a fixed training-time budget (unseen-pose split).

Each variant trains with ``vcm.models.train`` on the first 80 % of a shared sequence's frames
(default: dance) for ``--time-budget`` seconds, one torch thread, in its own subprocess (so
variants can run two at a time and see the same machine load), and is tested on the last 20 %.
Reported: test error, error on its training frames, epochs/steps reached, latent values, and
PCA with as many components as the model has latent values, fit on the same training frames.
Errors are mean per-vertex Euclidean distance as % of the bounding-box diagonal.

Variants (``--variants a,b,...``; ``--list`` prints them):

- ``default``: today's defaults (M = 8, 12 neighbours nearest on the template, block validation).
- ``M8``, ``M17``, ``M27``: basis size (the paper's table uses 17 and 27).
- ``cap-full``, ``cap-index``, ``cap-distance``, ``cap-hops``: neighbour cap: full r-ring /
  first 12 by hops and vertex index (the old cap) / 12 nearest on the template / rings first,
  nearest on the template within the ring the cap cuts.
- ``val-random``: validation on a seeded random 10 % instead of the last 10 % of the frames.
- ``no-residual``, ``avg-pool``: no residual path / the residual as a plain neighbourhood
  average instead of learned densities; ``M17-nores``, ``M27-nores``: both changes.
- ``legacy-path``: the pre-CSR training path (index_select + bmm), same network: what the
  speed-up buys at a fixed budget.

Not implemented as variants (the architecture has no switch for them yet): stride-1 vcConv
followed by vdPool, a normalised basis, max pooling in the residual.

    python benchmarks/bench_ablation.py --variants default,cap-index --time-budget 180 --parallel 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _data import load_sequence  # noqa: E402

#: name -> (ModelConfig overrides, train() keyword overrides, description)
VARIANTS: dict[str, tuple[dict, dict, str]] = {
    "default": ({}, {}, "defaults"),
    "pure": ({"linear_path": False}, {}, "the paper's pure network (no linear path)"),
    "M8": ({"basis_size": 8}, {}, "M = 8"),
    "M17": ({"basis_size": 17}, {}, "M = 17"),
    "M27": ({"basis_size": 27}, {}, "M = 27"),
    "cap-full": ({"max_neighbors": None}, {}, "full r-ring"),
    "cap-index": ({"neighbor_order": "index"}, {}, "12 by hops + index (old)"),
    "cap-distance": ({"neighbor_order": "distance"}, {}, "12 nearest on template"),
    "cap-hops": ({"neighbor_order": "hops"}, {}, "12: rings first, nearest within a ring"),
    "val-random": ({}, {"val_split": "random"}, "random 10 % validation"),
    "no-residual": ({"residual": "none"}, {}, "no residual path"),
    "avg-pool": ({"residual": "mean"}, {}, "residual: plain average (no learned density)"),
    "M17-nores": ({"basis_size": 17, "residual": "none"}, {}, "M = 17, no residual path"),
    "M27-nores": ({"basis_size": 27, "residual": "none"}, {}, "M = 27, no residual path"),
    "legacy-path": ({}, {"legacy_path": True}, "index_select + bmm training path"),
    "pca-start": ({"linear_path": True}, {}, "linear path from the PCA, gated conv correction"),
    "pca-start-M17-nores": ({"linear_path": True, "basis_size": 17, "residual": "none"}, {},
                            "PCA start, M = 17, no residual path"),
}


def error_percent(pred: np.ndarray, gt: np.ndarray) -> float:
    diag = np.linalg.norm(gt.max(1).astype(np.float64) - gt.min(1), axis=1)
    err = np.linalg.norm(pred.astype(np.float64) - gt, axis=2).mean(1)
    return float((err / diag).mean() * 100)


def pca_error(p: np.ndarray, tr: np.ndarray, te: np.ndarray, k: int) -> float:
    x = p[tr].reshape(len(tr), -1).astype(np.float64)
    mu = x.mean(0)
    _, _, vt = np.linalg.svd(x - mu, full_matrices=False)
    v = vt[:k]
    y = p[te].reshape(len(te), -1) - mu
    return error_percent(((y @ v.T) @ v + mu).reshape(len(te), -1, 3), p[te])


def run_variant(name: str, data: str, budget: float | None, seed: int, npz: str | None = None,
                epochs: int | None = None) -> dict:
    import torch

    torch.set_num_threads(1)
    from vcm.formats import Topology
    from vcm.models import training
    from vcm.models.config import ModelConfig
    from vcm.models.normalisation import GLOBAL_VALUES

    cfg_over, kw, desc = VARIANTS[name]
    kw = dict(kw)
    legacy = kw.pop("legacy_path", False)
    if npz:  # a cache of the same sequence (positions, faces), to skip parsing the tarball
        d = np.load(npz)
        p, faces = d["positions"].astype(np.float32), d["faces"]
    else:
        p, faces = load_sequence(data)
    topo = Topology(p.shape[1], "triangle", faces)
    n = int(0.8 * len(p))
    tr, te = np.arange(n), np.arange(n, len(p))
    cfg = ModelConfig(**cfg_over)
    if legacy:
        from bench_training import use_legacy_path

        build = training.build_model

        def legacy_build(*a, **k):
            m = build(*a, **k)
            use_legacy_path(m)
            return m
        training.build_model = legacy_build
    t0 = time.perf_counter()
    bundle = training.train(p[tr], topo, cfg, time_budget=budget, epochs=epochs,
                            progress=False, seed=seed, **kw)
    wall = time.perf_counter() - t0
    rec = bundle.metadata["training"]
    n_lat = int(bundle.n_latent_vertices) * int(bundle.latent_shape[1]) + GLOBAL_VALUES[
        cfg.normalisation]
    test = error_percent(bundle.decode(bundle.encode(p[te])), p[te])
    train_err = error_percent(bundle.decode(bundle.encode(p[tr])), p[tr])
    return {"variant": name, "description": desc, "data": data, "budget_s": budget,
            "epoch_budget": epochs,
            "wall_s": round(wall, 1), "epochs": rec["epochs"], "steps": rec["steps"],
            "best_epoch": rec["best_epoch"], "val_split": rec.get("val_split"),
            "val_error_percent": rec["val_error_percent_bbox"], "test_percent": test,
            "train_percent": train_err, "latent_values": n_lat,
            "pca_same_values_percent": pca_error(p, tr, te, n_lat),
            "parameters": rec["parameters"], "basis_size": rec["basis_size"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="dance")
    ap.add_argument("--variants", default="default")
    ap.add_argument("--time-budget", type=float, default=None,
                    help="seconds per variant (default 180 unless --epochs is given)")
    ap.add_argument("--epochs", type=int, default=None,
                    help="a fixed epoch count instead: compares variants at equal optimiser "
                         "steps, independent of the machine's load")
    ap.add_argument("--parallel", type=int, default=1, help="variants run at once (1 thread each)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--npz", default=None, help="NPZ cache (positions, faces) of --data")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.list:
        for k, (_, _, d) in VARIANTS.items():
            print(f"{k:14s} {d}")
        return
    if args.one:
        print("RESULT " + json.dumps(run_variant(args.one, args.data, args.time_budget,
                                                 args.seed, args.npz, args.epochs)))
        return
    if args.time_budget is None and args.epochs is None:
        args.time_budget = 180.0
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        sys.exit(f"unknown variants: {', '.join(unknown)} (see --list)")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    pending, running, results = list(names), [], []
    while pending or running:
        while pending and len(running) < args.parallel:
            v = pending.pop(0)
            cmd = [sys.executable, __file__, "--one", v, "--data", args.data,
                   "--seed", str(args.seed)]
            if args.time_budget is not None:
                cmd += ["--time-budget", str(args.time_budget)]
            if args.epochs is not None:
                cmd += ["--epochs", str(args.epochs)]
            if args.npz:
                cmd += ["--npz", args.npz]
            running.append((v, subprocess.Popen(cmd, stdout=subprocess.PIPE,
                                                stderr=subprocess.PIPE, text=True, env=env)))
        v, proc = running.pop(0)
        out, err = proc.communicate()
        line = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not line:
            print(f"{v}: failed\n{err[-2000:]}", flush=True)
            continue
        r = json.loads(line[0][7:])
        results.append(r)
        print(json.dumps(r), flush=True)
    budget = (f"{args.epochs} epochs" if args.epochs is not None
              else f"{args.time_budget:.0f} s budget")
    print(f"\n{args.data}, train first 80 % / test last 20 %, {budget}, "
          f"1 torch thread per variant, {args.parallel} at a time")
    print("| variant | epochs | steps | wall s | test % | train % | latent values | "
          "PCA same values % |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['variant']} ({r['description']}) | {r['epochs']} | {r['steps']} | "
              f"{r['wall_s']:.0f} | "
              f"{r['test_percent']:.3f} | {r['train_percent']:.3f} | {r['latent_values']} | "
              f"{r['pca_same_values_percent']:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
