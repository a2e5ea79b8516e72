"""Rigid grid-first blocks (stream version 9, docs/format.md §3.3.9): vcm's bytes, stream version
and encode / decode CPU at Draco-11's bound, 0.1 % and 1 % of the diagonal, per set (no model),
each stream decoded and checked within its bound. docs/bench/rate.md "Rigid grid-first blocks".

Usage (from the repository root; run it once per tree to compare, e.g. a ``git archive`` of the
commit before in another folder with ``PYTHONPATH`` pointing there)::

    nice -n 10 python benchmarks/bench_grid_rigid.py --tag new horse-poses cat-poses lion-poses

One line per set and bound: ``tag set bound bytes N bpvf B vV enc_cpu S dec_cpu S load L``
(CPU from ``time.process_time``, one run: for orientation; pair and repeat runs to compare).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_rate_breakdown import SETS, _diag, _read  # noqa: E402

import vcm  # noqa: E402
from vcm.codec import CodecParams, compress, open_stream  # noqa: E402
from vcm.codec.bench import draco_frame_max_error  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", nargs="*", default=list(SETS))
    ap.add_argument("--tag", default="vcm", help="first word of each line (which tree ran)")
    a = ap.parse_args(argv)
    print(f"# {a.tag} {vcm.__file__}", flush=True)
    for name in a.sets:
        seq = _read(name)
        x = np.ascontiguousarray(seq.positions, np.float32)
        T, V = x.shape[:2]
        diag = _diag(x)
        for label, e in zip(("Draco-11", "0.1 %", "1 %"),
                            (draco_frame_max_error(x, 11), 1e-3 * diag, 1e-2 * diag), strict=True):
            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "a.vcm"
                t0 = time.process_time()
                compress(x, None, p, CodecParams(max_error=e), topology=seq.topology)
                t1 = time.process_time()
                r = open_stream(p)
                y = r.read()
                t2 = time.process_time()
                err = float(np.abs(y.astype(np.float64) - x).max())
                assert err <= e, f"{name}: max error {err:g} over the bound {e:g}"
                n = p.stat().st_size
            print(f"{a.tag} {name} {label} bytes {n} bpvf {8 * n / T / V:.3f} v{r.header.version} "
                  f"enc_cpu {t1 - t0:.2f} dec_cpu {t2 - t1:.2f} load {os.getloadavg()[0]:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
