"""Train the autoencoders the codec benchmark uses: one per set, on the first 80 % of frames.

Usage (from the repository root)::

    python benchmarks/train_bench_models.py                 # all four sets
    python benchmarks/train_bench_models.py --sets samba --out /tmp/vcm-bench-models

The benchmark (benchmarks/bench_codecs.py) measures on the last 20 % of frames, so these
models never see the test frames. Writes <out>/<set>.vcmm (float16) and prints the training
time, the bundle's decoder-only size and the validation error (on held-out training frames)
plus the reconstruction error on the unseen test frames.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_codecs import SETS, available_sets  # noqa: E402

from vcm.codec.bench import split_frames  # noqa: E402

BUDGETS = {"dance": 300.0, "samba": 300.0, "warp-cloth-bunny": 200.0,
           "warp-softbody-twist": 200.0}


def _diag(x: np.ndarray) -> float:
    return float(np.linalg.norm(x.max(axis=(0, 1)).astype(np.float64) - x.min(axis=(0, 1))))


def main(argv: list[str] | None = None) -> int:
    from vcm.models import train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", default=list(SETS), choices=list(SETS))
    ap.add_argument("--out", default="/tmp/vcm-bench-models")
    ap.add_argument("--time-budget", type=float, default=None,
                    help="seconds per set (default: 300 for dance/samba, 200 for the others)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, seq in available_sets(args.sets):
        positions = np.asarray(seq.positions, np.float32)
        train_pos, test_pos = split_frames(positions, 0.2)
        budget = args.time_budget or BUDGETS[name]
        log_lines: list[str] = []
        print(f"{name}: {len(train_pos)} train / {len(test_pos)} test frames, "
              f"{positions.shape[1]} vertices, budget {budget:g} s", flush=True)
        t0 = time.perf_counter()
        model = train(train_pos, seq.topology, time_budget=budget, float16=True, progress=False,
                      log=log_lines.append)
        elapsed = time.perf_counter() - t0
        target = out / f"{name}.vcmm"
        model.save(target)
        info = model.info()
        for line in log_lines[-3:]:
            print(f"  log: {line}", flush=True)
        val = {k: v for k, v in info.items() if k.startswith("training_")}
        rec = model.decode(model.encode(test_pos))
        err = np.linalg.norm(rec - test_pos, axis=-1)
        diag = _diag(test_pos)
        print(f"  trained in {elapsed:.1f} s; latent {tuple(model.latent_shape)}; "
              f"decoder-only {len(model.decoder_only_bytes())} B; bundle {target.stat().st_size} B",
              flush=True)
        print(f"  training metadata: {val}", flush=True)
        print(f"  unseen-test reconstruction: mean {err.mean():.4g} "
              f"({100 * err.mean() / diag:.4f} % diag), max vertex {err.max():.4g}", flush=True)
        print(f"  wrote {target}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
