"""Decode frames/s of the autoencoder streams against Draco and temporal delta, robust to load.

bench_codecs.py times each codec once, at whatever moment of a shared machine's load; here
the same streams are decoded ``--repeats`` times with the codecs interleaved and the best
time kept. Needs the models from train_bench_models.py.

Usage (from the repository root)::

    python benchmarks/bench_decode_speed.py --models /tmp/vcm-bench-models
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_codecs import SETS  # noqa: E402

from vcm.codec.bench import AutoencoderCodec, draco_matched_max_error, split_frames  # noqa: E402
from vcm.codec.delta import DeltaCodec  # noqa: E402
from vcm.codec.draco import DracoCodec  # noqa: E402
from vcm.codec.step_search import DEFAULT_ERROR_MARGIN  # noqa: E402
from vcm.formats import read_sequence  # noqa: E402
from vcm.models.bundle import ModelBundle  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", default=list(SETS), choices=list(SETS))
    ap.add_argument("--models", default="/tmp/vcm-bench-models")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    for name in args.sets:
        seq = read_sequence([SETS[name]])
        _, test = split_frames(np.asarray(seq.positions, np.float32), 0.2)
        codecs = {f"Draco {b} bit": DracoCodec.for_topology(seq.topology, bits=b)
                  for b in (3, 4, 8, 11)}
        codecs["Delta 11 bit"] = DeltaCodec(11)
        for threads in (None, 1):
            m = ModelBundle.load(Path(args.models) / f"{name}.vcmm")
            m.threads = threads
            floor = float(np.linalg.norm(m.decode(m.encode(test)) - test, axis=-1).mean())
            kw = {"model_hash": bytes.fromhex(m.decoder_hash),
                  "topology_hash": bytes.fromhex(m.topology_hash)}
            side = len(m.decoder_only_bytes())
            tag = "" if threads is None else f" ({threads} thread)"
            # The error `vcm compress` aims at by default: the model's own plus a margin.
            codecs[f"AE floor x{DEFAULT_ERROR_MARGIN:g}" + tag] = AutoencoderCodec(
                m.encode, m.decode, m.latent_shape, side, mean_error=floor * DEFAULT_ERROR_MARGIN,
                **kw)
            codecs["AE + max-error (Draco 11 bit)" + tag] = AutoencoderCodec(
                m.encode, m.decode, m.latent_shape, side,
                max_error=draco_matched_max_error(test, 11), **kw)
        data = {k: c.compress(test) for k, c in codecs.items()}
        best = dict.fromkeys(codecs, float("inf"))
        for _ in range(args.repeats):
            for k, c in codecs.items():
                t0 = time.perf_counter()
                c.decompress(data[k])
                best[k] = min(best[k], time.perf_counter() - t0)
        print(f"{name} ({len(test)} test frames, best of {args.repeats}, decode frames/s):")
        for k, t in best.items():
            print(f"  {k:40s} {len(test) / t:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
