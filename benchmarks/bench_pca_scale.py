"""PCABundle at scale: fit / encode / decode CPU seconds and peak RSS, this code against another
copy of ``vcm/models/pca_bundle.py`` (e.g. ``git show e97f357:vcm/models/pca_bundle.py > old.py``).

Each measurement runs in its own process (peak RSS is per process: ``/proc/self/clear_refs`` resets
it after the input is loaded, so the figure is what the phase adds), alternating old and new, and
reports CPU time (``time.process_time``, which a loaded machine does not inflate as it does wall
time), the min over ``--repeat`` pairs::

    python benchmarks/bench_pca_scale.py scale /tmp/elephant-677k.npz --old /tmp/old.py
    python benchmarks/bench_pca_scale.py sets dance samba warp-cloth-bunny --old /tmp/old.py

``sets`` fits K components on the first 80 % of each shared set and reports the unseen mean / max
error of both fits, and the bytes of ``vcm compress -m`` with each (``--threads 1``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _use(impl: str):
    """Import the PCA module under test as ``vcm.models.pca_bundle`` (before anything imports it)."""
    if impl == "new":
        import vcm.models.pca_bundle as mod

        return mod
    spec = importlib.util.spec_from_file_location("vcm.models.pca_bundle", impl)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["vcm.models.pca_bundle"] = mod
    spec.loader.exec_module(mod)
    return mod


def _kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def _child(args: argparse.Namespace) -> None:
    mod = _use(args.impl)
    from vcm.formats import CellKind, Topology

    with np.load(args.npz) as d:
        pos = d["positions"]
        faces = d["faces"] if "faces" in d.files else d["cells"]
    topo = Topology(pos.shape[1], CellKind.TRIANGLE, faces.reshape(-1).astype(np.int32))
    fit_idx = np.linspace(0, len(pos) - 1, args.fit_frames).round().astype(int)
    chunk = np.ascontiguousarray(pos[len(pos) // 2 : len(pos) // 2 + args.chunk])
    if args.phase == "fit":
        frames = np.ascontiguousarray(pos[fit_idx])
    del pos
    model = None
    if args.phase != "fit":
        model = mod.PCABundle.from_bytes(Path(args.model).read_bytes())
    Path("/proc/self/clear_refs").write_text("5")
    base = _kib("VmRSS")
    t0 = time.process_time()
    out: dict[str, float] = {}
    if args.phase == "fit":
        m = mod.PCABundle.fit(frames, topo, args.k)
        out["cpu_s"] = time.process_time() - t0
        if args.save:
            Path(args.save).write_bytes(m.to_bytes())
    elif args.phase == "encode":
        z = model.encode(chunk)
        out["first_cpu_s"] = time.process_time() - t0
        t1 = time.process_time()
        model.encode(chunk)
        out["cpu_s"] = time.process_time() - t1
        np.save(args.save, z) if args.save else None
    else:
        z = np.load(args.latents)
        y = model.decode(z)
        out["cpu_s"] = time.process_time() - t0
        out["sha"] = __import__("hashlib").sha256(y.tobytes()).hexdigest()[:16]
    out["peak_add_mib"] = (_kib("VmHWM") - base) / 1024
    out["peak_mib"] = _kib("VmHWM") / 1024
    print(json.dumps(out))


def _run_child(impl: str, phase: str, ns: argparse.Namespace, **extra: str) -> dict:
    cmd = [sys.executable, __file__, "child", ns.npz, "--impl", impl, "--phase", phase,
           "--k", str(ns.k), "--fit-frames", str(ns.fit_frames), "--chunk", str(ns.chunk)]
    for key, val in extra.items():
        cmd += [f"--{key}", val]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=False)
    if r.returncode:
        raise SystemExit(f"{impl} {phase} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _scale(ns: argparse.Namespace) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="pca_scale_"))
    try:
        model, lat = tmp / "m.vcmm", tmp / "z.npy"
        _run_child("new", "fit", ns, save=str(model))
        _run_child("new", "encode", ns, model=str(model), save=str(lat))
        rows: dict[tuple[str, str], list[dict]] = {}
        for _ in range(ns.repeat):
            for phase in ("fit", "encode", "decode"):
                for impl in ("old", "new"):
                    path = ns.old if impl == "old" else "new"
                    r = _run_child(path, phase, ns, model=str(model), latents=str(lat))
                    rows.setdefault((phase, impl), []).append(r)
                    print(phase, impl, r, flush=True)
        print("| phase | old CPU s | new CPU s | old peak add MiB | new peak add MiB | old peak MiB"
              " | new peak MiB |")
        print("|---|---|---|---|---|---|---|")
        for phase in ("fit", "encode", "decode"):
            o, n = rows[(phase, "old")], rows[(phase, "new")]
            cell = [min(r["cpu_s"] for r in x) for x in (o, n)]
            first = "" if phase != "encode" else \
                f" (first call {min(r['first_cpu_s'] for r in o):.2f} / {min(r['first_cpu_s'] for r in n):.2f})"
            print(f"| {phase}{first} | {cell[0]:.2f} | {cell[1]:.2f} | "
                  f"{min(r['peak_add_mib'] for r in o):.0f} | {min(r['peak_add_mib'] for r in n):.0f} | "
                  f"{min(r['peak_mib'] for r in o):.0f} | {min(r['peak_mib'] for r in n):.0f} |")
        if ns.repeat:
            print("decode same bits:", {r["sha"] for r in rows[("decode", "old")] + rows[("decode", "new")]})
    finally:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()


_SETS_CHILD = r"""
import sys, json, numpy as np
sys.path.insert(0, "benchmarks")
from bench_pca_scale import _use
mod = _use(sys.argv[1])
from _data import load_sequence
from vcm.formats import CellKind, Topology
pos, faces = load_sequence(sys.argv[2])
topo = Topology(pos.shape[1], CellKind.TRIANGLE, faces.reshape(-1).astype(np.int32))
n = int(0.8 * len(pos))
m = mod.PCABundle.fit(pos[:n], topo, int(sys.argv[3]))
y = m.decode(m.encode(pos[n:])).astype(np.float64)
diag = float(np.linalg.norm(pos.reshape(-1, 3).max(0) - pos.reshape(-1, 3).min(0)))
err = np.linalg.norm(y - pos[n:], axis=2)
print(json.dumps({"mean_pct": 100 * err.mean() / diag, "max_pct": 100 * err.max() / diag}))
"""

_CLI_CHILD = r"""
import sys
sys.path.insert(0, "benchmarks")
from bench_pca_scale import _use
_use(sys.argv[1])
from vcm.cli.main import main
sys.argv = ["vcm", *sys.argv[2:]]
main()
"""


def _sets(ns: argparse.Namespace) -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _data import load_sequence

    from vcm.formats import CellKind, MeshSequence, Topology, write_sequence

    tmp = Path(tempfile.mkdtemp(prefix="pca_sets_"))
    try:
        for name in ns.names:
            pos, faces = load_sequence(name)
            topo = Topology(pos.shape[1], CellKind.TRIANGLE, faces.reshape(-1).astype(np.int32))
            cache = tmp / "c.npz"
            write_sequence(MeshSequence.from_arrays(pos, topo), cache)
            for impl in ("old", "new"):
                path = ns.old if impl == "old" else "new"
                r = subprocess.run([sys.executable, "-c", _SETS_CHILD, path, name, str(ns.k)],
                                   capture_output=True, text=True, cwd=ROOT, check=True)
                err = json.loads(r.stdout.strip().splitlines()[-1])
                model, out = tmp / f"{impl}.vcmm", tmp / f"{impl}.vcm"
                for args in (["train", str(cache), "--pca", str(ns.k), "-o", str(model), "--force"],
                             ["compress", str(cache), "-m", str(model), "-o", str(out), "--threads", "1",
                              "--force"]):
                    r = subprocess.run([sys.executable, "-c", _CLI_CHILD, path, *args],
                                       capture_output=True, text=True, cwd=ROOT, check=False)
                    if r.returncode:
                        raise SystemExit(f"{impl} {name} {args[0]} failed:\n{r.stderr}")
                print(json.dumps({"set": name, "impl": impl, "k": ns.k, "stream_bytes": out.stat().st_size,
                                  "model_bytes": model.stat().st_size, **err}), flush=True)
    finally:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=("scale", "sets", "child"))
    ap.add_argument("npz", nargs="*", help="scale/child: the cache (.npz); sets: shared set names")
    ap.add_argument("--old", help="the other pca_bundle.py to compare with")
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--fit-frames", type=int, default=18)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--impl", default="new")
    ap.add_argument("--phase", choices=("fit", "encode", "decode"))
    ap.add_argument("--model")
    ap.add_argument("--latents")
    ap.add_argument("--save")
    ns = ap.parse_args()
    if ns.mode == "child":
        ns.npz = ns.npz[0]
        _child(ns)
    elif ns.mode == "scale":
        ns.npz = ns.npz[0]
        _scale(ns)
    else:
        ns.names = ns.npz
        _sets(ns)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
