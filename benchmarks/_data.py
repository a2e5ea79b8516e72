"""Shared helpers for the model benchmarks: load a sequence from ../shared/data."""

from __future__ import annotations

import re
import tarfile
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _parse_obj(text: str) -> tuple[np.ndarray, list[list[int]]]:
    v, f = [], []
    for line in text.splitlines():
        if line.startswith("v "):
            v.append(line.split()[1:4])
        elif line.startswith("f "):
            f.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    return np.asarray(v, np.float32), f


def load_sequence(name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(positions [T, V, 3] float32, faces [F, 3] int32)`` of a shared data set.

    Uses ``vcm.formats.read_sequence`` when it exists, else parses the tarball directly.
    NPZ caches (warp-*) are read with numpy.
    """
    folder = DATA / name
    npz = sorted(folder.glob("*.npz"))
    if npz:
        d = np.load(npz[0])
        return d["positions"].astype(np.float32), d["faces"].astype(np.int32)
    tar = folder / "frames.tar.xz"
    try:
        from vcm.formats import read_sequence  # type: ignore[attr-defined]

        seq = read_sequence([str(tar)])
        return seq.positions, seq.topology.triangles()
    except ImportError:
        pass
    frames: dict[int, np.ndarray] = {}
    faces = None
    with tarfile.open(tar, "r:xz") as tf:
        for m in tf:
            found = re.search(r"(\d+)\.obj$", m.name)
            if not m.isfile() or not found:
                continue
            v, f = _parse_obj(tf.extractfile(m).read().decode())
            frames[int(found.group(1))] = v
            if faces is None:
                faces = np.asarray(f, np.int32)
    keys = sorted(frames)
    return np.stack([frames[k] for k in keys]), faces
