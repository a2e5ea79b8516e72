"""Localized latent codes: mix and interpolate regions, measure receptive fields.

The autoencoder is fully convolutional, so latent row ``l`` (one per latent vertex) is decoded
by kernels centred on that vertex and moves a region of the mesh around it (paper, sections
3.3 and 4.2). Everything here works on a loaded model bundle through its ``encode`` /
``decode`` (onnxruntime), so it needs no torch.

Latent arrays are ``[T, L, C]``; rows ``0 .. n_latent_vertices-1`` are latent vertices; a
bundle may carry extra *global* rows after them (per-frame normalisation), which editing keeps
from the first shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vcm.errors import InputError


def _check_rows(rows: Sequence[int], n_latent_vertices: int) -> np.ndarray:
    rows = np.asarray(list(rows), dtype=np.int64)
    if rows.size == 0:
        raise InputError("name at least one latent vertex")
    bad = rows[(rows < 0) | (rows >= n_latent_vertices)]
    if bad.size:
        raise InputError(f"latent vertex {int(bad[0])} does not exist (the model has "
                         f"{n_latent_vertices}: 0..{n_latent_vertices - 1}; see `vcm latents`)")
    return rows


def mix_latents(za: np.ndarray, zb: np.ndarray, rows: Sequence[int],
                n_latent_vertices: int) -> np.ndarray:
    """Latents of A with the rows ``rows`` (latent vertices) replaced by B's."""
    rows = _check_rows(rows, n_latent_vertices)
    out = np.array(za, dtype=np.float32, copy=True)
    out[:, rows] = zb[:, rows]
    return out


def interpolate_latents(za: np.ndarray, zb: np.ndarray, rows: Sequence[int], steps: int,
                        n_latent_vertices: int) -> np.ndarray:
    """``steps`` latents going linearly from A to B on ``rows`` only; other rows stay A's.

    ``za``/``zb`` are ``[1, L, C]``; the result is ``[steps, L, C]`` (first = A, last = A with
    B's rows).
    """
    rows = _check_rows(rows, n_latent_vertices)
    t = np.linspace(0.0, 1.0, steps, dtype=np.float32)[:, None, None]
    out = np.repeat(np.asarray(za[:1], np.float32), steps, axis=0)
    out[:, rows] = (1 - t) * za[:1, rows] + t * zb[:1, rows]
    return out


@dataclass
class ReceptiveFields:
    """How strongly each latent vertex moves each mesh vertex.

    Attributes:
        influence: ``[n_latent_vertices, V]`` RMS displacement of each mesh vertex when that
            latent vertex's code is perturbed (over all its channels).
        owner: ``[V]`` the latent vertex that moves each mesh vertex most.
        latent_vertices: original-mesh index of each latent vertex.
        template: ``[V, 3]`` the reference shape the perturbation starts from.
    """

    influence: np.ndarray
    owner: np.ndarray
    latent_vertices: np.ndarray
    template: np.ndarray

    def locality(self) -> np.ndarray:
        """Per latent vertex: share of its displacement energy that falls inside its region."""
        energy = self.influence ** 2
        inside = np.array([energy[l, self.owner == l].sum() for l in range(len(energy))])
        return inside / np.maximum(energy.sum(axis=1), 1e-30)

    def table(self) -> list[dict[str, Any]]:
        """One row per latent vertex: index, mesh vertex, position, region size and locality."""
        loc = self.locality()
        n = self.owner.size
        rows = []
        for l, v in enumerate(self.latent_vertices):
            size = int((self.owner == l).sum())
            rows.append({
                "latent": l,
                "vertex": int(v),
                "position": [float(x) for x in self.template[int(v)]],
                "region_vertices": size,
                "region_share": size / n,
                "locality": float(loc[l]),
            })
        return rows


def receptive_fields(bundle: Any, reference: np.ndarray | None = None,
                     relative_step: float = 0.1) -> ReceptiveFields:
    """Measure receptive fields by perturbing each latent vertex's code through the decoder.

    Args:
        bundle: a loaded model bundle (``encode``, ``decode``, ``template``,
            ``n_latent_vertices``, ``latent_vertices``).
        reference: ``[V, 3]`` shape to perturb around (default: the bundle's template).
        relative_step: perturbation size as a fraction of the latent code's spread.
    """
    template = np.asarray(bundle.template if reference is None else reference, np.float32)
    z0 = bundle.encode(template[None])
    n_lv = int(bundle.n_latent_vertices)
    _, _, c = z0.shape
    scale = float(np.std(z0[0, :n_lv])) or 1.0
    eps = relative_step * scale
    batch = np.repeat(z0, n_lv * c, axis=0)
    for l in range(n_lv):
        for ch in range(c):
            batch[l * c + ch, l, ch] += eps
    base = bundle.decode(z0)[0]
    moved = bundle.decode(batch) - base[None]
    disp2 = (moved.astype(np.float64) ** 2).sum(axis=2).reshape(n_lv, c, -1).sum(axis=1)
    influence = np.sqrt(disp2 / c) / eps
    owner = influence.argmax(axis=0)
    return ReceptiveFields(influence=influence.astype(np.float32), owner=owner,
                           latent_vertices=np.asarray(bundle.latent_vertices, np.int64),
                           template=template)


def region_colours(owner: np.ndarray, n_regions: int) -> np.ndarray:
    """Distinct uint8 RGB colours per vertex from its region index (golden-ratio hues)."""
    import colorsys

    palette = np.array([colorsys.hsv_to_rgb((i * 0.618034) % 1.0, 0.75, 0.95)
                        for i in range(max(n_regions, 1))])
    return (palette[owner] * 255).round().astype(np.uint8)


def geodesic_extremities(positions: np.ndarray, edges: np.ndarray, count: int = 5) -> np.ndarray:
    """A centre vertex plus ``count`` geodesic extremities, as latent-vertex placements.

    The centre is the vertex nearest the centroid (the torso of a body); each next vertex is
    the one farthest, along the mesh, from all chosen so far. On a human this gives head,
    hands and feet; on a cloth its corners; on anything it spreads the latent vertices so each
    governs a distinct part. Distances are Dijkstra over edge lengths; disconnected parts are
    reached through their nearest vertices (Euclidean), so multi-component meshes work too.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    pos = np.asarray(positions, np.float64)
    n = len(pos)
    e = np.asarray(edges, np.int64)
    w = np.linalg.norm(pos[e[:, 0]] - pos[e[:, 1]], axis=1) + 1e-12
    graph = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    centre = int(np.argmin(np.linalg.norm(pos - pos.mean(axis=0), axis=1)))
    chosen = [centre]
    dist = dijkstra(graph, directed=False, indices=centre)
    for _ in range(count):
        # Unreachable vertices (other components) count by Euclidean distance, scaled up so a
        # separate part is visited before the far end of this one only when it is far away.
        d = np.where(np.isfinite(dist), dist,
                     np.linalg.norm(pos - pos[chosen].mean(axis=0), axis=1))
        d[chosen] = -1.0
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        dist = np.minimum(dist, dijkstra(graph, directed=False, indices=nxt))
    return np.asarray(chosen, np.int64)
