"""USD reader/writer speed and size on the repository's demo cache, against NPZ.

Reads ``data/warp-cloth-bunny-121.npz`` (121 frames, 2,145 vertices, 4,096 triangles), then
times (median over ``--repeat`` runs) writing it with :func:`vcm.formats.write_sequence` as
``.npz``, ``.usdc`` and ``.usda``, and reading each back whole
(``read_sequence(path).positions``, file opening included). Checks that every read returns
the cache's exact positions and topology hash before printing. Needs usd-core.

Run: ``python benchmarks/bench_usd.py [--repeat 3] [--frames 121]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from vcm.formats import MeshSequence, read_sequence, write_sequence

DEMO = Path(__file__).resolve().parents[1] / "data" / "warp-cloth-bunny-121.npz"


def timed(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames", type=int, default=121)
    args = ap.parse_args()
    src = read_sequence(DEMO)
    positions = src.read(0, args.frames)
    seq = MeshSequence.from_arrays(positions, src.topology, frame_rate=30.0)
    t, v = positions.shape[:2]
    print(f"{DEMO.name}: {t} frames, {v} vertices, {src.topology.n_cells} "
          f"{src.topology.kind.value}s; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}")
    print("| format | write ms | read ms | read ms/frame | MiB |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for ext in (".npz", ".usdc", ".usda"):
            out = Path(tmp) / f"cache{ext}"
            w = timed(lambda out=out: write_sequence(seq, out), args.repeat)
            back = read_sequence(out)
            assert np.array_equal(back.positions, positions), ext
            assert back.topology.same_as(src.topology) and back.frame_rate == 30.0, ext
            del back  # a live stage keeps its layer open: the timed reads must parse afresh
            r = timed(lambda out=out: read_sequence(out).positions, args.repeat)
            print(f"| {ext} | {w * 1e3:.0f} | {r * 1e3:.0f} | {r * 1e3 / t:.2f} | "
                  f"{out.stat().st_size / 2**20:.2f} |")


if __name__ == "__main__":
    main()
