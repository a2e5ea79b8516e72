"""Benchmark vcm.models.graph_sampling.build_hierarchy on shared meshes.

Usage: python benchmarks/bench_graph_sampling.py [--target 32] [--only NAME ...]

Each mesh runs in its own subprocess so that the peak RSS is that mesh's alone. Reported per mesh:
vertex count, levels, vertices per level, down-table width K (max/mean) per level, up-table width
K' per level, wall seconds of ``build_hierarchy`` (best of ``--repeat``, without tracing), peak
traced allocation during a separate traced build (tracemalloc sees numpy/scipy arrays, not the
KD-tree's C++ buffers) and the child's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tarfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _data import DATA  # noqa: E402

# name -> (loader, build kwargs)
MESHES = {
    "dance": ("obj:dance", {}),
    "elephant-poses": ("obj:elephant-poses", {}),
    "elephant-subdiv": ("subdiv:elephant-poses", {}),
    "grid-390": ("grid:390", {}),
    "softgrid-tets": ("npz-tets", {}),
    "patches-328": ("patches:328", {}),
    "chicken-crossing": ("obj:chicken-crossing", {}),
    "chicken-separate": ("obj:chicken-crossing", {"connect_components": False, "n_levels": 5}),
}


def _first_obj(folder: str) -> tuple[np.ndarray, np.ndarray]:
    path = DATA / folder / "frames.tar.xz"
    with tarfile.open(path, "r:xz") as tar:
        for member in tar:  # frames/1.obj comes first: no need to decompress the rest
            if member.name.endswith("/1.obj"):
                text = tar.extractfile(member).read().decode()
                break
        else:
            raise FileNotFoundError(f"no 1.obj in {path}")
    verts, faces = [], []
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            verts.append([float(t) for t in parts[1:4]])
        elif parts and parts[0] == "f":
            faces.append([int(t.split("/")[0]) - 1 for t in parts[1:]])
    return np.asarray(verts), np.asarray(faces)


def _grid(n: int, spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n triangulated vertex grid in z = 0: (positions [n*n, 3], faces [F, 3])."""
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1), f


def load(spec: str) -> tuple[int, np.ndarray, np.ndarray]:
    """(n_vertices, edges, positions) for a loader spec."""
    from vcm.formats.topology import CellKind, Topology

    kind, _, arg = spec.partition(":")
    if kind == "obj":
        v, f = _first_obj(arg)
        return len(v), Topology(len(v), CellKind.TRIANGLE, f).edges(), v
    if kind == "subdiv":
        import trimesh

        v, f = _first_obj(arg)
        v, f = trimesh.remesh.subdivide(v, f)
        return len(v), Topology(len(v), CellKind.TRIANGLE, f).edges(), v
    if kind == "grid":
        v, f = _grid(int(arg))
        return len(v), Topology(len(v), CellKind.TRIANGLE, f).edges(), v
    if kind == "patches":
        # The paper's tree had 328 components in 20k vertices: as many dense 8x8 triangulated
        # patches (spacing 0.01) scattered in a 3-unit cube, the hard case for linking.
        rng = np.random.default_rng(0)
        p0, f0 = _grid(8, 0.01)
        m = int(arg)
        v = np.concatenate([p0 + rng.random(3) * 3 for _ in range(m)])
        f = np.concatenate([f0 + 64 * i for i in range(m)])
        return len(v), Topology(len(v), CellKind.TRIANGLE, f).edges(), v
    if kind == "npz-tets":
        with np.load(DATA / "warp-softbody-twist" / "softgrid_150.npz") as z:
            tets, v = z["tets"], z["positions"][0]
        return len(v), Topology(len(v), CellKind.TETRA, tets).edges(), v
    raise ValueError(spec)


def child(name: str, target: int, repeat: int) -> dict:
    from vcm.models.graph_sampling import build_hierarchy

    spec, extra = MESHES[name]
    n, edges, pos = load(spec)
    kw = {"n_levels": None, "target_latent": target, "positions": pos, **extra}
    if kw.get("n_levels"):
        kw["target_latent"] = None
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        h = build_hierarchy(n, edges, **kw)
        best = min(best, time.perf_counter() - t0)
    del h
    tracemalloc.start()
    h = build_hierarchy(n, edges, **kw)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {
        "mesh": name,
        "V": n,
        "E": int(len(edges)),
        "levels": h.n_levels,
        "vertices": h.vertex_counts,
        "K": [int(lv.down_index.shape[1]) for lv in h.levels],
        "K_mean": [round(float(lv.down_mask.sum(1).mean()), 1) for lv in h.levels],
        "Kup": [int(lv.up_index.shape[1]) for lv in h.levels],
        "seconds": round(best, 3),
        "traced_peak_mb": round(peak / 2**20, 1),
        "rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", type=int, default=32, help="target_latent (default 32)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--only", nargs="*", help="subset of: " + ", ".join(MESHES))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.target, args.repeat)))
        return
    names = args.only or list(MESHES)
    print(f"# {time.strftime('%Y-%m-%d %H:%M %Z')}, {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()}, numpy {np.__version__}; stride 2, radius 2, "
          f"target_latent {args.target}")
    head = ("mesh", "V", "levels", "vertices per level", "K max (mean) per level", "K' per level",
            "s", "traced MB", "RSS MB")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name in names:
        if not DATA.exists():
            print(f"shared data {DATA} not available", file=sys.stderr)
            return
        out = subprocess.run(
            [sys.executable, __file__, "--child", name, "--target", str(args.target),
             "--repeat", str(args.repeat)],
            capture_output=True, text=True,
        )
        if out.returncode:
            print(f"| {name} | failed: {out.stderr.strip().splitlines()[-1:]} |")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        k = ", ".join(f"{a} ({b})" for a, b in zip(r["K"], r["K_mean"], strict=True))
        print(f"| {r['mesh']} | {r['V']:,} | {r['levels']} | "
              f"{' > '.join(str(v) for v in r['vertices'])} | {k} | "
              f"{', '.join(map(str, r['Kup']))} | {r['seconds']} | {r['traced_peak_mb']} | "
              f"{r['rss_mb']} |", flush=True)


if __name__ == "__main__":
    main()
