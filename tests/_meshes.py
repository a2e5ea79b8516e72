"""Small synthetic meshes shared by the model tests."""

from __future__ import annotations

import numpy as np

from vcm.formats import Topology


def grid_topology(nx: int, ny: int) -> Topology:
    """A triangulated ``nx`` x ``ny`` vertex grid (two triangles per cell)."""
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])
    return Topology(nx * ny, "triangle", tris)
