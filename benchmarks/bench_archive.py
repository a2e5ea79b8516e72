"""`vcm archive` against `vcm compress` per cache, SZ3 and Draco at the same bounds (issue 17).

    python benchmarks/bench_archive.py [--sets horse-gallop,samba,dance,elephant-poses]
        [--shots N] [--model-kind auto] [--max-error-percent 0.1 | --max-error E] [--out DIR]

Writes each shared set as an NPZ cache (``--shots N``: split into N consecutive shots, one
cache each: the "many shots of one mesh" case), then, each in a fresh process: `vcm archive`
of all caches, and `vcm compress CACHE --max-error E` of each at the bound the archive's
manifest records. Prints per cache the plain stream and its time, the archive's stream, model
and task time, SZ3 (LORENZO_REG, [T,V,3], absolute bound E) and Draco per frame at the
smallest bit depth within E; then the totals (archive streams + models + manifest against
the plain streams), wall times, peak RSS of each process, and the model choice per topology.

    python benchmarks/bench_archive.py --workers 0,1,2 [--epochs 4] [--time-budget S]

Scaling instead: eight caches of two topologies (four slices each of warp-cloth-bunny and
warp-softbody-twist, written as NPZ under ``--out``) archived with a trained autoencoder per
topology once per entry of ``--workers`` (0: in-process, N: a Dask LocalCluster of N worker
processes), each into a fresh archive, in one run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _data import DATA  # noqa: E402

from vcm.archive import archive  # noqa: E402
from vcm.codec.bench import draco_matched_max_error  # noqa: E402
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
        res = archive(srcs, out, time_budget=args.time_budget, epochs=args.epochs, model_kind="ae",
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


#: The comparison batch: four topologies of 7k-42k vertices (as in issue 17), read from the
#: shared data and written as NPZ caches (float32 positions + faces) before anything is timed.
SOURCES = {"horse-gallop": "horse-gallop/frames.tar.xz", "samba": "samba/frames.tar.xz",
           "dance": "dance/frames.tar.xz", "elephant-poses": "elephant-poses/frames.tar.xz"}
#: Other sets ``--sets`` may name (e.g. with ``--shots``).
MORE_SOURCES = {"chicken-crossing": "chicken-crossing/frames.tar.xz",
                "elastic-cow": "elastic-cow/frames.tar.xz",
                "warp-cloth-bunny": "warp-cloth-bunny/cloth_euler_300.npz"}


def npz_caches(out: str, names: list[str], shots: int = 1) -> list[str]:
    """The named shared sets as NPZ caches under ``out`` (``shots`` > 1: each split into that
    many consecutive shots, one cache each)."""
    import numpy as np

    os.makedirs(out, exist_ok=True)
    paths = []
    for name in names:
        seq = None
        parts = range(shots)
        for k in parts:
            path = os.path.join(out, f"{name}.npz" if shots == 1 else f"{name}-shot{k:02d}.npz")
            if not os.path.exists(path):
                seq = seq or read_sequence(str(DATA / {**SOURCES, **MORE_SOURCES}.get(name, name)))
                pos = np.array_split(seq.positions, shots)[k]
                np.savez(path, positions=pos, faces=seq.topology.cells.reshape(-1, 3))
            paths.append(path)
    return paths


def timed_vcm(*args: str) -> tuple[float, float, str]:
    """Run ``vcm ARGS`` in a fresh process: (wall seconds, peak RSS MiB, stderr+stdout)."""
    import subprocess

    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "vcm", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    out = proc.stdout.read() if proc.stdout else ""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"vcm {' '.join(args)} failed ({proc.returncode}):\n{out[-2000:]}")
    return wall, usage.ru_maxrss / 1024, out


def compare(args: argparse.Namespace) -> None:
    """`vcm archive` of the batch against `vcm compress` of each cache at the bound the
    manifest records, and against SZ3 and Draco at the same bounds (module docstring)."""
    import numpy as np

    from vcm.codec.hpc_baselines import SZ3Codec

    names = args.sets.split(",")
    srcs = npz_caches(os.path.join(args.out, "sources"), names, args.shots)
    arc = os.path.join(args.out, "archive")
    shutil.rmtree(arc, ignore_errors=True)
    extra = ["--model-kind", args.model_kind] + (["--max-error", str(args.max_error)] if args.max_error
                                                 else ["--max-error-percent", str(args.max_error_percent)])
    load0 = os.getloadavg()[0]
    wall_a, rss_a, log = timed_vcm("archive", *srcs, "-o", arc, *extra)
    print(log, flush=True)
    with open(os.path.join(arc, "manifest.json")) as f:
        m = json.load(f)
    entries = {e["source"]: e for e in m["entries"]}
    rows, plain = [], {"bytes": 0, "seconds": 0.0, "rss": 0.0}
    base = {"sz3": 0, "draco": 0}
    for src in srcs:
        e = entries[os.path.abspath(src)]
        out = os.path.join(args.out, f"plain-{e['name']}.vcm")
        wall, rss, _ = timed_vcm("compress", src, "-o", out, "--max-error", repr(e["max_error_bound"]))
        size = os.path.getsize(out)
        plain["bytes"] += size
        plain["seconds"] += wall
        plain["rss"] = max(plain["rss"], rss)
        seq = read_sequence(src)
        pos = np.asarray(seq.positions, np.float32)
        sz3 = len(SZ3Codec(e["max_error_bound"], layouts=("[T,V,3]",), options=("LORENZO_REG",)).compress(pos))
        dbits, dbytes = matched(lambda b, t=seq.topology: DracoCodec.for_topology(t, bits=b), pos,
                                e["max_error_bound"], measure=False)
        base["sz3"] += sz3
        base["draco"] += dbytes
        rows.append((e, size, wall, sz3, dbits, dbytes))
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    bound = f"{args.max_error}" if args.max_error else f"{args.max_error_percent} % of each diagonal"
    print(f"\n{stamp}, {platform.machine()}, {os.cpu_count()} cores, load average {load0:.1f} at "
          f"start, {os.getloadavg()[0]:.1f} at end; Python {platform.python_version()}; bound "
          f"{bound}; --model-kind {args.model_kind}\n")
    print("| cache | frames x vertices | bound | `vcm compress` | (s) | archive stream | model | "
          "(s, compress + verify) | SZ3 LORENZO_REG | Draco (bits) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for e, size, wall, sz3, dbits, dbytes in rows:
        print(f"| {e['name']} | {e['frames']} x {e['vertices']} | {e['max_error_bound']:.4g} | "
              f"{size / 1024:.1f} KiB | {wall:.1f} | {e['stream_bytes'] / 1024:.1f} KiB | "
              f"{e['model'] or '-'} | {e['seconds']:.1f} | {sz3 / 1024:.1f} KiB | "
              f"{dbytes / 1024:.1f} KiB ({dbits}) |")
    streams = sum(e["stream_bytes"] for e in m["entries"])
    models = sum(os.path.getsize(os.path.join(arc, r)) for r in set(m["models"].values()))
    manifest = os.path.getsize(os.path.join(arc, "manifest.json"))
    total = streams + models + manifest
    print(f"\narchive: streams {streams} + models {models} + manifest {manifest} = {total} bytes; "
          f"`vcm compress` streams {plain['bytes']} bytes: **{total / plain['bytes']:.3f}x**; "
          f"SZ3 {base['sz3']} bytes ({base['sz3'] / total:.2f}x the archive), Draco "
          f"{base['draco']} bytes ({base['draco'] / total:.2f}x)")
    print(f"time: archive {wall_a:.1f} s (one process) vs `vcm compress` {plain['seconds']:.1f} s "
          f"(one process per cache, summed): **{wall_a / plain['seconds']:.2f}x**")
    print(f"peak RSS: archive {rss_a:.0f} MiB, `vcm compress` at most {plain['rss']:.0f} MiB")
    for topo, row in m["topologies"].items():
        print(f"topology {topo[:12]} ({row['caches']} caches): {row.get('summary') or row['kind']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="/tmp/vcm-archive-bench")
    ap.add_argument("--sets", default=",".join(SOURCES), help="shared sets (comma separated)")
    ap.add_argument("--shots", type=int, default=1, help="split each set into this many caches")
    ap.add_argument("--model-kind", default="auto", choices=("auto", "none", "pca", "ae"))
    ap.add_argument("--max-error", type=float, help="one bound in data units for every cache")
    ap.add_argument("--time-budget", type=float, default=None)
    ap.add_argument("--max-error-percent", type=float, default=0.1)
    ap.add_argument("--workers", metavar="N,N,...",
                    help="scaling mode: wall time of eight caches per worker count (0: in-process)")
    ap.add_argument("--epochs", type=int, help="scaling mode: train exactly this many epochs per "
                    "topology (fixed work, so worker counts compare)")
    args = ap.parse_args()
    if args.workers:
        if args.epochs is None and args.time_budget is None:
            args.epochs = 4
        scaling(args)
        return
    compare(args)


if __name__ == "__main__":
    main()
