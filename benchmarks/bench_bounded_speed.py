"""Error-bounded encode and decode speed of vcm's model-free stream against Draco-11, side by
side on the same frames in one run (issue 11 item 7).

Usage: ``python benchmarks/bench_bounded_speed.py [--set samba] [--repeat 3]``. Prints frames/s
(best of ``--repeat``), bpvf and the max error for both; the bound is Draco-11's per-frame
error on the sequence.
"""

from __future__ import annotations

import argparse
import io
import time

import numpy as np
from _data import DATA

from vcm.codec import CodecParams, compress, open_stream
from vcm.codec.bench import draco_frame_max_error, machine_description, timestamp
from vcm.codec.draco import DracoCodec
from vcm.formats import read_sequence

SETS = {"samba": DATA / "samba" / "frames.tar.xz", "dance": DATA / "dance" / "frames.tar.xz",
        "warp-cloth-bunny": DATA / "warp-cloth-bunny" / "cloth_euler_300.npz"}


def best(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", default="samba", choices=sorted(SETS))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    seq = read_sequence([SETS[args.set]])
    x = np.asarray(seq.positions, np.float32)
    T, V, _ = x.shape
    e = draco_frame_max_error(x, 11)
    print(f"{timestamp()} on {machine_description()}; {args.set}: {T} frames x {V} vertices, E = {e:.4g}")
    print("| codec | encode fr/s | decode fr/s | bpvf | max error / E |\n|---|---|---|---|---|")
    draco = DracoCodec.for_topology(seq.topology, bits=11)
    te, data = best(lambda: draco.compress(x), args.repeat)
    td, y = best(lambda: draco.decompress(data), args.repeat)
    print(f"| Draco-11 | {T / te:.0f} | {T / td:.0f} | {8 * len(data) / (T * V):.2f} | "
          f"{np.abs(y.astype(np.float64) - x).max() / e:.4f} |")

    def enc() -> bytes:
        buf = io.BytesIO()
        compress(x, None, buf, CodecParams(max_error=e), topology=seq.topology)
        return buf.getvalue()

    enc()  # the traversal is built once per topology and cached: time the steady state
    te, data = best(enc, args.repeat)
    td, y = best(lambda: open_stream(data).read(), args.repeat)
    print(f"| vcm (no model) | {T / te:.0f} | {T / td:.0f} | {8 * len(data) / (T * V):.2f} | "
          f"{np.abs(y.astype(np.float64) - x).max() / e:.4f} |")


if __name__ == "__main__":
    main()
