"""Quick PNG renders of a mesh (matplotlib, no display): for receptive-field and error pictures.

A flat-shaded orthographic view with painter's-algorithm depth sorting; good enough to see
which region of a mesh a latent vertex governs without opening MeshLab.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from vcm.formats.atomic import atomic_write
from vcm.formats.topology import Topology


def _view_basis(positions: np.ndarray) -> np.ndarray:
    """A 3x3 rotation whose third row is the view direction: along the thinnest PCA axis.

    Looking along the direction of least extent shows the most of a shape (a cloth sheet from
    above, a body from the front).
    """
    centred = positions - positions.mean(axis=0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 5000)], full_matrices=False)
    basis = vt.copy()
    if np.linalg.det(basis) < 0:
        basis[2] *= -1
    return basis


def render_png(path: str | os.PathLike[str], positions: np.ndarray, topology: Topology,
               colours: np.ndarray | None = None, title: str = "",
               views: Sequence[str] = ("front", "back"), size: float = 5.0,
               basis: np.ndarray | None = None) -> None:
    """Render ``positions`` with per-vertex uint8 RGB ``colours`` to a PNG file.

    ``views``: "front" looks along the thinnest axis, "back" from the opposite side.
    ``basis``: a 3x3 rotation (rows: screen x, screen y, view direction) to use instead of
    the one derived from ``positions``, e.g. to show several shapes from the same side.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    tris = topology.triangles()
    pos = np.asarray(positions, np.float64)
    if colours is None:
        colours = np.full((len(pos), 3), 200, np.uint8)
    rgb = colours.astype(np.float64) / 255.0
    basis = _view_basis(pos) if basis is None else np.asarray(basis, np.float64)
    fig, axes = plt.subplots(1, len(views), figsize=(size * len(views), size), squeeze=False)
    for ax, view in zip(axes[0], views, strict=True):
        b = basis if view == "front" else basis * np.array([[-1], [1], [-1]])
        p = (pos - pos.mean(axis=0)) @ b.T
        tri_p = p[tris]
        normal = np.cross(tri_p[:, 1] - tri_p[:, 0], tri_p[:, 2] - tri_p[:, 0])
        length = np.linalg.norm(normal, axis=1, keepdims=True)
        shade = 0.35 + 0.65 * np.abs(normal[:, 2:3] / np.maximum(length, 1e-30))
        face_rgb = np.clip(rgb[tris].mean(axis=1) * shade, 0, 1)
        order = np.argsort(tri_p[:, :, 2].mean(axis=1))  # far to near
        coll = PolyCollection(tri_p[order][:, :, :2], facecolors=face_rgb[order],
                              edgecolors="none", antialiased=False)
        ax.add_collection(coll)
        ax.set_xlim(p[:, 0].min(), p[:, 0].max())
        ax.set_ylim(p[:, 1].min(), p[:, 1].max())
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title(f"{title} ({view})" if title else view)
    fig.tight_layout()
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=100)
    plt.close(fig)


def write_coloured_mesh(path: str | os.PathLike[str], positions: np.ndarray, topology: Topology,
                        colours: np.ndarray, title: str = "",
                        png: bool = True) -> list[str]:
    """Write a vertex-coloured mesh (``.ply`` with ``red green blue`` uchar properties, readable
    by MeshLab and Blender; any other extension is written by :func:`vcm.formats.write_sequence`
    with an ``rgb`` attribute where the format keeps one) and, when ``png``, a render of it as
    ``<stem>.png`` next to it. Returns the paths written.
    """
    from vcm.formats import write_sequence
    from vcm.formats.sequence import MeshSequence

    colours = np.asarray(colours, np.uint8)
    if colours.shape != (topology.n_vertices, 3):
        raise ValueError(f"colours must be [{topology.n_vertices}, 3], got {colours.shape}")
    seq = MeshSequence.from_arrays(np.asarray(positions, np.float32)[None], topology,
                                   attributes={"rgb": colours[None]}, name=os.fspath(path))
    written = [os.fspath(p) for p in write_sequence(seq, path)]
    if png:
        png_path = os.path.splitext(os.fspath(path))[0] + ".png"
        render_png(png_path, positions, topology, colours, title=title)
        written.append(png_path)
    return written
