"""Issue 18 as a user runs it: ``vcm train`` defaults on the first 80 % of a shared set's frames,
the shipped bundle through ``vcm encode`` / ``vcm decode`` and ``vcm compress -m --lossy`` on the
unseen last 20 %.

Per set (``--sets``, default the six of docs/ablation.md), all errors on the unseen frames as %
of the bounding-box diagonal (mean over vertices and frames of the per-frame diagonal; max: the
largest vertex error over the mean diagonal):

- ``shipped``: the bundle ``vcm train TRAIN.npz -o M.vcmm`` writes (CLI defaults: compact,
  512 KiB decoder budget, 480 s training budget where the network trains), its kind, decoder
  bytes, the model alone through ``vcm encode`` / ``vcm decode``, and the ``--lossy`` stream
  (bytes, bpvf, mean error, self-contained bpvf with the decoder counted once over 1,000
  frames), plus the train command's wall and CPU seconds;
- ``linear start``: what ``vcm train`` would ship without the piecewise-rigid choice and the
  correction (``train(start="linear", epochs=0)``: the linear start refitted on every
  training frame), compacted the same way (``compact(8, max_decoder_bytes=512 KiB)``), and its
  float form;
- ``raw PCA``: float64 PCA of the training frames in raw coordinates with as many components as
  the shipped model has latent values *in use* per frame: those not identically 0 on the unseen
  frames (a compact autoencoder bundle cut to K components keeps its latent shape, and the cut
  components' values are exactly 0 in every frame; before 2026-12-25, session 10, this counted
  the whole latent shape: dance's PCA-117 instead of PCA-75). ``latent_values`` is the count
  in use, ``latent_shape_values`` the values the stream codes per frame.

``gain``: 1 - shipped mean / compact linear-start mean (issue 18.3's target: >= 20 % on 3 of 6).

    nice -n 10 .venv/bin/python benchmarks/bench_model_shipped.py --sets samba,dance --json out.json
    .venv/bin/python benchmarks/bench_model_shipped.py --table out1.json,out2.json

``--refit DIR`` (with the bundles an earlier ``--keep DIR`` kept) skips the CLI: per set it fits
again what ``vcm train`` chose, with this checkout's code (a piecewise-rigid model: the kept
bundle's regions, blend, components, validation error and training record, on the same 80 %; a
linear start: ``train(start="linear", epochs=0)``), compacts it at the 512 KiB budget and
reports the bytes of every section of the decoder, the components kept and the unseen mean /
max, against raw PCA at the same latent values (docs/models.md, "The compact model's bytes").
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_ablation import error_percent, load_data, max_error_percent  # noqa: E402

SETS = ("samba", "dance", "warp-softbody-twist", "warp-cloth-bunny", "elastic-cow", "chicken-crossing")
VCM = os.path.join(os.path.dirname(sys.executable), "vcm")
BUDGET = 512 * 1024


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _vcm(*args: str) -> tuple[str, float, float]:
    """Run ``vcm ARGS``; (stdout + stderr, wall s, CPU s of the child)."""
    c0, t0 = _children_cpu(), time.perf_counter()
    res = subprocess.run([VCM, *args], capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if res.returncode:
        raise RuntimeError(f"vcm {' '.join(args)}: {res.stderr.strip()[-400:]}")
    return res.stdout + res.stderr, wall, cpu


def _errs(rec: np.ndarray, gt: np.ndarray) -> dict:
    return {"mean": error_percent(rec, gt), "max": max_error_percent(rec, gt)}


def _positions(path: str) -> np.ndarray:
    with np.load(path) as d:
        return d["positions"]


def run_set(name: str, tmp: str, keep: str | None = None) -> dict:
    """The shipped model, the linear start and raw PCA on one set (see the module docstring);
    ``keep``: a folder where the two bundles are kept (``SET-shipped.vcmm``,
    ``SET-linear-start.vcmm``)."""
    from vcm.formats import MeshSequence, write_sequence
    from vcm.models.loader import load_model
    from vcm.models.training import train

    p, topo = load_data(name, npz=name if name.endswith(".npz") else None)
    name = os.path.basename(name)
    n = int(0.8 * len(p))
    test = p[n:].astype(np.float64)
    paths = {k: os.path.join(tmp, f"{name}-{k}") for k in
             ("train.npz", "test.npz", "m.vcmm", "codes.npz", "back.npz", "lossy.vcm", "lossy.npz")}
    write_sequence(MeshSequence.from_arrays(p[:n], topo), paths["train.npz"])
    write_sequence(MeshSequence.from_arrays(p[n:], topo), paths["test.npz"])
    out: dict = {"data": name, "frames": len(p), "train_frames": n, "vertices": p.shape[1],
                 "load_before": os.getloadavg()[0]}

    log, wall, cpu = _vcm("train", paths["train.npz"], "-o", paths["m.vcmm"])
    model = load_model(paths["m.vcmm"])
    rec = model.metadata.get("training", {})
    shipped: dict = {"train_wall_s": round(wall, 1), "train_cpu_s": round(cpu, 1),
                     "kind": type(model).__name__, "bundle_bytes": os.path.getsize(paths["m.vcmm"]),
                     "decoder_bytes": len(model.decoder_only_bytes()),
                     "correction": rec.get("correction"), "best_epoch": rec.get("best_epoch"),
                     "epochs": rec.get("epochs"), "start": rec.get("start", {}).get("chosen")
                     if isinstance(rec.get("start"), dict) else rec.get("start"),
                     "components_kept": model.metadata.get("linear_components_kept"),
                     "sections": section_bytes(model),
                     "train_log_tail": log.strip().splitlines()[-3:]}
    _, wall, cpu = _vcm("encode", paths["test.npz"], "-m", paths["m.vcmm"], "-o", paths["codes.npz"])
    shipped["encode_cpu_s"] = round(cpu, 1)
    with np.load(paths["codes.npz"]) as d:
        latent_shape = d["latents"].shape
        in_use = values_in_use(d["latents"])
    _vcm("decode", paths["codes.npz"], "-m", paths["m.vcmm"], "-o", paths["back.npz"])
    shipped.update(_errs(_positions(paths["back.npz"]), test))
    shipped["latent_shape"] = list(latent_shape[1:])
    values = in_use
    _vcm("compress", paths["test.npz"], "-m", paths["m.vcmm"], "--lossy", "-o", paths["lossy.vcm"])
    _vcm("decompress", paths["lossy.vcm"], "-m", paths["m.vcmm"], "-o", paths["lossy.npz"])
    size, vf = os.path.getsize(paths["lossy.vcm"]), test.shape[0] * test.shape[1]
    per_1000 = 8 * (size / test.shape[0] * 1000 + shipped["decoder_bytes"]) / (1000 * test.shape[1])
    shipped["lossy"] = {"stream_bytes": size, "bpvf": 8 * size / vf,
                        "mean": error_percent(_positions(paths["lossy.npz"]), test),
                        "self_contained_bpvf_1000_frames": per_1000}
    shipped["training_frames"] = _errs(model.decode(model.encode(p[:n])), p[:n].astype(np.float64))
    out["shipped"] = shipped
    out["latent_values"] = values
    out["latent_shape_values"] = int(np.prod(latent_shape[1:]))

    c0 = time.process_time()
    start = train(p[:n], topo, start="linear", epochs=0, progress=False)
    out["linear_start_cpu_s"] = round(time.process_time() - c0, 1)
    small = start.compact(8, max_decoder_bytes=BUDGET)
    out["linear_start_float"] = _errs(start.decode(start.encode(p[n:])), test)
    out["linear_start_values"] = int(np.prod(start.encode(p[n:n + 1]).shape[1:]))
    out["linear_start"] = {"decoder_bytes": len(small.decoder_only_bytes()),
                           "components_kept": small.metadata.get("linear_components_kept"),
                           **_errs(small.decode(small.encode(p[n:])), test),
                           "training_frames": _errs(small.decode(small.encode(p[:n])), p[:n].astype(float))}
    if keep:
        small.save(os.path.join(keep, f"{name}-linear-start.vcmm"))
        os.replace(paths["m.vcmm"], os.path.join(keep, f"{name}-shipped.vcmm"))

    x = p[:n].reshape(n, -1).astype(np.float64)
    mu = x.mean(0)
    v = np.linalg.svd(x - mu, full_matrices=False)[2][:values]
    y = (((test.reshape(len(test), -1) - mu) @ v.T) @ v + mu).reshape(test.shape)
    out["raw_pca"] = {"components": int(v.shape[0]), "decoder_bytes_float32": int(4 * (v.size + mu.size)),
                      **_errs(y, test)}
    out["gain_percent"] = 100 * (1 - shipped["mean"] / out["linear_start"]["mean"])
    out["load_after"] = os.getloadavg()[0]
    return out


def values_in_use(latents: np.ndarray) -> int:
    """Latent values per frame not identically 0 over the frames ``latents`` ``[n, ...]`` holds
    (what a stream's latents carry: a cut compact model's dropped components are exactly 0)."""
    z = np.asarray(latents).reshape(len(latents), -1)
    return int((np.abs(z).max(0) > 0).sum()) if z.size else 0


def section_bytes(model) -> dict[str, int]:
    """Bytes of each section of ``model``'s decoder-only form, as stored."""
    from vcm.models.container import unpack_sections

    return {k: len(v) for k, v in unpack_sections(model.decoder_only_bytes(), required=())[2].items()}


def refit_set(name: str, keep: str, save: str | None = None) -> dict:
    """What ``vcm train`` chose for ``name`` (``keep/SET-shipped.vcmm``) fitted again on the
    first 80 % with this checkout's code and compacted at the default budget (module docstring);
    ``save``: a folder the compact bundle is written to (``SET-refit.vcmm``)."""
    from vcm.models.loader import load_model
    from vcm.models.prigid_bundle import PiecewiseRigidBundle
    from vcm.models.training import train

    p, topo = load_data(name, npz=name if name.endswith(".npz") else None)
    n = int(0.8 * len(p))
    test = p[n:].astype(np.float64)
    kept = load_model(os.path.join(keep, f"{os.path.basename(name)}-shipped.vcmm"))
    out: dict = {"data": os.path.basename(name), "load_before": os.getloadavg()[0]}
    c0 = time.process_time()
    if isinstance(kept, PiecewiseRigidBundle):
        rec = kept.metadata["training"]
        meta = {"training": {k: v for k, v in rec.items() if k != "latent_rms"}}
        model = PiecewiseRigidBundle.fit(p[:n].astype(np.float64), topo, kept.sources, kept.decay,
                                         rec["start"]["components"], error=rec["val_error"], metadata=meta)
        out["kind"] = f"piecewise {kept.n_regions} regions + PCA-{model.k}"
    else:
        model = train(p[:n], topo, start="linear", epochs=0, progress=False)
        out["kind"] = "linear start"
    out["fit_cpu_s"] = round(time.process_time() - c0, 1)
    c0 = time.process_time()
    small = model.compact(8, max_decoder_bytes=BUDGET)
    out["compact_cpu_s"] = round(time.process_time() - c0, 1)
    if save:
        small.save(os.path.join(save, f"{out['data']}-refit.vcmm"))
    for label, m in (("float", model), ("compact", small)):
        out[label] = {"decoder_bytes": len(m.decoder_only_bytes()), "sections": section_bytes(m),
                      "components_kept": m.metadata.get("linear_components_kept"),
                      "latent_shape_values": int(np.prod(m.latent_shape))}
        codes = m.encode(p[n:])
        out[label].update(latent_values=values_in_use(codes), **_errs(m.decode(codes), test))
    x = p[:n].reshape(n, -1).astype(np.float64)
    mu = x.mean(0)
    v = np.linalg.svd(x - mu, full_matrices=False)[2][:out["compact"]["latent_values"]]
    y = (((test.reshape(len(test), -1) - mu) @ v.T) @ v + mu).reshape(test.shape)
    out["raw_pca"] = {"components": int(v.shape[0]), **_errs(y, test)}
    out["load_after"] = os.getloadavg()[0]
    return out


def table(results: list[dict]) -> str:
    """Markdown table of :func:`run_set` results."""
    rows = ["| set | shipped (kind, decoder B) | unseen mean / max | linear start compact: B, mean / max "
            "| raw PCA-K mean / max | gain | --lossy bpvf, mean, 1,000-frame bpvf | train wall / CPU s |",
            "|---|---|---|---|---|---|---|---|"]
    for r in results:
        s, ls, pca, lo = r["shipped"], r["linear_start"], r["raw_pca"], r["shipped"]["lossy"]
        kind = "piecewise-rigid" if "Piecewise" in s["kind"] else "linear start" if s.get("best_epoch") == 0 \
            else "network"
        rows.append(
            f"| {r['data']} | {kind}, {s['decoder_bytes']:,} | {s['mean']:.4g} / {s['max']:.3g} | "
            f"{ls['decoder_bytes']:,} ({ls['components_kept']}), {ls['mean']:.4g} / {ls['max']:.3g} | "
            f"PCA-{pca['components']} {pca['mean']:.4g} / {pca['max']:.3g} | {r['gain_percent']:+.1f} % | "
            f"{lo['bpvf']:.3f}, {lo['mean']:.4g} %, {lo['self_contained_bpvf_1000_frames']:.3f} | "
            f"{s['train_wall_s']:.0f} / {s['train_cpu_s']:.0f} |")
    return "\n".join(rows)


def plot(results: list[dict], png: str) -> None:
    """Bars per set: the compact linear start and the shipped model, mean error on the training
    frames (the first 80 %) and on the unseen last 20 %, log scale; raw PCA's unseen error as a
    tick (what issue 18.3's "start vs correction, train and unseen" is for a model with no
    training loop: the shipped piecewise-rigid kind is fitted, not trained)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.6))
    x = np.arange(len(results))
    bars = (("linear start, training frames", lambda r: r["linear_start"]["training_frames"]["mean"],
             "#9ecae1"),
            ("linear start, unseen", lambda r: r["linear_start"]["mean"], "#3182bd"),
            ("shipped, training frames", lambda r: r["shipped"]["training_frames"]["mean"], "#fdae6b"),
            ("shipped, unseen", lambda r: r["shipped"]["mean"], "#e6550d"))
    for j, (label, get, colour) in enumerate(bars):
        ax.bar(x + (j - 1.5) * 0.2, [get(r) for r in results], 0.2, label=label, color=colour)
    ax.scatter(x + 0.3, [r["raw_pca"]["mean"] for r in results], marker="_", s=300, color="k",
               label="raw PCA, unseen")
    for i, r in enumerate(results):
        ax.text(i + 0.3, r["shipped"]["mean"], f"{r['gain_percent']:+.0f}%", fontsize=6, ha="center",
                va="bottom")
    ax.set_yscale("log")
    ax.set_xticks(x, [r["data"] for r in results], fontsize=7)
    ax.set_ylabel("mean error, % bbox diagonal", fontsize=8)
    ax.set_title("vcm train defaults on the first 80 %, compact bundles; unseen: last 20 %; "
                 "label: gain against the start (target 20 %); black: raw PCA", fontsize=8)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default=",".join(SETS),
                    help="shared set names, or NPZ files (positions with faces or tets)")
    ap.add_argument("--json", default=None, help="write the results here (a list, one per set)")
    ap.add_argument("--plot", default=None, metavar="PNG", help="with --table: also draw the bars")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the bundles in DIR")
    ap.add_argument("--table", default=None, metavar="A.json,B.json",
                    help="only print the table of earlier --json outputs")
    ap.add_argument("--refit", default=None, metavar="DIR",
                    help="fit again what vcm train chose (the bundles --keep DIR kept), compact, report bytes")
    args = ap.parse_args()
    if args.refit:
        results = []
        for name in args.sets.split(","):
            results.append(refit_set(name, args.refit, args.keep))
            print(json.dumps(results[-1]), flush=True)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(results, f, indent=1)
        return
    if args.table:
        results = [r for f in args.table.split(",") for r in json.load(open(f))]
        print(table(results))
        if args.plot:
            plot(results, args.plot)
        return
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sets.split(","):
            results.append(run_set(name, tmp, args.keep))
            print(json.dumps(results[-1], default=str), flush=True)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(results, f, indent=1, default=str)
    print(table(results))


if __name__ == "__main__":
    main()
