"""The kernel's side of docs/bench/fast-coder.md: group sizes, the bound, the coder's share.

For the window log_stream.py logs (``--frames`` mid-sequence, ``default_max_error`` of the whole
set), this prints the bound as a fraction of the window's diagonal (``--bound`` of
bench_kernel_calls.py), writes the traversal's group sizes (``--groups FILE``: one per line, in
traversal order; ``PROTO_GROUPS`` of proto_coder), and with ``--full SO --nocode SO`` times the
closed loop with float32 ends (``code_chunk``, as bench_kernel_calls.py's ``eloopf``) with two
builds of ``_ckernel.c``: the normal one and one built with ``-DVCM_PROFILE_NOCODE``
(rangecoder.h: ``enc_value`` returns at once). The difference is the coder's encode cost inside
the loop (CPU ns per value, min of ``--repeats``, the builds alternating). Only the encoder can be
measured so: a decoder needs the coded values.

``--pair BASE.so NEW.so`` times two builds that code different streams (build_hrc_kernel.sh:
1dee2cc's kernel and the same with hrc_coder.h or oracle_coder.h as its coder; the timing loop
runs each decode right after the same build's encode, as oracle_coder.h needs): for each, the
chunk's bytes, and
CPU ns per value of the closed loop with float32 ends and of grid-first (encode, then decode of
its own output, checked to give back what the encoder decoded), min of ``--repeats``, the
builds alternating.

``PROTO_VCM_ROOT=DIR`` imports vcm from ``DIR``, as in log_stream.py.

Usage (from the repository root)::

    python benchmarks/proto_coder/kernel_share.py samba --groups /tmp/groups-samba.txt \\
        --full /tmp/base/_ckernel.so --nocode /tmp/nocode/_ckernel.so --repeats 7
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

if os.environ.get("PROTO_VCM_ROOT"):  # another tree's vcm (e.g. a `git archive` of a commit)
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__module__.lower()
                        and "editable" not in getattr(f, "__name__", "").lower()]
    sys.path.insert(0, os.environ["PROTO_VCM_ROOT"])

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _data import DATA, load_sequence  # noqa: E402


def _sequence(name: str) -> tuple[np.ndarray, np.ndarray]:
    if name == "warp-softbody-twist":
        with np.load(next((DATA / name).glob("*.npz"))) as d:
            return np.asarray(d["positions"], np.float32), np.asarray(d["tets"], np.int32)
    return load_sequence(name)


def _module(path: str):
    spec = importlib.util.spec_from_file_location("_ckernel", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pair(args, x: np.ndarray, y: np.ndarray, tab, fine: int, w0: int, w1: int, unit: float) -> int:
    """Time two builds' closed loop (float32 ends) and grid-first calls, each on its own stream."""
    n = len(x)
    mods = {"base": _module(args.pair[0]), "new": _module(args.pair[1])}

    def run(mod, kind: str, blob=None):
        if kind == "eloopf":
            out32 = np.empty(x.shape, np.float32)
            coded = mod.code_chunk(True, x, n, tab, fine, w0, w1, out32, True, 1, True, unit)
            return coded[0], out32
        if kind == "dloopf":
            out32 = np.empty(x.shape, np.float32)
            mod.code_chunk(False, blob, n, tab, fine, w0, w1, out32, True, 1, False, unit)
            return out32
        if kind == "egrid":
            return mod.code_chunk(True, y, n, tab, 0, w0, w1, None, True, 1)
        out = np.empty(y.shape, np.int64)
        mod.code_chunk(False, blob, n, tab, 0, w0, w1, out, True, 1)
        return out

    blobs = {}
    for name, mod in mods.items():  # each build's own round trip first (each decode right after
        loop, out32 = run(mod, "eloopf")  # its encode: oracle_coder.h's decoder needs that)
        ok = np.array_equal(run(mod, "dloopf", loop), out32)
        grid = run(mod, "egrid")
        if not (ok and np.array_equal(run(mod, "dgrid", grid), y)):
            print(f"{name}: its decoder does not give back its encoder's values", file=sys.stderr)
            return 1
        blobs[name] = {"dloopf": loop, "dgrid": grid}
    best: dict[tuple[str, str], float] = {}
    kinds = ("eloopf", "dloopf", "egrid", "dgrid")
    for _ in range(args.repeats):
        for kind in kinds:
            for name, mod in mods.items():
                t = time.process_time()
                run(mod, kind, blobs[name].get(kind))
                t = time.process_time() - t
                best[kind, name] = min(best.get((kind, name), float("inf")), t)
    sizes = {name: (len(b["dloopf"]), len(b["dgrid"])) for name, b in blobs.items()}
    print(f"  weights {w0}/{w1}; bytes closed loop {sizes['base'][0]} -> {sizes['new'][0]} "
          f"({100 * (sizes['new'][0] / sizes['base'][0] - 1):+.2f} %), grid-first {sizes['base'][1]} -> "
          f"{sizes['new'][1]} ({100 * (sizes['new'][1] / sizes['base'][1] - 1):+.2f} %); CPU ns/value, "
          f"min of {args.repeats}, load {os.getloadavg()[0]:.1f}")
    for kind in kinds:
        b, m = best[kind, "base"] / x.size * 1e9, best[kind, "new"] / x.size * 1e9
        print(f"  {kind:6s} base {b:6.1f}  new {m:6.1f}  ({100 * (m / b - 1):+.1f} %)")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("set")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--groups", help="write the traversal's group sizes here")
    ap.add_argument("--full", help="a normal build of _ckernel")
    ap.add_argument("--nocode", help="a -DVCM_PROFILE_NOCODE build of _ckernel")
    ap.add_argument("--pair", nargs=2, metavar=("BASE", "NEW"), help="two builds to time against each other")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    from vcm.codec import residual, spatial
    from vcm.formats.topology import CellKind, Topology
    from vcm.pipeline import default_max_error

    pos, cells = _sequence(args.set)
    pos = np.ascontiguousarray(pos, np.float32)
    kind = CellKind.TETRA if cells.shape[1] == 4 else CellKind.TRIANGLE
    trav = spatial.traversal_for(Topology(pos.shape[1], kind, np.asarray(cells, np.int32)))
    bound = default_max_error(pos.min(axis=(0, 1)), pos.max(axis=(0, 1)))
    start = max(0, len(pos) // 2 - args.frames // 2)
    x = np.ascontiguousarray(pos[start:start + args.frames])
    flat = x.reshape(-1, 3)
    frac = bound / float(np.linalg.norm(flat.max(0) - flat.min(0)))
    sizes = np.array([len(g) for g in trav.groups])
    print(f"{args.set}: bound {bound:.6g} = {frac:.6g} of the window's diagonal (bench_kernel_calls --bound); "
          f"{len(sizes)} groups, mean {sizes.mean():.1f} vertices")
    if args.groups:
        np.savetxt(args.groups, sizes, fmt="%d")
    q, s, _ = residual.quantise_residual(x, None, bound)
    _, w0, w1, y = residual._plan_grid(q, trav.tables)
    fine = 1 << residual.LOOP_FINE_LOG2
    tab, n = trav.tables.astuple(), len(x)
    if args.pair:
        return _pair(args, x, np.ascontiguousarray(y, np.int64), tab, fine, w0, w1, s / fine)
    if not (args.full and args.nocode):
        return 0
    mods = {"full": _module(args.full), "nocode": _module(args.nocode)}
    best = dict.fromkeys(mods, float("inf"))
    for _ in range(args.repeats):
        for name, mod in mods.items():
            out32 = np.empty(x.shape, np.float32)
            t = time.process_time()
            mod.code_chunk(True, x, n, tab, fine, w0, w1, out32, True, 1, True, s / fine)
            best[name] = min(best[name], time.process_time() - t)
    full, nocode = (best[k] / x.size * 1e9 for k in ("full", "nocode"))
    print(f"  eloopf (weights {w0}/{w1}): full {full:.1f} ns/value, no coding {nocode:.1f}: "
          f"the coder in the loop {full - nocode:.1f} ns/value, min of {args.repeats}, "
          f"load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
