"""The compiled kernel's calls alone, a baseline build against this tree's, paired in one process.

Loads a baseline ``_ckernel`` shared object (built from an older commit's sources, e.g. with
``gcc -DNDEBUG -fwrapv -O2 -ffp-contract=off -fno-fast-math -std=c11 -shared -fPIC -pthread
-I<python include> _ckernel.c -o /tmp/base/_ckernel.so`` in a copy of vcm/codec/kernels) next
to this tree's module, checks that both give the same bytes, values and size-proxy costs on
``--frames`` frames mid-sequence of a shared set, then times ``grid_cost``, grid-first and
closed-loop encode and decode with the two modules alternating, and prints CPU (and wall) ns
per value, the minimum of ``--repeats`` calls. CPU time is the measure that survives a loaded
machine (docs/kernels.md).

Usage (from the repository root)::

    python benchmarks/bench_kernel_calls.py samba --base /tmp/base/_ckernel.so --repeats 5

``--new`` names a second shared object in place of this tree's module (two builds compared
without installing either); ``--kinds`` restricts the timed calls (every kind is still checked
for equal results first).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _data import DATA, load_sequence  # noqa: E402

from vcm.codec import residual, spatial  # noqa: E402
from vcm.codec.kernels import _ckernel  # noqa: E402
from vcm.formats.topology import CellKind, Topology  # noqa: E402

#: eloopf / dloopf: the closed loop with its float32 ends (what the model-free path calls).
KINDS = ("cost", "egrid", "eloop", "dgrid", "dloop", "eloopf", "dloopf")


def _load_module(path: str):
    spec = importlib.util.spec_from_file_location("_ckernel", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _sequence(name: str) -> tuple[np.ndarray, Topology]:
    if name.endswith(".npz"):  # e.g. /tmp/elephant-42k.npz from make_large_mesh.py
        d = np.load(name)
        pos, cells = d["positions"], d["faces"]
    elif name == "warp-softbody-twist":
        d = np.load(sorted((DATA / name).glob("*.npz"))[0])
        pos, cells = d["positions"], d["tets"]
    else:
        pos, cells = load_sequence(name)
    kind = CellKind.TETRA if cells.shape[1] == 4 else CellKind.TRIANGLE
    return np.ascontiguousarray(pos, np.float32), Topology(pos.shape[1], kind, np.asarray(cells, np.int32))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("set")
    ap.add_argument("--base", required=True, help="baseline _ckernel shared object")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--bound", type=float, default=5e-4, help="max error, fraction of the diagonal")
    ap.add_argument("--cores", type=int, default=1, help="cores a call may count on (axis threads)")
    ap.add_argument("--new", help="the other _ckernel shared object (default: this tree's module)")
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma-separated calls to time")
    args = ap.parse_args()
    mods = {"base": _load_module(args.base), "new": _load_module(args.new) if args.new else _ckernel}
    kinds = [k for k in args.kinds.split(",") if k]
    pos, topo = _sequence(args.set)
    tables = spatial.traversal_for(topo).tables
    tab = tables.astuple()
    a = max(0, len(pos) // 2 - args.frames // 2)
    x = np.ascontiguousarray(pos[a:a + args.frames])
    flat = x.reshape(-1, 3)
    q, s, _ = residual.quantise_residual(x, None, args.bound * float(np.linalg.norm(flat.max(0) - flat.min(0))))
    tmode, w0, w1, y = residual._plan_grid(q, tables)
    y = np.ascontiguousarray(y, np.int64)
    fine = 1 << residual.LOOP_FINE_LOG2
    target = x.astype(np.float64) / (s / fine)
    n, nv = len(x), x.size
    blobs: dict[str, object] = {}

    unit = s / fine

    def run(mod, kind: str):
        if kind == "eloopf":
            out32 = np.empty(x.shape, np.float32)
            coded = mod.code_chunk(True, x, n, tab, fine, w0, w1, out32, True, args.cores, True, unit)
            return coded, out32.tobytes()
        if kind == "dloopf":
            out32 = np.empty(x.shape, np.float32)
            blob = blobs["eloopf"][0][0]
            mod.code_chunk(False, blob, n, tab, fine, w0, w1, out32, True, args.cores, False, unit)
            return out32.tobytes()
        out = np.empty(x.shape, np.int64)
        if kind == "cost":
            return mod.grid_cost(y, n, tab, args.cores)
        if kind == "egrid":
            return mod.code_chunk(True, y, n, tab, 0, w0, w1, None, True, args.cores)
        if kind == "eloop":
            return mod.code_chunk(True, target, n, tab, fine, w0, w1, out, True, args.cores), out.tobytes()
        coded = blobs["egrid"] if kind == "dgrid" else blobs["eloop"][0]
        mod.code_chunk(False, coded, n, tab, 0 if kind == "dgrid" else fine, w0, w1, out, True, args.cores)
        return out.tobytes()

    for kind in KINDS:  # the same results from both modules before anything is timed
        blobs[kind] = run(mods["base"], kind)
        if run(mods["new"], kind) != blobs[kind]:
            print(f"{kind}: the two modules differ", file=sys.stderr)
            return 1
    best = {}
    for kind in kinds:
        for _ in range(args.repeats):
            for name, mod in mods.items():
                c, w = time.process_time(), time.perf_counter()
                run(mod, kind)
                c, w = time.process_time() - c, time.perf_counter() - w
                b = best.setdefault((kind, name), [c, w])
                b[0], b[1] = min(b[0], c), min(b[1], w)
    print(f"{args.set}: V={x.shape[1]} n={n} weights {w0}/{w1} temporal {tmode}, cores {args.cores}; "
          f"ns per value, CPU / wall, min of {args.repeats}")
    for kind in kinds:
        (bc, bw), (nc, nw) = best[(kind, "base")], best[(kind, "new")]
        print(f"  {kind:6s} base {bc / nv * 1e9:6.1f} / {bw / nv * 1e9:6.1f}   new {nc / nv * 1e9:6.1f} / "
              f"{nw / nv * 1e9:6.1f}   CPU {100 * (nc / bc - 1):+.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
