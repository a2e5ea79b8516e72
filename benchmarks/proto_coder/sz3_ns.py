"""SZ3 (LORENZO_REG, one thread) in CPU ns per value on the window log_stream.py logs.

The reference figure of docs/bench/fast-coder.md: the same 32 frames mid-sequence, the same
bound (``vcm.pipeline.default_max_error`` of the whole set), CPU time (``time.process_time``),
the least of ``--repeats`` compress and decompress calls, and the MB/s of float32 positions
that CPU time gives (4 bytes per value).

Usage (from the repository root)::

    python benchmarks/proto_coder/sz3_ns.py samba warp-cloth-bunny --repeats 7
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _data import DATA, load_sequence  # noqa: E402


def _sequence(name: str) -> tuple[np.ndarray, np.ndarray]:
    """As log_stream.py's (not imported: it switches vcm to the pure path)."""
    if name == "warp-softbody-twist":
        with np.load(next((DATA / name).glob("*.npz"))) as d:
            return np.asarray(d["positions"], np.float32), np.asarray(d["tets"], np.int32)
    return load_sequence(name)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sets", nargs="+")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    import pysz

    from vcm.pipeline import default_max_error

    for name in args.sets:
        x, _ = _sequence(name)
        x = np.ascontiguousarray(x, np.float32)
        bound = default_max_error(x.min(axis=(0, 1)), x.max(axis=(0, 1)))
        start = max(0, len(x) // 2 - args.frames // 2)
        w = np.ascontiguousarray(x[start:start + args.frames])
        conf = pysz.szConfig(w.shape)
        conf.errorBoundMode = pysz.szErrorBoundMode.ABS
        conf.absErrorBound = float(bound)
        conf.cmprAlgo = pysz.szAlgorithm.LORENZO_REG
        conf.openmp = False
        enc = dec = float("inf")
        for _ in range(args.repeats):
            t = time.process_time()
            comp, _ = pysz.sz.compress(w, conf)
            enc = min(enc, time.process_time() - t)
            t = time.process_time()
            y, _ = pysz.sz.decompress(comp, np.float32, w.shape)
            dec = min(dec, time.process_time() - t)
        err = float(np.abs(y.astype(np.float64) - w).max())
        ns_enc, ns_dec = 1e9 * enc / w.size, 1e9 * dec / w.size
        bpvf = 8 * comp.nbytes / (w.shape[0] * w.shape[1])
        print(f"{name}: SZ3 {int(comp.nbytes)} B ({bpvf:.2f} bpvf), max err {err:.3g} <= {bound:.3g}; "
              "CPU ns/value "
              f"encode {ns_enc:.1f} ({4e3 / ns_enc:.0f} MB/s), decode {ns_dec:.1f} ({4e3 / ns_dec:.0f} MB/s), "
              f"min of {args.repeats}, load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
