"""Localized latent codes on dance: receptive fields, locality vs PCA, and region mixing.

Latent vertices are placed at the geodesic extremities of frame 0 (torso centre, head, hands,
feet; labelled by position), a model is trained with them kept as bottleneck vertices, and:

- receptive fields: per latent vertex, its region (mesh vertices it moves most) and the share
  of its displacement energy that falls inside that region (``locality``), plus the share in
  its ``V / L`` most-moved vertices (``top``), a measure that does not depend on how many
  regions the mesh is split into;
- the same two measures for PCA-K (fit on the same training frames, K = the AE's latent value
  count) and PCA-L (L = number of latent vertices), whose coefficients move the whole mesh;
- mixing: frames A and B far apart; each body-part latent vertex of B is put into A, and the
  change inside its region is compared with the change outside and with the model's
  reconstruction error of A.

    python benchmarks/bench_locality.py [--time-budget 240] [--out /tmp/vcm-locality]
        [--model existing.vcmm] [--img docs/img] [--threads 1]

Training uses every second frame; errors are measured on all 201 frames. Writes
``results.json``/``results.md`` and the bundle to ``--out``; with ``--img`` also the pictures
for docs/localized.md (receptive-field render, mix render, locality figure).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _data import DATA  # noqa: E402

from vcm.formats import read_sequence  # noqa: E402
from vcm.models.bundle import ModelBundle  # noqa: E402
from vcm.models.config import ModelConfig  # noqa: E402
from vcm.models.graph_sampling import latent_regions  # noqa: E402
from vcm.models.latent_edit import (  # noqa: E402
    body_part_labels,
    change_colours,
    geodesic_extremities,
    mix_report,
    receptive_fields,
    region_colours,
    write_receptive_mesh,
)
from vcm.render import render_png  # noqa: E402

#: A lighter network than the default so that a few minutes on two shared CPU cores train it
#: to a few percent of the bounding-box diagonal (the default channels get ~2 epochs a minute
#: on the 7,061-vertex dance mesh here).
LIGHT = dict(channels=[16, 16, 32, 32], basis_size=8, max_neighbors=12)
#: Reach of the two free (finest) decoder blocks of the default seam_levels=2, in mesh hops.
SEAM_HOPS = 8


def energy_shares(influence: np.ndarray, owner: np.ndarray, top: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``influence [K, V]`` (displacement per vertex): share of its energy on the
    vertices it owns, and share on its ``top`` most-moved vertices."""
    e = influence.astype(np.float64) ** 2
    total = np.maximum(e.sum(axis=1), 1e-30)
    own = np.array([e[k, owner == k].sum() for k in range(len(e))]) / total
    top_share = np.sort(e, axis=1)[:, ::-1][:, :top].sum(axis=1) / total
    return own, top_share


def pca_influence(train: np.ndarray, k: int) -> np.ndarray:
    """``[k, V]``: how far each vertex moves per typical (one standard deviation) step of each
    of the first ``k`` PCA coefficients of ``train [T, V, 3]``."""
    t, v, _ = train.shape
    x = train.reshape(t, -1).astype(np.float64)
    x -= x.mean(axis=0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    comps = vt[:k].reshape(k, v, 3)
    return np.linalg.norm(comps, axis=2) * (s[:k, None] / np.sqrt(t))


def far_frame(positions: np.ndarray, a: int) -> int:
    """The frame whose centred shape is farthest (mean vertex distance) from frame ``a``."""
    c = positions - positions.mean(axis=1, keepdims=True)
    return int(np.linalg.norm(c - c[a], axis=2).mean(axis=1).argmax())


def upright_basis(shape: np.ndarray, head: int) -> np.ndarray:
    """Rows: screen x, screen y (longest axis, towards ``head``), view (thinnest axis)."""
    c = shape - shape.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    basis = np.stack([vt[1], vt[0], vt[2]])
    if c[head] @ basis[1] < 0:
        basis[1] *= -1
    if np.linalg.det(basis) < 0:
        basis[0] *= -1
    return basis


def md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def stitch(paths: list[Path], out: Path) -> None:
    """Put PNGs side by side (same height) into one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    imgs = [mpimg.imread(p)[..., :3] for p in paths]
    h = min(i.shape[0] for i in imgs)
    mpimg.imsave(out, np.concatenate([i[:h] for i in imgs], axis=1))


def locality_figure(path: Path, labels: list[str], ae_own, ae_top, pca_top, pcal_top,
                    top_share: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    x = np.arange(len(labels))
    ax.bar(x - 0.2, ae_own, 0.4, label="AE: share in its region")
    ax.bar(x + 0.2, ae_top, 0.4, label=f"AE: share in its top {top_share:.0%} vertices")
    n = len(labels)
    ax.boxplot([pcal_top, pca_top], positions=[n + 0.5, n + 1.5], widths=0.5)
    ax.set_xticks(list(x) + [n + 0.5, n + 1.5])
    ax.set_xticklabels(labels + [f"PCA-{len(pcal_top)}\n(top {top_share:.0%})",
                                 f"PCA-{len(pca_top)}\n(top {top_share:.0%})"], fontsize=8)
    ax.axhline(top_share, color="grey", ls=":", lw=1, label="uniform motion (top share)")
    ax.set_ylim(0, 1)
    ax.set_ylabel("share of displacement energy")
    ax.set_title("Locality: perturb one latent vertex / PCA coefficient")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(DATA / "dance" / "frames.tar.xz"))
    ap.add_argument("--time-budget", type=float, default=240.0, help="training seconds")
    ap.add_argument("--out", default="/tmp/vcm-locality")
    ap.add_argument("--model", help="use this bundle instead of training")
    ap.add_argument("--img", help="write the docs pictures into this folder")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for training")
    ap.add_argument("--seam-levels", default="auto",
                    help="ModelConfig.seam_levels: 'auto' (2 with placed latent vertices), "
                         "'none' (unrestricted decoder, as in the paper) or an integer")
    ap.add_argument("--laplacian", type=float, default=0.0, help="Laplacian loss weight")
    ap.add_argument("--frame-a", type=int, default=0)
    ap.add_argument("--figure-part", default="hand 1", help="body part shown in the mix picture")
    args = ap.parse_args()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seq = read_sequence(args.data)
    pos = seq.positions
    topo = seq.topology
    train_frames = pos[::2]
    ext = geodesic_extremities(pos[0], topo.edges(), 5)
    labels = body_part_labels(pos[0], ext)
    print(f"{seq.n_frames} frames, {topo.n_vertices} vertices; extremities "
          + ", ".join(f"{lab}={v}" for lab, v in zip(labels, ext, strict=True)), flush=True)

    t0 = time.time()
    if args.model:
        bundle = ModelBundle.load(args.model)
        model_path = args.model
        train_s = None
    else:
        import torch

        from vcm.models.training import train

        torch.set_num_threads(args.threads)
        seam = {"auto": "auto", "none": None}.get(args.seam_levels.lower(), args.seam_levels)
        cfg = ModelConfig(latent_vertices=[int(v) for v in ext],
                          seam_levels=seam if seam in ("auto", None) else int(seam), **LIGHT)
        bundle = train(train_frames, topo, cfg, time_budget=args.time_budget, batch_size=8,
                       laplacian_weight=args.laplacian, progress=False,
                       log=lambda s: print("  " + s, flush=True))
        train_s = time.time() - t0
        model_path = str(out / "dance-localized.vcmm")
        bundle.save(model_path)
    lv = [int(v) for v in bundle.latent_vertices]
    assert all(int(v) in lv for v in ext), "kept latent vertices missing from the bundle"
    rows_of = {lab: lv.index(int(v)) for lab, v in zip(labels, ext, strict=True)}
    label_of_row = {r: lab for lab, r in rows_of.items()}
    n_lv = bundle.n_latent_vertices
    n_values = int(np.prod(bundle.latent_shape))

    recon = bundle.decode(bundle.encode(pos))
    err = np.linalg.norm(recon - pos, axis=2)
    diag = float(np.linalg.norm(np.ptp(pos.reshape(-1, 3), axis=0)))
    print(f"reconstruction: mean {err.mean():.4f} (={100 * err.mean() / diag:.2f}% of bbox "
          f"diagonal {diag:.3f}), p95 {np.percentile(err, 95):.4f}", flush=True)

    # ---------------------------------------------------------------- receptive fields vs PCA
    fields = receptive_fields(bundle)
    v_count = topo.n_vertices
    top = v_count // n_lv
    ae_own, ae_top = energy_shares(fields.influence, fields.owner, top)
    rf_rows = []
    for r in fields.table():
        lab = label_of_row.get(r["latent"], "(added)")
        rf_rows.append([lab, r["latent"], r["vertex"], r["region_vertices"],
                        f"{100 * r['region_share']:.1f}%", f"{ae_own[r['latent']]:.2f}",
                        f"{ae_top[r['latent']]:.2f}"])
    pca = {}
    for k in (n_values, n_lv):
        infl = pca_influence(train_frames, k)
        owner = infl.argmax(axis=0)
        own, tops = energy_shares(infl, owner, top)
        pca[k] = dict(own=own, top=tops, owners=int(len(np.unique(owner))))
    summ = [["AE (this model)", n_lv, f"{ae_own.mean():.2f}", f"{ae_own.min():.2f}–{ae_own.max():.2f}",
             f"{ae_top.mean():.2f}", f"{ae_top.min():.2f}–{ae_top.max():.2f}"]]
    for k, d in pca.items():
        summ.append([f"PCA-{k}", k, f"{d['own'].mean():.2f}",
                     f"{d['own'].min():.2f}–{d['own'].max():.2f}", f"{d['top'].mean():.2f}",
                     f"{d['top'].min():.2f}–{d['top'].max():.2f}"])
    summ.append(["uniform motion", "", "", "", f"{top / v_count:.2f}", ""])

    # ---------------------------------------------------------------- mixing
    a = args.frame_a
    b = far_frame(pos, a)
    # Distance from each latent row's geodesic region, for the change beyond the seam.
    _, hops, _ = latent_regions(topo.n_vertices, topo.edges(), bundle.latent_vertices)
    mix_rows, reports = [], {}
    for lab in labels[1:]:
        rep = mix_report(bundle, pos[a], pos[b], [rows_of[lab]], fields)
        s = rep.summary()
        s["beyond_seam_max"] = float(rep.change[hops[rows_of[lab]] > SEAM_HOPS].max())
        reports[lab] = (rep, s)
        mix_rows.append([
            lab, rows_of[lab], s["region_vertices"], f"{s['inside_mean']:.4f}",
            f"{s['inside_target_mean']:.4f}", f"{s['outside_mean']:.4f}",
            f"{s['inside_mean'] / max(s['outside_mean'], 1e-30):.1f}x",
            f"{s['outside_p95']:.4f}", f"{s['outside_max']:.4f}",
            f"{s['outside_mean'] / s['recon_mean']:.2f}",
            f"{s['outside_p95'] / s['recon_p95']:.2f}", f"{s['beyond_seam_max']:.2g}"])
    recon_a = reports[labels[1]][1]

    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    machine = f"{platform.machine()}, {os.cpu_count()} CPU cores (shared), {platform.python_version()}"
    seam_cfg = bundle.metadata["config"].get("seam_levels")
    md = [f"Measured {stamp} on {machine}; decoder seam_levels={seam_cfg!r}; model {model_path}"
          + (f", trained {train_s:.0f} s" if train_s else "") + f"; latent {bundle.latent_shape[0]}"
          f" x {bundle.latent_shape[1]} = {n_values} values; reconstruction error over all "
          f"{seq.n_frames} frames: mean {err.mean():.4f} ({100 * err.mean() / diag:.2f}% of the "
          f"bbox diagonal), p95 {np.percentile(err, 95):.4f}.", "",
          "Receptive fields (template; region = vertices this latent vertex moves most):", "",
          md_table(["part", "latent", "mesh vertex", "region", "share of mesh",
                    "locality (in region)", f"in top {top}"], rf_rows), "",
          "Locality, AE vs PCA (share of a perturbation's displacement energy):", "",
          md_table(["method", "codes", "in own region, mean", "range",
                    f"in top {top} vertices, mean", "range"], summ), "",
          f"Mixing frame {b} (B) into frame {a} (A), one latent vertex at a time "
          "(distances in mesh units; change = |mix − recon(A)|, per vertex; reconstruction "
          f"error of A = |recon(A) − A|: mean {recon_a['recon_mean']:.4f}, p95 "
          f"{recon_a['recon_p95']:.4f}):", "",
          md_table(["part taken from B", "latent", "region", "inside: mean change",
                    "inside: change if all rows taken", "outside: mean", "inside/outside",
                    "outside: p95", "outside: max", "outside mean / recon mean",
                    "outside p95 / recon p95", f"max beyond {SEAM_HOPS} hops"], mix_rows)]
    text = "\n".join(md)
    print(text)
    (out / "results.md").write_text(text + "\n")
    (out / "results.json").write_text(json.dumps({
        "date": stamp, "machine": machine, "model": model_path, "train_seconds": train_s,
        "seam_levels": seam_cfg, "epochs": bundle.metadata.get("training", {}).get("epochs"),
        "extremities": dict(zip(labels, map(int, ext), strict=True)),
        "recon_mean": float(err.mean()), "recon_p95": float(np.percentile(err, 95)),
        "bbox_diagonal": diag, "receptive_fields": fields.table(),
        "ae_locality": ae_own.tolist(), "ae_top": ae_top.tolist(),
        "pca": {str(k): {"own": d["own"].tolist(), "top": d["top"].tolist()}
                for k, d in pca.items()},
        "mix": {"a": a, "b": b, "parts": {lab: s for lab, (_, s) in reports.items()}},
    }, indent=1))

    if args.img:
        img = Path(args.img)
        img.mkdir(parents=True, exist_ok=True)
        write_receptive_mesh(bundle, fields, str(out / "receptive.ply"))
        # Upright view shared by all pictures: screen y along the body (head up), view along
        # the thinnest axis.
        head = int(ext[labels.index("head")]) if "head" in labels else int(ext[-1])
        basis = upright_basis(pos[a], head)
        render_png(img / "localized-receptive.png", fields.template, topo,
                   region_colours(fields.owner, n_lv), basis=basis, size=4,
                   title="region of each latent vertex")
        locality_figure(img / "localized-locality.png",
                        [label_of_row.get(i, f"#{i}") for i in range(n_lv)], ae_own, ae_top,
                        pca[n_values]["top"], pca[n_lv]["top"], top / v_count)
        rep = reports[args.figure_part][0]
        tmp = [out / f"mix_{n}.png" for n in ("a", "b", "mix")]
        grey = np.full((v_count, 3), 200, np.uint8)
        region_c = grey.copy()
        region_c[rep.region] = (90, 140, 230)
        render_png(tmp[0], pos[a], topo, region_c, views=("front",), size=4, basis=basis,
                   title=f"A = frame {a}, {args.figure_part} region")
        render_png(tmp[1], pos[b], topo, grey, views=("front",), size=4, basis=basis,
                   title=f"B = frame {b}")
        render_png(tmp[2], rep.mixed, topo, change_colours(rep.change), views=("front",),
                   size=4, basis=basis, title=f"A + {args.figure_part} of B (red = moved)")
        stitch(tmp, img / "localized-mix.png")
        print(f"wrote pictures to {img}")


if __name__ == "__main__":
    main()
