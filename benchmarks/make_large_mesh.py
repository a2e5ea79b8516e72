"""Generate a large registered sequence for the speed and memory benchmarks (issue 16.7).

Midpoint subdivision (each triangle into four, new vertices at edge midpoints) of a shared
sequence, applied to every frame ``--levels`` times; ``--frames N`` resamples the frames to N
by linear interpolation in time (pose sets have few frames). Writes an uncompressed NPZ
(``positions`` float32 [T, V, 3], ``faces`` int32 [F, 3]) that vcm memory-maps. Output goes
under /tmp, never into the repository.

Usage: ``python benchmarks/make_large_mesh.py [--source elephant-poses] [--levels 2]
[--frames 48] [--out /tmp/elephant-677k.npz]``. The defaults give the issue's 677,106-vertex,
48-frame sequence (372 MiB of float32 positions).

``--million N --out big.pc2``: the 1,216,158-vertex cache of docs/archive.md ("At scale"):
elephant-poses subdivided twice and horse-gallop three times, side by side as two components,
each resampled to N frames (1,000: 14.6 GB), written frame by frame as a PC2 cache with its mesh
beside it (``big.obj``), so memory stays near the two subdivided source sequences (about 0.4 GB).
"""

from __future__ import annotations

import argparse
import os
import zipfile

import numpy as np
from _data import load_sequence


def subdivide(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One 1->4 midpoint subdivision: (new faces, edge endpoints a, b) where new vertex
    ``n_vertices + i`` is the midpoint of ``a[i]``, ``b[i]``."""
    f = np.asarray(faces, np.int64)
    corners = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    key = np.sort(corners, axis=1)
    edges, inverse = np.unique(key, axis=0, return_inverse=True)
    mid = n_vertices + inverse.reshape(-1, 3)  # per face: midpoints of (01, 12, 20)
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
    new = np.concatenate([
        np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1),
    ])
    return new.astype(np.int32), edges[:, 0], edges[:, 1]


def resample(x: np.ndarray, n_frames: int) -> np.ndarray:
    """``x`` [T, V, 3] linearly interpolated to ``n_frames`` frames spanning the same poses."""
    t = np.linspace(0, len(x) - 1, n_frames)
    i0 = np.minimum(np.floor(t).astype(int), len(x) - 2) if len(x) > 1 else np.zeros(n_frames, int)
    w = (t - i0)[:, None, None].astype(np.float32)
    if len(x) == 1:
        return np.repeat(x, n_frames, axis=0)
    return ((1 - w) * x[i0] + w * x[i0 + 1]).astype(np.float32)


def make(source: str, levels: int, n_frames: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Positions [T, V, 3] float32 and faces [F, 3] int32 of the generated sequence."""
    x, faces = load_sequence(source)
    if n_frames:
        x = resample(x, n_frames)
    for _ in range(levels):
        faces, a, b = subdivide(faces, x.shape[1])
        out = np.empty((len(x), x.shape[1] + len(a), 3), np.float32)
        out[:, : x.shape[1]] = x
        for t in range(len(x)):  # frame by frame: the midpoints never need a second full copy
            out[t, x.shape[1]:] = 0.5 * (x[t, a] + x[t, b])
        x = out
    return x, faces


def write_million(out: str, n_frames: int) -> None:
    """The two-component PC2 cache of ``--million`` (see the module docstring) and its OBJ."""
    parts = [make("elephant-poses", 2, None), make("horse-gallop", 3, None)]
    # Side by side along x (a gap of a tenth of the elephant's width), so the components
    # neither overlap nor change the bounding box much beyond their sum.
    lo0, hi0 = parts[0][0].min(axis=(0, 1)), parts[0][0].max(axis=(0, 1))
    lo1 = parts[1][0].min(axis=(0, 1))
    shift = np.array([hi0[0] - lo1[0] + 0.1 * (hi0[0] - lo0[0]), 0, 0], np.float32)
    parts[1] = (parts[1][0] + shift, parts[1][1])
    n_v = [p[0].shape[1] for p in parts]
    faces = np.concatenate([parts[0][1], parts[1][1] + n_v[0]])
    total = sum(n_v)
    with open(out, "wb") as f:
        f.write(b"POINTCACHE2\0" + np.array([1, total], "<i4").tobytes()
                + np.array([0.0, 1.0], "<f4").tobytes() + np.array([n_frames], "<i4").tobytes())
        for t in np.linspace(0.0, 1.0, n_frames):
            frame = []
            for x, _ in parts:  # this frame of each part, linearly interpolated in time
                u = t * (len(x) - 1)
                i = min(int(np.floor(u)), len(x) - 2)
                w = np.float32(u - i)
                frame.append((1 - w) * x[i] + w * x[i + 1])
            f.write(np.concatenate(frame).astype("<f4").tobytes())
    obj = os.path.splitext(out)[0] + ".obj"
    with open(obj, "w") as f:  # the rest frame: the first frame's positions
        first = np.concatenate([x[0] for x, _ in parts])
        np.savetxt(f, first, fmt="v %.6g %.6g %.6g")
        np.savetxt(f, faces + 1, fmt="f %d %d %d")
    print(f"{out}: {n_frames} frames x {total} vertices, {len(faces)} triangles, "
          f"{n_frames * total * 12 / 1e9:.1f} GB of float32 positions; mesh {obj}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", default="elephant-poses")
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--frames", type=int, default=48, help="resample to this many frames (0: keep)")
    ap.add_argument("--out", default="/tmp/elephant-677k.npz")
    ap.add_argument("--million", type=int, default=0, metavar="N",
                    help="write the 1,216,158-vertex two-component cache of N frames as PC2 + OBJ")
    args = ap.parse_args()
    out = os.path.abspath(args.out)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if os.path.commonpath([out, repo]) == repo:
        raise SystemExit("make_large_mesh: write the sequence outside the repository (e.g. /tmp)")
    if args.million:
        write_million(out, args.million)
        return
    x, faces = make(args.source, args.levels, args.frames or None)
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, arr in (("positions", x), ("faces", faces)):
            with zf.open(key + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr))
    print(f"{out}: {x.shape[0]} frames x {x.shape[1]} vertices, {len(faces)} triangles, "
          f"{x.nbytes / 2**20:.0f} MiB of float32 positions")


if __name__ == "__main__":
    main()
