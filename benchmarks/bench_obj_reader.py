"""OBJ reader speed: vcm's numpy parser against trimesh on real frames.

Extracts a few frames of the dance, samba and elephant-poses sets from ../shared/data to a
temporary directory and times, per frame (median over repeats):

- ``trimesh``: ``trimesh.load(path, process=False, maintain_order=True)``, the baseline;
- ``vcm full``: :func:`vcm.formats.obj.parse` (positions and faces, what the first frame of
  a set costs);
- ``vcm later``: :func:`vcm.formats.obj.parse_positions` (positions, faces checked by hash:
  what every later frame costs);
- ``read_sequence``: the whole frame set opened and read, divided by the frame count.

All timings include reading the file's bytes. Run: ``python benchmarks/bench_obj_reader.py``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _data import DATA  # noqa: E402

from vcm.formats import obj, read_sequence  # noqa: E402
from vcm.formats.registry import natural_sorted  # noqa: E402

SETS = ("dance", "samba", "elephant-poses")


def extract(folder: str, n: int, dest: Path) -> list[Path]:
    out = dest / folder
    out.mkdir(parents=True)
    with tarfile.open(DATA / folder / "frames.tar.xz", "r:xz") as tar:
        members = {m.name: m for m in tar.getmembers() if m.isfile() and m.name.endswith(".obj")}
        paths = []
        for name in natural_sorted(members)[:n]:
            p = out / Path(name).name
            p.write_bytes(tar.extractfile(members[name]).read())
            paths.append(p)
    return paths


def per_frame_ms(fn, paths: list[Path], repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for p in paths:
            fn(p)
        runs.append((time.perf_counter() - t) / len(paths) * 1e3)
    return statistics.median(runs)


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5, help="frames per set (default 5)")
    ap.add_argument("--repeat", type=int, default=3, help="repeats, median taken (default 3)")
    args = ap.parse_args()
    if not (DATA / "README.md").is_file():
        print(f"shared data not found at {DATA}", file=sys.stderr)
        return 1
    import trimesh

    rows = []
    with tempfile.TemporaryDirectory(prefix="vcm-bench-") as tmp:
        for folder in SETS:
            paths = extract(folder, args.frames, Path(tmp))
            first = obj.parse(paths[0].read_bytes(), str(paths[0]))
            tm = trimesh.load(paths[0], process=False, maintain_order=True)
            # The comparison is only fair if both readers return the same mesh.
            assert np.array_equal(np.asarray(tm.vertices, np.float32), first.positions)
            assert np.array_equal(np.asarray(tm.faces), first.topology.cells)
            t_tm = per_frame_ms(lambda p: trimesh.load(p, process=False, maintain_order=True),
                                paths, args.repeat)
            t_full = per_frame_ms(lambda p: obj.parse(p.read_bytes(), str(p)), paths, args.repeat)
            t_later = per_frame_ms(
                lambda p, first=first, name=str(paths[0]): obj.parse_positions(
                    p.read_bytes(), str(p), first, name),
                paths, args.repeat)
            runs = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                read_sequence(paths).positions  # noqa: B018 - reads every frame
                runs.append((time.perf_counter() - t) / len(paths) * 1e3)
            t_seq = statistics.median(runs)
            rows.append((folder, first.topology.n_vertices, first.topology.n_cells, t_tm, t_full,
                         t_later, t_seq))
    print(f"OBJ reader, {args.frames} frames per set, median of {args.repeat}; "
          f"{time.strftime('%Y-%m-%d %H:%M')}, {_cpu()} ({os.cpu_count()} cores), "
          f"Python {platform.python_version()}, trimesh {trimesh.__version__}, "
          f"numpy {np.__version__}")
    head = ("set", "V", "F", "trimesh ms", "vcm full ms", "vcm later ms", "read_sequence ms",
            "speedup full", "speedup later", "speedup seq")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for folder, v, f, t_tm, t_full, t_later, t_seq in rows:
        print(f"| {folder} | {v} | {f} | {t_tm:.1f} | {t_full:.1f} | {t_later:.1f} | "
              f"{t_seq:.1f} | {t_tm / t_full:.1f}x | {t_tm / t_later:.1f}x | {t_tm / t_seq:.1f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
