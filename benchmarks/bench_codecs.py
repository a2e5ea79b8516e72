"""Rate–distortion table and plot per data set: Draco (both modes), PCA, temporal delta,
SZ3 and ZFP, and optionally a trained autoencoder (``--model x.vcmm``).

Usage (from the repository root)::

    python benchmarks/bench_codecs.py                    # the four default sets
    python benchmarks/bench_codecs.py --sets samba --model samba=models/samba.vcmm
    python benchmarks/bench_codecs.py --hpc              # docs/bench/hpc-baselines.md
    python benchmarks/bench_codecs.py --hpc --rate       # docs/bench/rate.json, rate-tables.md
    python benchmarks/bench_codecs.py --kernel           # docs/bench/kernel.md

``--kernel``: vcm without a model (``vcm.codec.compress`` / ``open_stream(...).read()``, one
process) against SZ3 LORENZO_REG on ``[T, V, 3]`` (one pass, its own bound) at Draco-11's max
error, 0.1 % and 1 % of the diagonal, and lossless against fpzip and pcodec: bpvf and MB/s of
float32 positions, best of ``--repeat`` runs (a shared machine: the load is printed).

``--hpc --rate``: issue 19's figures (benchmarks/bench_rate_breakdown.py): every shared
sequence at Draco-11's bound, 0.1 % and 1 % of the diagonal and lossless, and where the bits of
each vcm stream go; ``--sets`` and ``--quick`` bound the run time.

``--hpc``: every baseline at Draco-11's per-coordinate max error on whole sequences (six
sets by default, nothing trained; PCA fitted on the frames it codes, ``--no-pca`` skips it),
one table per set plus a summary of rates relative to Draco-11.

Fitted codecs (PCA, the autoencoder) train on the first 80 % of frames and are measured on
the last 20 % (unseen); every codec is measured on the same last 20 %. Writes
docs/bench/<set>.md, docs/bench/<set>.png and docs/bench/<set>.json (the rows).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from vcm.codec.bench import (
    Row,
    bench_sequence,
    bound_matched_codecs,
    draco_frame_max_error,
    machine_description,
    markdown_table,
    run_bench,
    split_frames,
    timestamp,
)
from vcm.formats import read_sequence
from vcm.formats.atomic import atomic_write

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
SETS = {
    "dance": DATA / "dance" / "frames.tar.xz",
    "samba": DATA / "samba" / "frames.tar.xz",
    "warp-cloth-bunny": DATA / "warp-cloth-bunny" / "cloth_euler_300.npz",
    "warp-softbody-twist": DATA / "warp-softbody-twist" / "softgrid_150.npz",
}
EXTRA_SETS = {
    "horse-gallop": DATA / "horse-gallop" / "frames.tar.xz",
    "elastic-cow": DATA / "elastic-cow" / "frames.tar.xz",
}
ALL_SETS = {**SETS, **EXTRA_SETS}
HPC_SETS = ["dance", "samba", "horse-gallop", "elastic-cow", "warp-cloth-bunny", "warp-softbody-twist"]


def available_sets(names: list[str]):
    """``(name, MeshSequence)`` for each named set whose data is present (others: a note)."""
    for name in names:
        path = ALL_SETS[name]
        if not path.exists():
            print(f"skip {name}: {path} not found", file=sys.stderr)
            continue
        yield name, read_sequence([path])


def _summary(rows: list, bounds: dict[str, dict]) -> str:
    """Per set: total bpvf (side bytes such as a PCA basis counted in full: the sequence is
    coded whole) and its ratio to Draco-11 default; the chosen layout where there is one.
    Where a codec has several rows (Delta at two grids), the smallest within the bound."""
    def kind(name: str) -> str:  # Draco's point-cloud mode and both PCA fits share a column
        return re.sub(r" \((points|in-sample|held-out)\)", "", name)

    def total(r) -> float:
        return 8.0 * (r.bytes + r.side_bytes) / (r.frames * r.vertices)

    names = [n for n in dict.fromkeys(kind(r.codec) for r in rows) if not n.endswith("(chosen only)")]
    head = "| set | E (% diag) | " + " | ".join(names) + " |"
    lines = [head, "|" + "---|" * (len(names) + 2)]
    for ds, b in bounds.items():
        ref = next((r for r in rows if r.dataset == ds and kind(r.codec) == "Draco default"), None)
        cells = []
        for n in names:
            mine = [r for r in rows if r.dataset == ds and kind(r.codec) == n]
            if not mine:
                cells.append("–")
                continue
            within = [r for r in mine if r.max_error <= b["max_error"] + b["slack"]]
            r = min(within or mine, key=total)
            extra = [f"{total(r) / total(ref):.2f}x" if ref is not None else ""]
            if len(mine) > 1:
                extra.append(r.setting)
            elif "[" in r.setting:  # the layout (and predictor) an HPC codec chose
                extra.append(r.setting[r.setting.index("["):])
            over = "" if within else " **over E**"
            cells.append(f"{total(r):.2f} ({', '.join(e for e in extra if e)}){over}")
        lines.append(f"| {ds} | {b['max_error']:.3g} ({b['pct']:.4f} %) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def render_hpc(result: dict) -> str:
    """The hpc-baselines markdown from :func:`hpc_report`'s JSON (``--render`` redoes it)."""
    rows = [Row(**d) for d in result["rows"]]
    bounds = result["bounds"]
    slack = max((max(r.max_error - bounds[r.dataset]["max_error"], 0) / bounds[r.dataset]["max_error"]
                 for r in rows if r.codec.startswith(("Draco", "Delta"))
                 and r.max_error <= bounds[r.dataset]["max_error"] + bounds[r.dataset]["slack"]),
                default=0.0)
    sections = [f"## {ds} ({b['frames']} frames, {b['vertices']} vertices)\n\n"
                f"E = {b['max_error']:.4g}\n\n{markdown_table([r for r in rows if r.dataset == ds])}"
                for ds, b in bounds.items()]
    return (f"# SZ3 and ZFP against Draco at equal max error\n\n{result['date']} on "
            f"{result['machine']}, a 2-core VM shared with other jobs (timings are indicative). "
            "Reproduce: `python benchmarks/bench_codecs.py --hpc`. The same anchors at 0.1 % and 1 % of "
            "the diagonal and lossless, with where each vcm stream's bits go: [rate.md](rate.md) "
            "(`--hpc --rate`).\n\n"
            "Each set twice: the whole sequence, and its last 20 % of frames (the `vcm bench` "
            "test split); every codec codes the same frames. E = Draco-11's per-coordinate "
            "max error bound on the frames coded (half the largest frame's quantisation step: Draco "
            "quantises each frame over its largest bbox extent into 2^11 - 1 steps). Draco and "
            "Delta dequantise in float32 and land up to 4 float32 ulps of the coordinates over "
            f"their nominal bound (here at most {slack:.1e} E), which counts as within E; SZ3 and "
            "ZFP are held to E exactly. SZ3 and ZFP run at absolute bound / tolerance E, try the "
            "layouts [T,V,3], [3,T,V], [V,3,T] (SZ3 also LORENZO_REG and INTERP_LORENZO), verify "
            "each candidate's decoded max error and keep the smallest within E; the chosen one "
            "is in the setting column. Their encode speed includes that search (6 SZ3 "
            "candidates, 3 ZFP), the 'SZ3 (chosen only)' row is one pass. 'ZFP (calibrated)' "
            "doubles the tolerance while the decoded max error stays within E. Delta = temporal "
            "delta coder at Draco's 11 bits and at the coarsest grid within E (its grid spans "
            "the bounding cube of the frames coded). PCA K=32 + max-error: on the whole "
            "sequence fitted on the frames it codes (in-sample), on the last 20 % fitted on the "
            "first 80 % (held-out); its basis is part of the cost: the summary counts it in full, "
            "the tables' second rate column over 1,000 frames. bpvf = 8 x bytes / (frames x "
            "vertices); errors in data units and % of the bbox diagonal.\n\n"
            + "".join(f"{n}.\n\n" for n in result.get("notes", []))
            + "## Summary: bpvf including side bytes (x Draco-11 default)\n\n"
            + _summary(rows, bounds) + "\n" + "\n".join(sections))


def hpc_report(names: list[str], out: Path, pca: bool = True) -> str:
    """Every baseline at Draco-11's max error on each whole sequence; writes
    ``out/hpc-baselines.json`` (rows, bounds) and ``.md``; returns the md."""
    rows, notes, bounds = [], [], {}
    for name, seq in available_sets(names):
        whole = np.asarray(seq.positions, np.float32)
        train, test = split_frames(whole, 0.2)
        # Whole sequence (PCA in-sample), then the last 20 % as in `vcm bench` (PCA fitted on
        # the first 80 %: held-out).
        for ds, x, fit in ((name, whole, None), (f"{name}, last 20 %", test, train)):
            codecs = bound_matched_codecs(seq.topology, x, 11, notes, pca_k=32 if pca else None,
                                          train=fit)
            rows += run_bench(x, None, seq.topology, codecs, dataset=ds,
                              progress=lambda s, n=ds: print(f"  {n}: {s}", flush=True))
            sz3 = next((c for c in codecs if c.name == "SZ3"), None)
            if sz3 is not None:  # the chosen configuration alone: single-pass encode speed
                layout, pred = sz3.last_choice.split(" ")
                again = type(sz3)(sz3.max_error, layouts=(layout,), options=(pred,))
                again.name = "SZ3 (chosen only)"
                rows += run_bench(x, None, seq.topology, [again], dataset=ds)
            bound = draco_frame_max_error(x, 11)
            diag = float(np.linalg.norm(x.max(axis=(0, 1)).astype(np.float64) - x.min(axis=(0, 1))))
            bounds[ds] = {"max_error": bound, "pct": 100 * bound / diag, "frames": len(x),
                          "vertices": x.shape[1],
                          "slack": 4 * float(np.spacing(np.abs(x).max()))}  # float32 decoders
    result = {"date": timestamp(), "machine": machine_description(),
              "notes": list(dict.fromkeys(notes)), "bounds": bounds,
              "rows": [r.as_dict() for r in rows]}
    with atomic_write(out / "hpc-baselines.json", "w") as f:
        json.dump(result, f, indent=1)
    md = render_hpc(result)
    with atomic_write(out / "hpc-baselines.md", "w") as f:
        f.write(md)
    return md


def _best_time(fn, repeat: int):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _vcm_row(x: np.ndarray, topology, e: float, repeat: int, tmp: Path) -> tuple[float, float, float]:
    """(bpvf, encode s, decode s) of vcm without a model at max error ``e`` (0: lossless)."""
    from vcm.codec import CodecParams, compress, open_stream

    p = tmp / "k.vcm"
    te, _ = _best_time(lambda: compress(x, None, p, CodecParams(max_error=e), topology=topology), repeat)
    td, y = _best_time(lambda: open_stream(p).read(), repeat)
    if e == 0:
        assert y.tobytes() == x.tobytes(), "lossless round trip is not bit-exact"
    else:
        assert np.abs(y.astype(np.float64) - x).max() <= e, "bound broken"
    return 8 * p.stat().st_size / (x.shape[0] * x.shape[1]), te, td


def _sz3_row(x: np.ndarray, e: float, repeat: int) -> tuple[float, float, float]:
    import pysz

    conf = pysz.szConfig()
    conf.errorBoundMode = pysz.szErrorBoundMode.ABS
    conf.absErrorBound = float(e)
    conf.cmprAlgo = pysz.szAlgorithm.LORENZO_REG
    conf.openmp = False
    te, (comp, _) = _best_time(lambda: pysz.sz.compress(x, conf), repeat)
    td, (y, _) = _best_time(lambda: pysz.sz.decompress(comp, np.float32, x.shape), repeat)
    err = float(np.abs(y.astype(np.float64) - x).max())
    assert err <= e * (1 + 1e-6) + 4 * float(np.spacing(np.abs(x).max())), "SZ3 bound broken"
    return 8 * comp.nbytes / (x.shape[0] * x.shape[1]), te, td


def _lossless_rows(x: np.ndarray, repeat: int) -> dict[str, tuple[float, float, float]]:
    """(bpvf, encode s, decode s) of each installed lossless anchor: its best layout (searched by
    :class:`vcm.codec.hpc_baselines.LosslessFloatCodec`), timed alone, checked bit for bit."""
    from vcm.codec import hpc_baselines as hpc

    rows = {}
    for codec in hpc.lossless_codecs():
        codec.compress(x)  # the layout search; then one pass of the chosen layout is timed
        chosen = hpc.LosslessFloatCodec(codec.name, layouts=(codec.last_choice,), verify=False)
        te, blob = _best_time(lambda c=chosen: c.compress(x), repeat)
        td, y = _best_time(lambda c=chosen, b=blob: c.decompress(b), repeat)
        assert y.tobytes() == x.tobytes()
        rows[f"{codec.name} {codec.last_choice}"] = (8 * len(blob) / (x.shape[0] * x.shape[1]), te, td)
    return rows


def kernel_report(names: list[str], out: Path, repeat: int = 2) -> str:
    """vcm (no model) against SZ3 at three bounds and against fpzip / pcodec lossless."""
    import os
    import tempfile

    lines = [f"# vcm kernel: rate and speed against SZ3, fpzip, pcodec ({timestamp()})", "",
             f"Machine: {machine_description()}; load average at start {os.getloadavg()[0]:.2f} "
             "(shared 2-core VM: timings are best of "
             f"{repeat} runs in one process). MB/s of float32 positions; bpvf = bits per vertex "
             "per frame. vcm: `compress` / `open_stream(...).read()`, default threads.", "",
             "| set | bound | vcm bpvf | SZ3 bpvf | ratio | vcm enc MB/s | SZ3 enc | vcm dec MB/s | SZ3 dec |",
             "|---|---|---|---|---|---|---|---|---|"]
    loss = ["", "Lossless (bit-exact float32):", "",
            "| set | codec | bpvf | enc MB/s | dec MB/s | vcm / best |", "|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for name, seq in available_sets(names):
            x = np.ascontiguousarray(seq.positions, np.float32)
            mb = x.nbytes / 1e6
            diag = float(np.linalg.norm(x.max(axis=(0, 1)).astype(np.float64) - x.min(axis=(0, 1))))
            for label, e in (("Draco-11", draco_frame_max_error(x, 11)), ("0.1 %", 1e-3 * diag),
                             ("1 %", 1e-2 * diag)):
                v = _vcm_row(x, seq.topology, e, repeat, Path(tmp))
                z = _sz3_row(x, e, repeat)
                lines.append(f"| {name} | {label} ({e:.3g}) | {v[0]:.3f} | {z[0]:.3f} | {v[0] / z[0]:.3f} | "
                             f"{mb / v[1]:.1f} | {mb / z[1]:.1f} | {mb / v[2]:.1f} | {mb / z[2]:.1f} |")
                print(lines[-1], flush=True)
            v = _vcm_row(x, seq.topology, 0.0, repeat, Path(tmp))
            others = _lossless_rows(x, repeat)
            best = min((r[0] for k, r in others.items() if k.startswith(("fpzip", "pcodec"))),
                       default=float("nan"))
            for codec, r in {"vcm": v, **others}.items():
                ratio = f"{v[0] / best:.3f}" if codec == "vcm" else ""
                loss.append(f"| {name} | {codec} | {r[0]:.2f} | {mb / r[1]:.1f} | {mb / r[2]:.1f} | {ratio} |")
                print(loss[-1], flush=True)
    md = "\n".join(lines + loss) + "\n"
    with atomic_write(out / "kernel.md", "w") as f:
        f.write(md)
    return md


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", default=None, metavar="SET",
                    help=f"default: {', '.join(SETS)} (with --hpc: {', '.join(HPC_SETS)}; with --hpc --rate: "
                    "all 13 shared sequences, any of them)")
    ap.add_argument("--hpc", action="store_true",
                    help="all baselines at Draco-11's max error, whole sequences -> hpc-baselines.md")
    ap.add_argument("--no-pca", action="store_true", help="with --hpc: skip the PCA rows")
    ap.add_argument("--rate", action="store_true",
                    help="with --hpc: vcm, Draco-11 and SZ3's best at Draco-11's bound, 0.1 %% and 1 %% of the "
                    "diagonal, lossless against fpzip/pcodec/blosc2/zstd, and where each stream's bits go, "
                    "every shared sequence -> rate.json, rate-tables.md (benchmarks/bench_rate_breakdown.py)")
    ap.add_argument("--render", action="store_true",
                    help="with --hpc: rewrite hpc-baselines.md from hpc-baselines.json, no runs")
    ap.add_argument("--model", action="append", default=[], metavar="SET=MODEL.vcmm",
                    help="trained bundle for a set (repeatable), e.g. samba=models/samba.vcmm")
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench"))
    ap.add_argument("--quick", action="store_true", help="few settings per codec")
    ap.add_argument("--kernel", action="store_true",
                    help="vcm (no model) vs SZ3 at three bounds and vs fpzip/pcodec lossless -> kernel.md")
    ap.add_argument("--repeat", type=int, default=2, help="with --kernel: best of this many runs")
    args = ap.parse_args(argv)
    unknown = set(args.sets or ()) - set(ALL_SETS)
    if unknown and not (args.hpc and args.rate):
        ap.error(f"unknown sets {sorted(unknown)}; choose from {', '.join(ALL_SETS)}")
    if args.kernel:
        kernel_report(args.sets or list(SETS), Path(args.out), args.repeat)
        print(f"wrote {Path(args.out) / 'kernel.md'}")
        return 0
    if args.hpc and args.rate:
        import bench_rate_breakdown  # beside this script

        rate_args = ["--out", args.out] + (["--sets", *args.sets] if args.sets else [])
        return bench_rate_breakdown.main(rate_args + (["--quick"] if args.quick else [])
                                         + (["--render"] if args.render else []))
    if args.hpc and args.render:
        out = Path(args.out)
        md = render_hpc(json.loads((out / "hpc-baselines.json").read_text()))
        with atomic_write(out / "hpc-baselines.md", "w") as f:
            f.write(md)
    elif args.hpc:
        hpc_report(args.sets or HPC_SETS, Path(args.out), pca=not args.no_pca)
    if args.hpc:
        print(f"wrote {Path(args.out) / 'hpc-baselines.md'}")
        return 0
    models = dict(m.split("=", 1) for m in args.model)
    for name, seq in available_sets(args.sets or list(SETS)):
        model = None
        if name in models:
            from vcm.models.bundle import ModelBundle  # optional: needs onnxruntime only

            model = ModelBundle.load(models[name])
        out = Path(args.out)
        bench_sequence(seq.positions, seq.topology, model, test_fraction=0.2,
                       output_prefix=out / name, quick=args.quick,
                       title=f"{name} ({seq.n_vertices} vertices)",
                       progress=lambda s: print(f"  {s}", flush=True))
        print(f"wrote {out / (name + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
