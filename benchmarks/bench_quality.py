"""Autoencoder vs PCA-64 reconstruction quality on a shared sequence (default: dance).

Splits: ``unseen`` trains on the first 80 % of frames and tests on the last 20 % (poses not
seen in training); ``random`` uses a seeded random 80/20 split. PCA (64 components) is fit on
the same training frames. Errors: mean per-vertex Euclidean distance as % of the bounding-box
diagonal (mean over test frames of each frame's diagonal).

    python benchmarks/bench_quality.py --split unseen --time-budget 480 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _data import load_sequence  # noqa: E402


def split(t: int, kind: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    n = int(0.8 * t)
    if kind == "unseen":
        return np.arange(n), np.arange(n, t)
    perm = np.random.default_rng(seed).permutation(t)
    return np.sort(perm[:n]), np.sort(perm[n:])


def error_percent(pred: np.ndarray, gt: np.ndarray) -> float:
    diag = np.linalg.norm(gt.max(1).astype(np.float64) - gt.min(1), axis=1)
    err = np.linalg.norm(pred.astype(np.float64) - gt, axis=2).mean(1)
    return float((err / diag).mean() * 100)


def pca_error(p: np.ndarray, tr: np.ndarray, te: np.ndarray, k: int = 64) -> float:
    x = p[tr].reshape(len(tr), -1).astype(np.float64)
    mu = x.mean(0)
    _, _, vt = np.linalg.svd(x - mu, full_matrices=False)
    v = vt[:k]
    y = p[te].reshape(len(te), -1) - mu
    rec = (y @ v.T) @ v + mu
    return error_percent(rec.reshape(len(te), -1, 3), p[te])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="dance")
    ap.add_argument("--split", choices=["unseen", "random"], default="unseen")
    ap.add_argument("--time-budget", type=float, default=None)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--schedule", default="cosine")
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--config", default=None, help="ModelConfig as JSON (overrides defaults)")
    ap.add_argument("--laplacian-weight", type=float, default=0.0)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--mixup", type=float, default=0.5)
    ap.add_argument("--float16", action="store_true", help="also measure a float16 bundle")
    ap.add_argument("--json", default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import torch

    from vcm.formats import Topology
    from vcm.models.config import ModelConfig
    from vcm.models.training import Trainer

    torch.set_num_threads(len(os.sched_getaffinity(0)))
    p, faces = load_sequence(args.data)
    topo = Topology(p.shape[1], "triangle", faces)
    tr_idx, te_idx = split(len(p), args.split, args.seed)
    out: dict = {"data": args.data, "split": args.split, "frames": int(len(p)),
                 "vertices": int(p.shape[1]), "train_frames": int(len(tr_idx)),
                 "test_frames": int(len(te_idx))}
    out["pca64_percent"] = pca_error(p, tr_idx, te_idx, 64)
    print(f"PCA-64: {out['pca64_percent']:.4f}%", flush=True)

    cfg = ModelConfig.from_json(args.config) if args.config else ModelConfig()
    t0 = time.perf_counter()
    trainer = Trainer(p[tr_idx], topo, cfg, lr=args.lr, schedule=args.schedule,
                      batch_size=args.batch_size, laplacian_weight=args.laplacian_weight,
                      mixup=args.mixup, seed=args.seed, log=print)
    trainer.fit(args.epochs, args.time_budget, progress=False)
    train_s = time.perf_counter() - t0
    bundle = trainer.bundle()
    rec = bundle.decode(bundle.encode(p[te_idx]))
    lat_rows, lat_c = bundle.latent_shape
    # Values that carry information: the vertex rows plus the used entries of the global row.
    values = bundle.n_latent_vertices * lat_c + bundle.normalisation.global_values
    out.update({
        "ae_percent": error_percent(rec, p[te_idx]),
        "ae_train_percent": error_percent(bundle.decode(bundle.encode(p[tr_idx])), p[tr_idx]),
        "latent_shape": [lat_rows, lat_c], "latent_values": values,
        "parameters": trainer.model.n_parameters(), "bundle_bytes": len(bundle.to_bytes()),
        "decoder_only_bytes": len(bundle.decoder_only_bytes()),
        "train_seconds": round(train_s, 1), "epochs": trainer.epoch, "steps": trainer.step,
        "best_epoch": trainer.best_epoch,
        "val_percent": trainer.percent(trainer.best_val),
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "config": cfg.to_dict(), "schedule": args.schedule, "lr": trainer.lr,
        "mixup": args.mixup, "laplacian_weight": args.laplacian_weight,
        "vertex_counts": trainer.hierarchy.vertex_counts,
        "history": [[r[0], round(r[1], 1), trainer.percent(r[4])] for r in trainer.history.rows],
    })
    if args.float16:
        from vcm.models.bundle import ModelBundle

        b16 = trainer.bundle(float16=True)
        with tempfile.TemporaryDirectory() as d:
            b16.save(os.path.join(d, "m.vcmm"))
            b16 = ModelBundle.load(os.path.join(d, "m.vcmm"))
        rec16 = b16.decode(b16.encode(p[te_idx]))
        out["float16_bundle_bytes"] = len(b16.to_bytes())
        out["float16_ae_percent"] = error_percent(rec16, p[te_idx])
        out["float16_vs_float32_percent"] = error_percent(rec16, rec)
    summary = {k: v for k, v in out.items() if k not in ("history", "config")}
    print(json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
