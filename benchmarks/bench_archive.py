"""Batch archival of the shared simulation/animation caches with `vcm.archive.archive`.

    python benchmarks/bench_archive.py [--out /tmp/vcm-archive-bench] [--time-budget 90]
        [--max-error-percent 0.1]

Archives warp-cloth-bunny (301 frames), warp-softbody-twist (151, tetrahedra), elastic-cow
(204) and chicken-crossing (400, 41 components): four topologies, so four models are trained
(``--time-budget`` seconds each). Prints per-cache source size, stream size, ratio, bits per
vertex per frame, verified max error and the bound, then the totals including the models,
wall time and peak memory; then per-frame Draco and temporal-delta coding at the same bound.
Starts from an empty output directory unless ``--reuse``.

    python benchmarks/bench_archive.py --workers 0,1,2 [--epochs 4] [--time-budget S]

Scaling instead: eight caches of two topologies (four slices each of warp-cloth-bunny and
warp-softbody-twist, written as NPZ under ``--out``) archived once per entry of ``--workers``
(0: in-process, N: a Dask LocalCluster of N worker processes), each into a fresh archive, in
one run. Prints wall time, the time inside the tasks (training per topology, compress +
verify per cache) and the per-frame cost the docs' estimate for large batches rests on.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import resource
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _data import DATA  # noqa: E402

from vcm.archive import archive  # noqa: E402
from vcm.codec.bench import draco_matched_max_error  # noqa: E402
from vcm.codec.delta import DeltaCodec  # noqa: E402
from vcm.codec.draco import DracoCodec  # noqa: E402
from vcm.formats import read_sequence  # noqa: E402

SCALING_SOURCES = (("warp-cloth-bunny/cloth_euler_300.npz", "faces"),
                   ("warp-softbody-twist/softgrid_150.npz", "tets"))


def scaling_caches(out: str, per_topology: int = 4) -> list[str]:
    """``per_topology`` consecutive slices of each scaling source, as NPZ files under ``out``."""
    import numpy as np

    os.makedirs(out, exist_ok=True)
    paths = []
    for rel, cells in SCALING_SOURCES:
        with np.load(DATA / rel) as z:
            pos, cel = z["positions"], z[cells]
        stem = os.path.basename(rel).split(".")[0]
        for k, block in enumerate(np.array_split(pos, per_topology)):
            paths.append(os.path.join(out, f"{stem}-part{k}.npz"))
            np.savez(paths[-1], positions=block, **{cells: cel})
    return paths


def scaling(args: argparse.Namespace) -> None:
    """Wall time of one batch per worker count (see the module docstring)."""
    if not all((DATA / rel).exists() for rel, _ in SCALING_SOURCES):
        sys.exit(f"the scaling caches are not under {DATA}")
    counts = [int(w) for w in args.workers.split(",")]
    srcs = scaling_caches(os.path.join(args.out, "sources"))
    frames = {s: read_sequence(s).n_frames for s in srcs}
    rows = []
    for n in counts:
        out = os.path.join(args.out, f"archive-{n}")
        shutil.rmtree(out, ignore_errors=True)
        lines: list[str] = []
        t0 = time.perf_counter()
        res = archive(srcs, out, time_budget=args.time_budget, epochs=args.epochs,
                      workers=n or None, max_error_percent=args.max_error_percent,
                      log=lines.append)
        wall = time.perf_counter() - t0
        fits = [float(m) for m in re.findall(r"trained \d+ epochs in ([\d.]+) s", "\n".join(lines))]
        vf = sum(e.frames * e.vertices for e in res.written)
        comp = sum(e.seconds for e in res.written)
        t = res.totals()
        rows.append((n, wall, fits, comp, vf, res, t))
        print(f"workers {n}: wall {wall:.1f} s, {len(res.written)} archived, {len(res.failed)} "
              f"failed", flush=True)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    train = (f"{args.epochs} epochs" if args.epochs else f"{args.time_budget:.0f} s") + " per topology"
    print(f"\n{stamp}, {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; {len(srcs)} caches ({sum(frames.values())} frames) of 2 "
          f"topologies; training {train}; bound {args.max_error_percent} % of each diagonal\n")
    print("| workers | wall (s) | training, per topology (s) | compress + verify, all caches (s) "
          "| per vertex-frame (us) | archived | sources -> streams + models |")
    print("|---|---|---|---|---|---|---|")
    for n, wall, fits, comp, vf, res, t in rows:
        print(f"| {n or 'in-process'} | {wall:.1f} | {' + '.join(f'{f:.1f}' for f in fits)} | "
              f"{comp:.1f} | {1e6 * comp / max(vf, 1):.2f} | {len(res.written)}/{len(srcs)} | "
              f"{t['source_bytes'] / 2**20:.1f} MiB -> {t['stream_bytes'] / 2**20:.2f} + "
              f"{t['model_bytes'] / 2**20:.2f} MiB |")


def matched(make, positions, bound: float, measure: bool = True) -> tuple[int | None, int]:
    """Smallest bit depth (8..20) whose max coordinate error is within ``bound``, and the bytes
    it takes (neither baseline has a model to store). ``measure``: decode and compare; else
    Draco's grid bound (half a cell of the largest extent; its default mode reorders and may
    merge vertices, so decoded points cannot always be matched back one to one)."""
    for bits in range(8, 21):
        if not measure and draco_matched_max_error(positions, bits) > bound:
            continue
        codec = make(bits)
        data = codec.compress(positions)
        if measure:
            err = float(abs(codec.decompress(data).astype("float64") - positions).max())
            if err > bound:
                continue
        return bits, len(data)
    return None, 0

SOURCES = ["warp-cloth-bunny/cloth_euler_300.npz", "warp-softbody-twist/softgrid_150.npz",
           "elastic-cow/frames.tar.xz", "chicken-crossing/frames.tar.xz"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="/tmp/vcm-archive-bench")
    ap.add_argument("--time-budget", type=float, default=90.0)
    ap.add_argument("--max-error-percent", type=float, default=0.1)
    ap.add_argument("--reuse", action="store_true",
                    help="keep an existing --out archive (a rerun skips what is done; for "
                         "re-measuring the baselines)")
    ap.add_argument("--workers", metavar="N,N,...",
                    help="scaling mode: wall time of eight caches per worker count (0: in-process)")
    ap.add_argument("--epochs", type=int, help="train exactly this many epochs per topology "
                    "(fixed work, so worker counts compare; overrides --time-budget's default)")
    args = ap.parse_args()
    if args.workers:
        if args.epochs is None and "--time-budget" not in sys.argv:
            args.time_budget = None
            args.epochs = 4
        scaling(args)
        return
    srcs = [str(DATA / s) for s in SOURCES if (DATA / s).exists()]
    if not srcs:
        sys.exit(f"no shared caches under {DATA}")
    if not args.reuse:
        shutil.rmtree(args.out, ignore_errors=True)
    t0 = time.perf_counter()
    res = archive(srcs, args.out, time_budget=args.time_budget, epochs=args.epochs,
                  max_error_percent=args.max_error_percent, log=lambda m: print("  " + m, flush=True))
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"\n{stamp}, {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; time budget {args.time_budget:.0f} s per topology, bound "
          f"{args.max_error_percent} % of each cache's bbox diagonal\n")
    print("| cache | frames | vertices | source | stream | ratio | bpvf | max error (bound) | "
          "max error, % of diagonal | seconds (compress + verify) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for e in sorted(res.entries, key=lambda e: e.name):
        print(f"| {e.name} | {e.frames} | {e.vertices} | {e.source_bytes / 2**20:.2f} MiB | "
              f"{e.stream_bytes / 2**10:.1f} KiB | {e.source_bytes / e.stream_bytes:.1f}x | "
              f"{e.bpvf:.2f} | {e.max_error:.4g} ({e.max_error_bound:.4g}) | "
              f"{100 * e.max_error / e.bbox_diagonal:.3f} % | {e.seconds:.1f} |")
    print("\nBaselines at the same bound (smallest bit depth whose max error is within it):\n")
    print("| cache | vcm stream | + its decoder | Draco per frame (bits) | temporal delta (bits) |")
    print("|---|---|---|---|---|")
    tot = {"draco": 0, "delta": 0}
    decoders = {}
    for e in sorted(res.entries, key=lambda e: e.name):
        seq = read_sequence(e.source)
        pos = seq.positions
        dbits, dbytes = matched(lambda b, t=seq.topology: DracoCodec.for_topology(t, bits=b), pos,
                                e.max_error_bound, measure=False)
        tbits, tbytes = matched(lambda b: DeltaCodec(bits=b), pos, e.max_error_bound)
        tot["draco"] += dbytes
        tot["delta"] += tbytes
        dec = os.path.getsize(os.path.join(args.out, e.model))
        decoders[e.model] = dec
        print(f"| {e.name} | {e.stream_bytes / 2**10:.1f} KiB | {(e.stream_bytes + dec) / 2**10:.1f} "
              f"KiB | {dbytes / 2**10:.1f} KiB ({dbits}) | {tbytes / 2**10:.1f} KiB ({tbits}) |")
    t = res.totals()
    print(f"\ntotals: vcm {(t['stream_bytes'] + t['model_bytes']) / 2**20:.2f} MiB (streams "
          f"{t['stream_bytes'] / 2**20:.2f} + decoders {t['model_bytes'] / 2**20:.2f}), Draco "
          f"{tot['draco'] / 2**20:.2f} MiB, temporal delta {tot['delta'] / 2**20:.2f} MiB")
    print(f"\ntotal: sources {t['source_bytes'] / 2**20:.2f} MiB -> streams "
          f"{t['stream_bytes'] / 2**20:.2f} MiB + {len(res.models)} models "
          f"{t['model_bytes'] / 2**20:.2f} MiB = {t['ratio']:.1f}x; streams alone "
          f"{t['source_bytes'] / max(t['stream_bytes'], 1):.1f}x; {len(res.failed)} failed; "
          f"wall {wall:.0f} s (training included); peak RSS {peak:.0f} MiB")
    for src, msg in res.failed:
        print(f"failed: {src}: {msg}")


if __name__ == "__main__":
    main()
