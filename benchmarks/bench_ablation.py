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
from _data import DATA, load_sequence  # noqa: E402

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


def load_data(data: str, npz: str | None = None):
    """``(positions [T, V, 3] float32, Topology)`` of a shared set (or of an NPZ cache of it:
    ``positions`` with ``faces`` or ``tets``)."""
    from vcm.formats import Topology

    if npz or data.startswith("warp-softbody"):
        d = np.load(npz or str(sorted((DATA / data).glob("*.npz"))[0]))
        cells = d["tets"] if "tets" in d.files else d["faces"]
        kind = "tetra" if "tets" in d.files else "triangle"
        return d["positions"].astype(np.float32), Topology(d["positions"].shape[1], kind, cells)
    p, faces = load_sequence(data)
    return p, Topology(p.shape[1], "triangle", faces)


def run_variant(name: str, data: str, budget: float | None, seed: int, npz: str | None = None,
                epochs: int | None = None) -> dict:
    import torch

    torch.set_num_threads(1)
    from vcm.models import training
    from vcm.models.config import ModelConfig
    from vcm.models.normalisation import GLOBAL_VALUES

    cfg_over, kw, desc = VARIANTS[name]
    kw = dict(kw)
    legacy = kw.pop("legacy_path", False)
    p, topo = load_data(data, npz)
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
        bundle.normalisation.scheme]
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


def network_error_percent(trainer, positions: np.ndarray) -> float:
    """% error of the trainer's current network on ``positions`` (normalised with its own
    normalisation, as a bundle would; frames it may never have seen)."""
    import torch

    x, g = trainer.norm.forward(positions, trainer.config.latent_channels)
    trainer.model.eval()
    with torch.no_grad():
        y = trainer.model(torch.from_numpy(x).to(trainer.device)).cpu().numpy()
    trainer.model.train()
    return error_percent(trainer.norm.inverse(y, g if trainer.norm.has_global_row else None), positions)


def run_curves(data: str, budget: float, seed: int, png: str | None, open_gate: bool = False,
               target: str = "in_sample") -> dict:
    """Learning curves of the gated correction against its linear start: per epoch the error on
    the training frames, the validation block and the unseen last 20 %. ``open_gate``: the
    decoder gate starts at 1 with a zeroed last layer; ``target``: what the correction is
    trained against (``TrainSettings.correction_target``)."""
    import torch

    torch.set_num_threads(1)
    from vcm.models.config import ModelConfig
    from vcm.models.normalisation import GLOBAL_VALUES
    from vcm.models.training import Trainer

    p, topo = load_data(data)
    n = int(0.8 * len(p))
    tr, te = np.arange(n), np.arange(n, len(p))
    trainer = Trainer(p[tr], topo, ModelConfig(), seed=seed, open_gate=open_gate,
                      correction_target=target)
    sub = tr[:: max(1, len(tr) // 40)]  # training-frame error on at most ~40 frames
    rows = [(0, network_error_percent(trainer, p[sub]), trainer.percent(trainer.evaluate()),
             network_error_percent(trainer, p[te]))]

    def record(t) -> None:
        rows.append((t.epoch, network_error_percent(t, p[sub]), t.percent(t.history.rows[-1][4]),
                     network_error_percent(t, p[te])))

    t0 = time.perf_counter()
    trainer.fit(time_budget=budget, progress=False, callback=record)
    wall = time.perf_counter() - t0
    k = trainer.hierarchy.vertex_counts[-1] * trainer.config.latent_channels + GLOBAL_VALUES[
        trainer.config.normalisation]
    best = min(rows[1:], key=lambda r: r[2]) if len(rows) > 1 else rows[0]
    out = {"data": data, "budget_s": budget, "open_gate": open_gate, "target": target,
           "load_average": os.getloadavg()[0], "wall_s": round(wall, 1),
           "epochs": trainer.epoch,
           "normalisation": trainer.config.normalisation,
           "linear_start_val_errors_percent": {s: trainer.percent(e) for s, e in
                                               trainer.linear_start_errors.items()},
           "start_unseen_percent": rows[0][3], "start_train_percent": rows[0][1],
           "best_val_epoch": trainer.best_epoch, "kept_unseen_percent": rows[trainer.best_epoch][3]
           if trainer.best_epoch < len(rows) else None,
           "best_val_row_unseen_percent": best[3], "lowest_unseen_percent": min(r[3] for r in rows),
           "pca_same_values_percent": pca_error(p, tr, te, k), "latent_values": k, "curve": rows}
    out["correction_gain_percent"] = 100 * (1 - out["kept_unseen_percent"] / out["start_unseen_percent"])
    if png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        e = [r[0] for r in rows]
        fig, ax = plt.subplots(figsize=(6, 3.6))
        ax.plot(e, [r[1] for r in rows], label="correction, training frames", color="C0")
        ax.plot(e, [r[3] for r in rows], label="correction, unseen last 20 %", color="C3")
        ax.plot(e, [r[2] for r in rows], label="correction, validation block", color="C1", lw=0.8)
        ax.axhline(rows[0][1], color="C0", ls="--", lw=0.8, label="linear start, training frames")
        ax.axhline(rows[0][3], color="C3", ls="--", lw=0.8, label="linear start, unseen")
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel("mean error, % of bbox diagonal")
        ax.set_title(f"{data}: {trainer.config.normalisation} start, {budget:.0f} s, kept epoch "
                     f"{trainer.best_epoch}" + (", gate open" if open_gate else "")
                     + (", out-of-fold target" if target == "out_of_fold" else ""), fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(png, dpi=110)
    return out


def run_study(data: str, folds: int = 6) -> dict:
    """Numpy study (no training): can anything at equal latent values beat the linear start on
    the unseen last 20 %? The start (aligned PCA-K of the trainer's training frames) against
    (a) a correction that reads only the code, fitted to out-of-fold residuals (what the start
    leaves on frames it did not see): linear ridge and RBF kernel ridge, the regression a small
    network can at best approach with ~100 samples; (b) latent values of the correction's own
    at equal total: regional PCA (one PCA per latent region, components by energy) and
    piecewise-rigid regions (6 values per region: rotation, shift, blended per vertex, plus a
    PCA of the unskinned offsets with the remaining values; regions of the first 2, 3, 4, 6 or
    all latent vertices, three blend widths, the one kept chosen on the validation block).
    % of the bbox diagonal; val = the trainer's validation block."""
    from vcm.models.config import ModelConfig
    from vcm.models.normalisation import Normalisation
    from vcm.models.out_of_fold import out_of_fold_reconstruction
    from vcm.models.piecewise_rigid import PiecewiseRigid, region_weights
    from vcm.models.regions import latent_regions
    from vcm.models.training import build_model_hierarchy

    p64, topo = load_data(data)
    p = p64.astype(np.float64)
    t_all, v = p.shape[:2]
    n = int(0.8 * t_all)
    n_val = int(round(0.1 * n))
    tri, vai, te = np.arange(n - n_val), np.arange(n - n_val, n), np.arange(n, t_all)
    hier = build_model_hierarchy(topo, ModelConfig(), p64[0])
    k = hier.vertex_counts[-1] * 9
    norm = Normalisation.fit(p[tri], "rigid")
    x, g = norm.forward(p, 9)
    flat = x.reshape(t_all, -1).astype(np.float64)

    def err(rec: np.ndarray, idx: np.ndarray) -> float:
        return error_percent(norm.inverse(rec.reshape(len(idx), v, 3), g[idx]), p[idx])

    def fit_pca(rows: np.ndarray, comps: int) -> tuple[np.ndarray, np.ndarray]:
        mu = rows.mean(0)
        return mu, np.linalg.svd(rows - mu, full_matrices=False)[2][:comps]

    mu, basis = fit_pca(flat[tri], k)

    def start(rows: np.ndarray) -> np.ndarray:
        return ((rows - mu) @ basis.T) @ basis + mu

    out: dict = {"data": data, "latent_values": k + 6, "rows": {}}
    rows = out["rows"]

    def add(name: str, fn) -> None:
        rows[name] = {"val": err(fn(flat[vai]), vai), "unseen": err(fn(flat[te]), te)}

    add("linear start (aligned PCA)", start)
    oof = out_of_fold_reconstruction(x[tri], k, folds).reshape(len(tri), -1).astype(np.float64)
    z_oof, r_oof = (oof - mu) @ basis.T, flat[tri] - oof
    rms = lambda a: float(np.sqrt((a ** 2).mean()))  # noqa: E731
    out["residual_rms"] = {"in_sample": rms(flat[tri] - start(flat[tri])), "out_of_fold": rms(r_oof),
                           "unseen": rms(flat[te] - start(flat[te]))}
    zs = z_oof.std(0) + 1e-12
    zn = z_oof / zs
    for lam in (0.01, 1.0):
        a = np.linalg.solve(zn.T @ zn + lam * len(zn) * np.eye(k), zn.T @ r_oof)
        add(f"out-of-fold ridge on the code, lambda {lam}",
            lambda y, a=a: start(y) + (((y - mu) @ basis.T) / zs) @ a)
    sq = lambda a, b: ((a[:, None, :] - b[None]) ** 2).sum(-1)  # noqa: E731
    med = float(np.median(sq(zn, zn)))
    for gam, lam in ((0.25, 0.01), (1.0, 0.01), (1.0, 1.0)):
        alpha = np.linalg.solve(np.exp(-sq(zn, zn) / (gam * med)) + lam * np.eye(len(zn)), r_oof)
        add(f"out-of-fold RBF kernel ridge, width {gam}, lambda {lam}",
            lambda y, alpha=alpha, gam=gam: start(y) + np.exp(
                -sq(((y - mu) @ basis.T) / zs, zn) / (gam * med)) @ alpha)
    owner = latent_regions(v, topo.edges(), hier.latent_vertices)[0]
    owner = np.where(owner < 0, 0, owner)
    n_reg = len(hier.latent_vertices)
    hard = np.zeros((n_reg, v))
    hard[owner, np.arange(v)] = 1
    w3 = np.repeat(hard, 3, axis=1)
    comps, energy = [], []
    for r in range(n_reg):
        _, sv, vt = np.linalg.svd((flat[tri] - mu) * w3[r], full_matrices=False)
        comps.append(vt)
        energy += [(e, r, j) for j, e in enumerate(sv ** 2)]
    regional = np.stack([comps[r][j] for _, r, j in sorted(energy, reverse=True)[:k]])
    solve = np.linalg.solve(regional @ regional.T + 1e-9 * np.eye(k), regional)
    add(f"regional PCA ({n_reg} regions, same values)", lambda y: ((y - mu) @ solve.T) @ regional + mu)
    aligned = x.astype(np.float64) * norm.scale + norm.template
    grid = {}
    for m in sorted({2, 3, 4, 6, n_reg}):
        if m > n_reg or 6 * m >= k:
            continue
        for width in (0.1, 0.25, 0.5):
            own, w = region_weights(v, topo.edges(), hier.latent_vertices[:m], width)
            model = PiecewiseRigid.fit(aligned[tri], norm.template, own, w, k - 6 * m)
            grid[(m, width)] = {
                name: err((model.decode(model.encode(aligned[idx])) - norm.template) / norm.scale, idx)
                for name, idx in (("val", vai), ("unseen", te))}
    if grid:
        (m, width), row = min(grid.items(), key=lambda kv: kv[1]["val"])
        rows[f"piecewise-rigid regions, chosen on validation ({m} x 6 values + PCA-{k - 6 * m}, "
             f"blend width {width})"] = row
        (m, width), row = min(grid.items(), key=lambda kv: kv[1]["unseen"])
        rows[f"piecewise-rigid regions, best on unseen (hindsight: {m} x 6 + PCA-{k - 6 * m}, "
             f"width {width})"] = row
        out["piecewise_rigid_grid"] = {f"{m}x{wd}": r for (m, wd), r in grid.items()}
        start_row = rows["linear start (aligned PCA)"]
        best = min(grid.values(), key=lambda r: r["val"])
        rows["validation's choice: the start or the piecewise-rigid model above"] = dict(
            best if best["val"] < start_row["val"] else start_row)
    base = rows["linear start (aligned PCA)"]["unseen"]
    for r in rows.values():
        r["gain_percent"] = 100 * (1 - r["unseen"] / base)
    return out


def run_study_cv(data: str, folds: int = 5) -> dict:
    """The start or a piecewise-rigid model (first 3, 6 or all latent vertices as regions, blend
    width 0.1 / 0.25), chosen by blocked cross-validation over the first 80 % of the frames
    (``folds`` contiguous folds) instead of the last block; unseen error of the choice, fitted
    on the trainer's training frames as in :func:`run_study`."""
    from vcm.models.config import ModelConfig
    from vcm.models.normalisation import Normalisation
    from vcm.models.piecewise_rigid import PiecewiseRigid, region_weights
    from vcm.models.training import build_model_hierarchy

    p32, topo = load_data(data)
    p = p32.astype(np.float64)
    t_all, v = p.shape[:2]
    n = int(0.8 * t_all)
    tri, te, first = np.arange(n - int(round(0.1 * n))), np.arange(n, t_all), np.arange(n)
    hier = build_model_hierarchy(topo, ModelConfig(), p32[0])
    k, n_reg = hier.vertex_counts[-1] * 9, len(hier.latent_vertices)
    norm = Normalisation.fit(p[tri], "rigid")
    x, g = norm.forward(p, 9)
    a = x.astype(np.float64) * norm.scale + norm.template

    def err(rec: np.ndarray, idx: np.ndarray) -> float:
        return error_percent(norm.inverse((rec - norm.template) / norm.scale, g[idx]), p[idx])

    def fitted(cfg, idx: np.ndarray):
        if cfg == "start":
            fl = a[idx].reshape(len(idx), -1)
            mu = fl.mean(0)
            b = np.linalg.svd(fl - mu, full_matrices=False)[2][:k]
            return lambda y: (((y.reshape(len(y), -1) - mu) @ b.T) @ b + mu).reshape(y.shape)
        own, w = region_weights(v, topo.edges(), hier.latent_vertices[:cfg[0]], cfg[1])
        model = PiecewiseRigid.fit(a[idx], norm.template, own, w, k - 6 * cfg[0])
        return lambda y: model.decode(model.encode(y))

    cfgs = ["start"] + [(m, w) for m in sorted({3, 6, n_reg}) if m <= n_reg and 6 * m < k
                        for w in (0.1, 0.25)]
    cv = {str(c): float(np.mean([err(fitted(c, np.setdiff1d(first, f))(a[f]), f)
                                 for f in np.array_split(first, folds)])) for c in cfgs}
    best = min(cfgs, key=lambda c: cv[str(c)])
    unseen = {str(c): err(fitted(c, tri)(a[te]), te) for c in dict.fromkeys([best, "start"])}
    return {"data": data, "cv": cv, "chosen": str(best), "unseen": unseen,
            "gain_percent": 100 * (1 - unseen[str(best)] / unseen["start"])}


def run_prigid(data: str, max_rule: bool = False) -> dict:
    """Issue 18.3 with the piecewise-rigid stage in the model (numpy, no network): on the
    trainer's split (first 80 % given to ``train``: its first 90 % fitted, the last 10 % the
    validation block; unseen: the last 20 %), what :func:`vcm.models.piecewise_rigid.choose_start`
    chooses at the default latent values and the unseen mean / max error (% of the bbox
    diagonal) of the linear start (aligned PCA + 6 global values; raw PCA of as many values)
    and of the piecewise-rigid model, both fitted on the training frames and both refitted on
    all 80 % (what ``vcm train`` ships), plus the piecewise-rigid model cut to 512 KiB
    (``max_rule``: the choice's optional max-error rule, as ``choose_start`` takes it)."""
    import time

    from vcm.models.config import ModelConfig
    from vcm.models.normalisation import Normalisation
    from vcm.models.piecewise_rigid import choose_start
    from vcm.models.prigid_bundle import PiecewiseRigidBundle, principal_rows
    from vcm.models.training import build_model_hierarchy

    p32, topo = load_data(data)
    p = p32.astype(np.float64)
    t_all = len(p)
    n = int(0.8 * t_all)
    n_val = int(round(0.1 * n))
    tri, vai, te, first = (np.arange(n - n_val), np.arange(n - n_val, n), np.arange(n, t_all),
                           np.arange(n))
    hier = build_model_hierarchy(topo, ModelConfig(), p32[0])
    values = hier.vertex_counts[-1] * 9 + 6
    t0 = time.process_time()
    ch = choose_start(p32[:n], topo, hier.latent_vertices, tri, vai, values, max_rule=max_rule)
    cpu = time.process_time() - t0

    def errs(rec: np.ndarray) -> dict:
        return {"mean": error_percent(rec, p[te]), "max": max_error_percent(rec, p[te])}

    def linear(fit: np.ndarray, scheme: str) -> dict:
        norm = Normalisation.fit(p[fit], scheme)
        x, g = norm.forward(p, 9)
        flat = x.reshape(t_all, -1).astype(np.float64)
        mu = flat[fit].mean(0)
        basis = principal_rows(flat[fit] - mu, values - norm.global_values)[0]
        rec = ((flat[te] - mu) @ basis.T) @ basis + mu
        return errs(norm.inverse(rec.reshape(len(te), -1, 3).astype(np.float32),
                                 g[te] if norm.has_global_row else None))

    src = np.asarray(hier.latent_vertices[:ch.regions])
    out: dict = {"data": data, "latent_values": values, "choice": ch.to_dict(), "choice_cpu_s": cpu,
                 "regions": ch.regions, "width": ch.width, "rows": {}}
    for tag, fit in (("training frames", tri), ("all 80 %", first)):
        model = PiecewiseRigidBundle.fit(p[fit], topo, src, ch.decay, ch.components,
                                         error=ch.val_errors.get("piecewise-rigid"))
        out["rows"][tag] = {"start (aligned PCA)": linear(fit, "rigid"), "raw PCA": linear(fit, "none"),
                            "piecewise-rigid": errs(model.decode(model.encode(p[te])))}
        if tag == "all 80 %":
            small = model.compact(8, max_decoder_bytes=512 * 1024)
            out["compact"] = {"bytes": len(small.decoder_only_bytes()), "components": small.k,
                              **errs(small.decode(small.encode(p[te])))}
            out["full_bytes"] = len(model.to_bytes())
    for row in out["rows"].values():
        base = row["start (aligned PCA)"]["mean"]
        row["gain_percent"] = 100 * (1 - row["piecewise-rigid"]["mean"] / base)
        row["shipped"] = row["piecewise-rigid" if ch.chosen == "piecewise-rigid" else "start (aligned PCA)"]
    return out


def plot_prigid(results: list[dict], png: str) -> None:
    """Bars: per set, the unseen mean error of the linear start, raw PCA and the
    piecewise-rigid model at equal latent values (fitted on all 80 %), log scale; the chosen
    model marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ("start (aligned PCA)", "raw PCA", "piecewise-rigid")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for ax, tag in zip(axes, ("training frames", "all 80 %"), strict=True):
        for j, name in enumerate(names):
            vals = [r["rows"][tag][name]["mean"] for r in results]
            ax.bar(np.arange(len(results)) + (j - 1) * 0.27, vals, 0.27, label=name)
        for i, r in enumerate(results):
            if r["choice"]["chosen"] == "piecewise-rigid":
                ax.text(i + 0.27, r["rows"][tag]["piecewise-rigid"]["mean"], "*", ha="center")
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(results)), [r["data"] for r in results], fontsize=6, rotation=15)
        ax.set_title(f"fitted on {tag}; unseen last 20 %", fontsize=8)
        ax.set_ylabel("mean error, % bbox diagonal", fontsize=7)
    axes[0].legend(fontsize=6)
    fig.suptitle("equal latent values; * = what the validation blocks choose", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def plot_study(results: list[dict], png: str) -> None:
    """Bars: per set, the unseen-error gain against the linear start of the study's variants."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pick = [("out-of-fold ridge on the code, lambda 1.0", "code -> OOF residual, ridge"),
            ("out-of-fold RBF kernel ridge, width 1.0, lambda 0.01", "code -> OOF residual, RBF"),
            ("regional PCA", "regional PCA"),
            ("piecewise-rigid regions, chosen on validation", "piecewise-rigid (val. choice)"),
            ("validation's choice", "start or piecewise (val. choice)")]
    fig, ax = plt.subplots(figsize=(9, 3.6))
    width = 0.8 / len(pick)
    for j, (prefix, label) in enumerate(pick):
        gains = [next((max(r["gain_percent"], -60) for n, r in res["rows"].items()
                       if n.startswith(prefix)), 0.0) for res in results]
        ax.bar(np.arange(len(results)) + (j - (len(pick) - 1) / 2) * width, gains, width, label=label)
    ax.axhline(20, color="k", ls="--", lw=0.8)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xticks(np.arange(len(results)), [r["data"] for r in results], fontsize=7)
    ax.set_ylabel("unseen error below the start, % (clipped at -60)")
    ax.set_title("equal latent values, unseen last 20 %; dashed: the 18.3 target", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def max_error_percent(pred: np.ndarray, gt: np.ndarray) -> float:
    """Largest per-vertex error over all frames, as % of the mean bbox diagonal."""
    diag = np.linalg.norm(gt.max(1).astype(np.float64) - gt.min(1), axis=1).mean()
    return float(np.linalg.norm(pred.astype(np.float64) - gt, axis=2).max() / diag * 100)


def lossy_stream(model, positions: np.ndarray, topo) -> dict:
    """``vcm compress -m MODEL --lossy`` on ``positions`` (the latents alone): stream bits per
    vertex per frame, its mean error, and the decoder counted once over 1,000 frames."""
    import tempfile

    from vcm.formats import MeshSequence, write_sequence

    with tempfile.TemporaryDirectory() as tmp:
        seq, mdl, out = (os.path.join(tmp, n) for n in ("test.npz", "m.vcmm", "test.vcm"))
        write_sequence(MeshSequence.from_arrays(positions, topo), seq)
        model.save(mdl)
        vcm = os.path.join(os.path.dirname(sys.executable), "vcm")
        res = subprocess.run([vcm, "compress", seq, "-m", mdl, "--lossy", "-o", out],
                             capture_output=True, text=True)
        if res.returncode:
            return {"error": res.stderr.strip()[-300:]}
        size = os.path.getsize(out)
        back = os.path.join(tmp, "back.npz")
        subprocess.run([vcm, "decompress", out, "-m", mdl, "-o", back], check=True, capture_output=True)
        with np.load(back) as d:
            rec = d["positions"]
    vf = positions.shape[0] * positions.shape[1]
    dec = len(model.decoder_only_bytes())
    return {"stream_bytes": size, "bpvf": 8 * size / vf, "mean_percent": error_percent(rec, positions),
            "self_contained_bpvf_1000_frames": 8 * (size / positions.shape[0] * 1000 + dec)
            / (1000 * positions.shape[1])}


def run_compact(data: str, budget: float, seed: int, steps: tuple[float, ...] = ()) -> dict:
    """The default model (float and compact) against PCA at equal latent values on the unseen
    last 20 %: decoder bytes, mean and max error."""
    import torch

    torch.set_num_threads(1)
    from vcm.models.normalisation import GLOBAL_VALUES
    from vcm.models.pca_bundle import PCABundle
    from vcm.models.training import train

    p, topo = load_data(data)
    n = int(0.8 * len(p))
    tr, te = np.arange(n), np.arange(n, len(p))
    t0 = time.perf_counter()
    full = train(p[tr], topo, time_budget=budget, progress=False, seed=seed)
    wall = time.perf_counter() - t0
    k = full.n_latent_vertices * full.latent_shape[1] + GLOBAL_VALUES[full.normalisation.scheme]
    pca = PCABundle.fit(p[tr], topo, k)
    rec = full.metadata["training"]
    out = {"data": data, "budget_s": budget, "wall_s": round(wall, 1), "epochs": rec["epochs"],
           "best_epoch": rec["best_epoch"], "correction": rec.get("correction"),
           "normalisation": full.normalisation.scheme, "latent_values": k,
           "linear_start_val_errors": rec.get("linear_start_errors")}
    budgeted = full.compact(max_decoder_bytes=512 * 1024)
    models = [("full", full), ("compact", full.compact()), ("compact_512k", budgeted), ("pca12", pca)]
    models += [(f"compact_step_{b:g}", full.compact(basis_step=b)) for b in steps]
    for name, model in models:
        y = model.decode(model.encode(p[te]))
        out[name] = {"decoder_bytes": len(model.decoder_only_bytes()),
                     "mean_percent": error_percent(y, p[te]), "max_percent": max_error_percent(y, p[te])}
    out["compact_512k"]["components_kept"] = budgeted.metadata.get("linear_components_kept")
    out["compact_512k"]["lossy_stream"] = lossy_stream(budgeted, p[te], topo)
    x = p[tr].reshape(len(tr), -1).astype(np.float64)
    mu = x.mean(0)
    v = np.linalg.svd(x - mu, full_matrices=False)[2][:k]
    y = (((p[te].reshape(len(te), -1) - mu) @ v.T) @ v + mu).reshape(p[te].shape)
    out["pca_float"] = {"mean_percent": error_percent(y, p[te]), "max_percent": max_error_percent(y, p[te])}
    return out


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
    ap.add_argument("--curves", metavar="PNG", default=None,
                    help="learning curves of the correction vs its linear start on --data "
                         "(one run, --time-budget), plotted to PNG; prints a JSON summary")
    ap.add_argument("--compact", action="store_true",
                    help="the default model, float and compact, vs PCA at equal latent values "
                         "(bytes, mean and max unseen error); one run of --time-budget")
    ap.add_argument("--open-gate", action="store_true",
                    help="with --curves: start the decoder gate at 1 with a zeroed last layer")
    ap.add_argument("--target", choices=("in-sample", "out-of-fold"), default="in-sample",
                    help="with --curves: what the correction is trained against (out-of-fold: "
                         "the start's residual on frames it was fitted without)")
    ap.add_argument("--basis-steps", default="", metavar="B,B,..",
                    help="with --compact: also the compact model at these basis steps")
    ap.add_argument("--study", action="store_true",
                    help="numpy study on --data (comma-separated sets): out-of-fold residuals and "
                         "latent values of the correction's own vs the linear start; no training "
                         "(with --curves PNG: a bar chart of the gains)")
    ap.add_argument("--study-cv", action="store_true",
                    help="numpy: the start or piecewise-rigid regions chosen by blocked 5-fold "
                         "cross-validation on the first 80 %% of --data (comma-separated sets)")
    ap.add_argument("--prigid", action="store_true",
                    help="numpy: the piecewise-rigid model as vcm train chooses and ships it vs the "
                         "linear start at equal latent values, on --data (comma-separated sets); "
                         "with --curves PNG: a bar chart")
    ap.add_argument("--max-rule", action="store_true",
                    help="with --prigid: the choice also refuses a candidate whose validation "
                         "max error is worse than the linear starts'")
    args = ap.parse_args()
    if args.prigid:
        results = []
        for d in args.data.split(","):
            results.append(run_prigid(d, args.max_rule))
            print("RESULT " + json.dumps(results[-1]), flush=True)
        if args.curves:
            plot_prigid(results, args.curves)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=1)
        return
    if args.study_cv:
        for data in args.data.split(","):
            print("RESULT " + json.dumps(run_study_cv(data)), flush=True)
        return
    if args.study:
        results = []
        for data in args.data.split(","):
            r = run_study(data)
            results.append(r)
            print("RESULT " + json.dumps(r), flush=True)
            print(f"\n{data} ({r['latent_values']} latent values; residual rms in-sample / out-of-fold"
                  f" / unseen: " + " / ".join(f"{v:.3g}" for v in r["residual_rms"].values()) + ")")
            print("| variant | val % | unseen % | gain vs start |\n|---|---|---|---|")
            for name, row in r["rows"].items():
                print(f"| {name} | {row['val']:.4f} | {row['unseen']:.4f} | {row['gain_percent']:+.1f} % |")
        if args.curves:
            plot_study(results, args.curves)
        return
    if args.compact:
        steps = tuple(float(v) for v in args.basis_steps.split(",") if v)
        print("RESULT " + json.dumps(run_compact(args.data, args.time_budget or 120.0, args.seed, steps)))
        return
    if args.curves:
        r = run_curves(args.data, args.time_budget or 120.0, args.seed, args.curves, args.open_gate,
                       args.target.replace("-", "_"))
        print("RESULT " + json.dumps({k: v for k, v in r.items() if k != "curve"}))
        if args.json:
            with open(args.json, "w") as f:
                json.dump(r, f, indent=1)
        return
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
