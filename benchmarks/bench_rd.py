"""The preview table and the rate-distortion curves of docs/preview.md, on the shared sets.

    python benchmarks/bench_rd.py --preview                 # vcm compress --mean-error 0.5% per set
    python benchmarks/bench_rd.py --curves                  # vcm bench per set -> docs/img/rd-SET.png
    python benchmarks/bench_rd.py --preview --model samba=samba.vcmm --sets samba

``--preview`` prints one markdown row per set: the candidate chosen, its self-contained size
(stream with the model embedded), the mean / max error measured on the decoded stream, and the
best size of each kind (none / PCA / the given model) with the reason where a kind was
skipped. ``--curves`` runs :func:`vcm.pipeline.bench` (test frames: the last 20 %; PCA fitted
on the rest; model / basis counted once over ``--frames-per-topology`` frames, default each
sequence's own) and copies each plot to ``docs/img/rd-SET.png`` (the md and json reports stay
in ``--work``). Shared data: ``../shared/data`` (``VCM_SHARED_DATA`` overrides).
"""

from __future__ import annotations

import argparse
import io
import math
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vcm.formats import read_sequence  # noqa: E402
from vcm.pipeline import bench, compress_to_mean_error, load_model  # noqa: E402

SHARED = Path(os.environ.get("VCM_SHARED_DATA", ROOT.parent / "shared" / "data"))
#: The sets of docs/preview.md and where their frames are.
SETS = {
    "samba": "samba/frames.tar.xz",
    "dance": "dance/frames.tar.xz",
    "warp-cloth-bunny": "warp-cloth-bunny/cloth_euler_300.npz",
    "warp-softbody-twist": "warp-softbody-twist/softgrid_150.npz",
}


def _best_of(result, kind: str) -> str:
    cands = [c for c in result.candidates if c.kind == kind]
    measured = [c for c in cands if c.total_bytes and c.met]
    if measured:
        c = min(measured, key=lambda c: c.total_bytes)
        return f"{c.total_bytes:,d} B ({c.name})"
    if cands:
        return "skipped: " + cands[0].note.split(";")[0]
    return "-"


def preview(names: list[str], target: str, models: dict[str, str]) -> None:
    print("| set | frames x vertices | chosen | self-contained | bpvf | mean % | max % | none | PCA | model "
          "| s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        seq = read_sequence([SHARED / SETS[name]])
        model = load_model(models[name]) if name in models else None
        t0 = time.perf_counter()
        res = compress_to_mean_error(seq, io.BytesIO(), target, model=model,
                                     progress=lambda line: print(f"  {line}", file=sys.stderr, flush=True))
        seconds = time.perf_counter() - t0
        c = res.chosen
        print(f"| {name} | {seq.n_frames} x {seq.n_vertices:,d} | {c.name} | {c.total_bytes:,d} B | "
              f"{c.bpvf(seq.n_frames, seq.n_vertices):.4f} | {res.checked_mean_error_pct:.4f} | "
              f"{c.max_error_pct:.4f} | {_best_of(res, 'none')} | {_best_of(res, 'pca')} | "
              f"{_best_of(res, 'ae') if model is not None else 'no model given'} | {seconds:.0f} |", flush=True)
        print(res.table(), file=sys.stderr, flush=True)


def curves(names: list[str], models: dict[str, str], work: Path, frames: int | None, quick: bool) -> None:
    work.mkdir(parents=True, exist_ok=True)
    for name in names:
        seq = read_sequence([SHARED / SETS[name]])
        model = load_model(models[name]) if name in models else None
        prefix = work / f"rd-{name}"
        t0 = time.perf_counter()
        bench(seq, model, output_prefix=prefix, quick=quick, frames_per_topology=frames,
              title=f"{name} ({seq.n_vertices:,d} vertices, {seq.n_frames} frames)",
              progress=lambda line: print(f"  {line}", file=sys.stderr, flush=True))
        shutil.copyfile(prefix.with_name(prefix.name + ".png"), ROOT / "docs" / "img" / f"rd-{name}.png")
        print(f"{name}: {time.perf_counter() - t0:.0f} s, wrote docs/img/rd-{name}.png ({prefix}.md)",
              flush=True)


def _rate_at(points: list[tuple[float, float]], error: float) -> float | None:
    """The rate at mean error ``error``, log-log interpolated between measured (rate, error)
    points of one curve; None outside the curve."""
    pts = sorted(points, key=lambda p: p[1])
    for (r0, e0), (r1, e1) in zip(pts, pts[1:], strict=False):
        if 0 < e0 <= error <= e1 and e1 > e0 and r0 > 0 and r1 > 0:
            t = (math.log(error) - math.log(e0)) / (math.log(e1) - math.log(e0))
            return math.exp(math.log(r0) + t * (math.log(r1) - math.log(r0)))
    return None


def _report_rows(work: Path, name: str) -> tuple[dict, list]:
    import json

    from vcm.codec.bench import Row, count_mesh_once
    from vcm.codec.topology_section import encode_topology

    report = json.loads((work / f"rd-{name}.json").read_text())
    rows = [Row(**r) for r in report["rows"]]
    if report.get("mesh_counted_once") is None:  # a report from before the mesh was counted once
        count_mesh_once(rows, len(encode_topology(read_sequence([SHARED / SETS[name]]).topology)),
                        report["amortise_frames"])
    return report, rows


def readout(names: list[str], work: Path, errors: tuple[float, ...] = (0.02, 0.1, 0.5)) -> None:
    """Per set and codec: the curve's rate at ``errors`` (%), per-topology bytes counted once
    over the set's own frame count, 1,000 and 10,000 frames (one column each)."""
    head = "/".join(f"{e:g}" for e in errors)
    print(f"| set | codec | bpvf at {head} %, N = own | N = 1,000 | N = 10,000 |")
    print("|---|---|---|---|---|")
    for name in names:
        report, rows = _report_rows(work, name)
        for codec in dict.fromkeys(r.codec for r in rows):
            cells = []
            for n in (report["amortise_frames"], 1000, 10000):
                pts = [(8.0 * (r.bytes + r.side_bytes * r.frames / n) / (r.frames * r.vertices),
                        r.mean_error_pct) for r in rows if r.codec == codec]
                rates = (_rate_at(pts, e) for e in errors)
                cells.append(" / ".join("-" if r is None else f"{r:.3g}" for r in rates))
            own = report["amortise_frames"]
            print(f"| {name} | {codec} | {cells[0]} (N = {own}) | {cells[1]} | {cells[2]} |")


def replot(names: list[str], work: Path, frames: int | None) -> None:
    """Plots again from ``work``'s json reports (mesh counted once where a report predates it;
    rates over ``frames``, default the report's own count), to docs/img/rd-SET.png."""
    from vcm.codec.bench import RD_PLOT_RANGE, plot_rd

    for name in names:
        report, rows = _report_rows(work, name)
        n = frames or report["amortise_frames"]
        for r in rows:
            r.bpvf_amortised = 8.0 * (r.bytes + r.side_bytes * r.frames / n) / (r.frames * r.vertices)
        suffix = "" if frames is None else f"-{frames}"
        plot_rd(rows, ROOT / "docs" / "img" / f"rd-{name}{suffix}.png", title=report["title"],
                amortise_frames=n, error_range=RD_PLOT_RANGE)
        print(f"wrote docs/img/rd-{name}{suffix}.png (N = {n})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", nargs="*", choices=list(SETS), help="default: all four")
    ap.add_argument("--preview", action="store_true", help="the --mean-error table")
    ap.add_argument("--curves", action="store_true", help="the rate-distortion plots")
    ap.add_argument("--target", default="0.5%", help="mean-error target of --preview")
    ap.add_argument("--model", action="append", default=[], metavar="SET=MODEL.vcmm")
    ap.add_argument("--frames-per-topology", type=int, help="default: each sequence's own frame count")
    ap.add_argument("--work", default="/tmp/vcm-rd", help="where --curves writes the md / json reports")
    ap.add_argument("--quick", action="store_true", help="fewer curve points")
    ap.add_argument("--replot", action="store_true", help="plots again from --work's json reports")
    ap.add_argument("--readout", action="store_true", help="each curve's rate at 0.02 / 0.1 / 0.5 %% (json)")
    args = ap.parse_args(argv)
    names = args.sets or list(SETS)
    missing = [n for n in names if not (SHARED / SETS[n]).exists()]
    if missing:
        print(f"shared data missing: {', '.join(missing)} (looked in {SHARED})", file=sys.stderr)
        return 2
    models = dict(m.split("=", 1) for m in args.model)
    if args.preview:
        preview(names, args.target, models)
    if args.curves:
        curves(names, models, Path(args.work), args.frames_per_topology, args.quick)
    if args.replot:
        replot(names, Path(args.work), args.frames_per_topology)
    if args.readout:
        readout(names, Path(args.work))
    if not (args.preview or args.curves or args.replot or args.readout):
        ap.print_help()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
