"""Paired size and encode CPU of the segment decision: ``references="off"`` (one chunk per
64-frame group, the bytes of the commit before stream version 5) against ``"auto"``, and
optionally against the ``"auto"`` of another commit's ``vcm/codec/encoder.py`` loaded beside
the tree's (``--old-encoder``, e.g. ``git show 5953ad7:vcm/codec/encoder.py > /tmp/old.py``),
on the same kernel build. Alternating in one process, ``threads=1``, CPU time
(``time.process_time``), min of the warm runs; each stream of the warm-up round is decoded and
checked within E. One JSON line per (set, bound). The script behind docs/bench/rate.md's
"The segment decision's cost"."""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rate_breakdown as B  # noqa: E402

import vcm.codec.encoder as tree_encoder  # noqa: E402
from vcm.codec import CodecParams, open_stream  # noqa: E402

BOUNDS = {"0.1%": 1e-3, "0.5%": 5e-3, "1%": 1e-2}


def _load_encoder(path: str):
    """Another version of encoder.py as a module of the vcm.codec package (its relative imports
    resolve against the tree's package)."""
    spec = importlib.util.spec_from_file_location("vcm.codec._bench_old_encoder", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="all", help="comma-separated set names, or all")
    ap.add_argument("--bounds", default="0.5%,1%", help=f"comma-separated, of {', '.join(BOUNDS)}")
    ap.add_argument("--reps", type=int, default=5, help="warm runs per variant (after one warm-up)")
    ap.add_argument("--old-encoder", help="another encoder.py to time as 'old'")
    a = ap.parse_args()
    variants = [("off", tree_encoder, "off")]
    if a.old_encoder:
        variants.append(("old", _load_encoder(a.old_encoder), "auto"))
    variants.append(("new", tree_encoder, "auto"))
    names = list(B.SETS) if a.sets == "all" else a.sets.split(",")
    for name in names:
        seq = B._read(name)
        x = np.concatenate([b for _, b in seq.chunks(64)])
        diag = B._diag(x)
        for label in a.bounds.split(","):
            e = BOUNDS[label] * diag
            res: dict[str, dict] = {}
            for rep in range(a.reps + 1):
                for key, mod, refs in variants:
                    buf = io.BytesIO()
                    t0 = time.process_time()
                    r = mod.compress(x, None, buf, CodecParams(max_error=e, references=refs, threads=1),
                                     topology=seq.topology)
                    cpu = time.process_time() - t0
                    d = res.setdefault(key, {"bpvf": round(r.bpvf, 4), "chunks": None, "enc": []})
                    if rep == 0:
                        s = open_stream(buf.getvalue())
                        if float(np.abs(s.read(threads=1).astype(np.float64) - x).max()) > e:
                            raise SystemExit(f"{name} {label} {key}: decoded frames break the bound")
                        d["chunks"] = s.header.n_chunks
                    else:
                        d["enc"].append(cpu)
            for d in res.values():
                d["enc"] = round(min(d["enc"]), 4)
            off = res["off"]
            ratios = {f"{k}_x": round(d["enc"] / off["enc"], 2) for k, d in res.items() if k != "off"}
            pct = {f"{k}_pct": round(100 * (d["bpvf"] / off["bpvf"] - 1), 1)
                   for k, d in res.items() if k != "off"}
            print(json.dumps({"set": name, "bound": label, **res, **ratios, **pct}), flush=True)


if __name__ == "__main__":
    main()
