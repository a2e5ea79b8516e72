"""Lossless vcm (``max_error=0``) against fpzip and pcodec on the 13 shared sequences (issue 19,
item 3: vcm <= 0.85 x the best of the two): docs/bench/lossless.json and the table of
docs/bench/lossless.md.

Usage (from the repository root)::

    nice -n 10 python benchmarks/bench_lossless.py                  # all 13 sets
    nice -n 10 python benchmarks/bench_lossless.py --sets samba lowpoly-cat-run
    python benchmarks/bench_lossless.py --render                     # the table from the json

Per set (whole sequence, no model, the default parameters): vcm's stream *before* lossless v2
(the same code with :func:`vcm.codec.lossless.choose` and ``choose_temporal`` returning None:
every axis keeps its float32 bit patterns and integer differencing, stream version 4/5, exactly
what vcm wrote before version 6), *0.7.0* (decimal grids and float-domain prediction where they
pay, version 6; :func:`vcm.codec.lossless_rigid.binary_plan` returning None, so no rigid block)
and *after* (the rigid pose predictor where its trial pays, version 8; ``--repeat N``: N runs of
these two, alternated, the least CPU kept); fpzip and pcodec in both layouts ``[T,V,3]`` and
``[V,3,T]`` (the smaller kept), every stream decoded and checked bit for bit. Bytes do not depend
on the machine's load; the CPU seconds (``time.process_time``, one run each) do.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_rate_breakdown import SETS, _read  # the same 13 sets, read the same way

from vcm.codec import CodecParams, compress, lossless, lossless_rigid, open_stream
from vcm.codec import hpc_baselines as hpc
from vcm.codec.bench import machine_description, timestamp
from vcm.formats.atomic import atomic_write

ROOT = Path(__file__).resolve().parents[1]
TARGET = 0.85
OUT = ROOT / "docs" / "bench" / "lossless.json"


def _vcm(x: np.ndarray, topology, path: Path, mapped: bool, rigid: bool = True) -> dict:
    """vcm lossless, with (``mapped``) or without lossless v2, with or without the rigid pose
    predictor (``rigid``; without it: vcm 0.7.0's stream): bytes, version, CPU s."""
    saved = lossless.choose, lossless.choose_temporal, lossless_rigid.binary_plan
    if not mapped:  # the bit patterns, integer differencing everywhere: vcm before version 6
        lossless.choose = lossless.choose_temporal = lambda *a, **k: None
    if not mapped or not rigid:  # no rigid block (its trial needs a binade per axis): before version 8
        lossless_rigid.binary_plan = lambda *a, **k: None
    try:
        t0 = time.process_time()
        compress(x, None, path, CodecParams(max_error=0.0), topology=topology)
        t1 = time.process_time()
    finally:
        lossless.choose, lossless.choose_temporal, lossless_rigid.binary_plan = saved
    r = open_stream(path)
    y = r.read()
    t2 = time.process_time()
    assert y.tobytes() == x.tobytes(), f"{path.name}: lossless round trip is not bit-exact"
    return {"bytes": path.stat().st_size, "version": r.header.version, "encode_cpu_s": t1 - t0,
            "decode_cpu_s": t2 - t1, "coding": r.info()["chunk_coding"]}


def _least(runs: list[dict]) -> dict:
    """The first run's bytes (every run writes the same) with the least CPU seconds of all."""
    assert len({r["bytes"] for r in runs}) == 1
    out = dict(runs[0])
    out["encode_cpu_s"] = min(r["encode_cpu_s"] for r in runs)
    out["decode_cpu_s"] = min(r["decode_cpu_s"] for r in runs)
    out["runs"] = len(runs)
    return out


def _anchor(name: str, x: np.ndarray) -> dict:
    codec = hpc.LosslessFloatCodec(name, hpc.LOSSLESS_LAYOUTS)
    data = codec.compress(x)
    assert codec.decompress(data).tobytes() == x.tobytes(), f"{name}: not bit-exact"
    return {"bytes": len(data), "choice": codec.last_choice}


def run_set(name: str, tmp: Path, repeat: int = 1) -> dict:
    seq = _read(name)
    x = np.ascontiguousarray(seq.positions, np.float32)
    T, V, _ = x.shape
    out = {"frames": T, "vertices": V}
    out["before"] = _vcm(x, seq.topology, tmp / f"{name}.before.vcm", mapped=False)
    v2, after = [], []
    for _ in range(repeat):  # alternated, so both see the same load
        v2.append(_vcm(x, seq.topology, tmp / f"{name}.v2.vcm", mapped=True, rigid=False))
        after.append(_vcm(x, seq.topology, tmp / f"{name}.after.vcm", mapped=True))
    out["v2"], out["after"] = _least(v2), _least(after)
    for codec in ("fpzip", "pcodec"):
        out[codec] = _anchor(codec, x)
    return out


def _bpvf(n: int, s: dict) -> float:
    return 8.0 * n / (s["frames"] * s["vertices"])


def render(result: dict) -> str:
    """The markdown table of docs/bench/lossless.md."""
    lines = ["| set | T x V | vcm before v2 (v4/5) | vcm 0.7.0 (v2) | vcm after | version | fpzip | pcodec "
             "| after / best | target | CPU s encode, decode: 0.7.0 -> after |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in SETS:
        s = result["sets"].get(name)
        if s is None:
            continue
        best = min(("fpzip", "pcodec"), key=lambda k: s[k]["bytes"])
        ratio = s["after"]["bytes"] / s[best]["bytes"]
        v2 = s.get("v2", s["after"])
        lines.append(
            f"| {name} | {s['frames']} x {s['vertices']} | {_bpvf(s['before']['bytes'], s):.2f} | "
            f"{_bpvf(v2['bytes'], s):.2f} | {_bpvf(s['after']['bytes'], s):.2f} | {s['after']['version']} | "
            f"{_bpvf(s['fpzip']['bytes'], s):.2f} ({s['fpzip']['choice']}) | "
            f"{_bpvf(s['pcodec']['bytes'], s):.2f} ({s['pcodec']['choice']}) | "
            f"{ratio:.3f} (was {v2['bytes'] / s[best]['bytes']:.3f}) | "
            f"{'met' if ratio <= TARGET else '**missed**'} | "
            f"{v2['encode_cpu_s']:.3f}, {v2['decode_cpu_s']:.3f} -> {s['after']['encode_cpu_s']:.3f}, "
            f"{s['after']['decode_cpu_s']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", nargs="*", default=list(SETS), choices=list(SETS))
    ap.add_argument("--render", action="store_true", help="print the table from the json only")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs of vcm 0.7.0's and the new coding each (alternated; the least CPU kept)")
    args = ap.parse_args(argv)
    result = json.loads(OUT.read_text()) if OUT.exists() else {"sets": {}}
    if not args.render:
        with tempfile.TemporaryDirectory() as d:
            for name in args.sets:
                result["sets"][name] = s = run_set(name, Path(d), args.repeat)
                print(f"{name}: before {_bpvf(s['before']['bytes'], s):.2f}, "
                      f"0.7.0 {_bpvf(s['v2']['bytes'], s):.2f}, after "
                      f"{_bpvf(s['after']['bytes'], s):.2f} (v{s['after']['version']}), fpzip "
                      f"{_bpvf(s['fpzip']['bytes'], s):.2f}, pcodec {_bpvf(s['pcodec']['bytes'], s):.2f}",
                      file=sys.stderr, flush=True)
        result.update(date=timestamp(), machine=machine_description(), load=os.getloadavg())
        with atomic_write(OUT) as f:
            f.write((json.dumps(result, indent=1) + "\n").encode())
    print(render(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
