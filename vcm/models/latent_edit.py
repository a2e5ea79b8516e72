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
    n_lv = int(bundle.n_latent_vertices)
    if n_lv < 1:
        raise InputError("this model has no latent vertices to map (a piecewise-rigid model's code "
                         "is one row of region maps and PCA coefficients)", getattr(bundle, "path", None))
    template = np.asarray(bundle.template if reference is None else reference, np.float32)
    z0 = bundle.encode(template[None])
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


def write_receptive_mesh(bundle: Any, fields: ReceptiveFields, path: str,
                         png: bool = True) -> list[str]:
    """Write the template coloured by region (the latent vertex that moves each vertex most).

    ``path`` is usually a ``.ply`` (vertex colours for MeshLab or Blender); a PNG render is
    written next to it as ``<stem>.png`` unless ``png`` is false. Returns the paths written.
    The file writing itself lives in :func:`vcm.render.write_coloured_mesh`.
    """
    from vcm.render import write_coloured_mesh

    n_regions = len(fields.latent_vertices)
    colours = region_colours(fields.owner, n_regions)
    return write_coloured_mesh(path, fields.template, bundle.topology, colours,
                               title=f"receptive fields of {n_regions} latent vertices",
                               png=png)


def change_colours(change: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """uint8 RGB per vertex for a change magnitude ``[V]`` (grey = none, red = ``vmax``)."""
    change = np.asarray(change, np.float64)
    vmax = float(vmax if vmax is not None else np.percentile(change, 99)) or 1.0
    t = np.clip(change / vmax, 0.0, 1.0)[:, None]
    grey = np.array([200.0, 200.0, 200.0])
    red = np.array([215.0, 25.0, 28.0])
    return ((1 - t) * grey + t * red).round().astype(np.uint8)


@dataclass
class MixReport:
    """What mixing latent rows from B into A did, region by region (distances in mesh units).

    ``change`` is ``|mix - recon(A)|`` per vertex, split by ``region`` (vertices owned by the
    taken rows) in :meth:`summary`; ``recon_error`` is ``|recon(A) - A|`` per vertex (the
    model's own error); ``target_change`` is ``|B' - recon(A)|`` where ``B'`` decodes all of B's
    latent vertices with A's global row, i.e. what taking *every* row would change.
    """

    rows: list[int]
    region: np.ndarray
    change: np.ndarray
    recon_error: np.ndarray
    target_change: np.ndarray
    mixed: np.ndarray
    recon_a: np.ndarray
    b_like_a: np.ndarray

    def summary(self) -> dict[str, float]:
        inside, outside = self.change[self.region], self.change[~self.region]
        return {
            "region_vertices": int(self.region.sum()),
            "inside_mean": float(inside.mean()) if inside.size else 0.0,
            "inside_target_mean": float(self.target_change[self.region].mean())
            if inside.size else 0.0,
            "outside_mean": float(outside.mean()) if outside.size else 0.0,
            "outside_p95": float(np.percentile(outside, 95)) if outside.size else 0.0,
            "outside_max": float(outside.max()) if outside.size else 0.0,
            "recon_mean": float(self.recon_error.mean()),
            "recon_p95": float(np.percentile(self.recon_error, 95)),
        }


def mix_report(bundle: Any, a: np.ndarray, b: np.ndarray, rows: Sequence[int],
               fields: ReceptiveFields) -> MixReport:
    """Mix ``rows`` of B into A (both ``[V, 3]``) and measure the change inside and outside
    their region (``fields.owner`` in ``rows``) against the reconstruction of A."""
    n_lv = int(bundle.n_latent_vertices)
    rows = _check_rows(rows, n_lv)
    z = bundle.encode(np.stack([a, b]).astype(np.float32))
    za, zb = z[:1], z[1:]
    recon_a = bundle.decode(za)[0]
    mixed = bundle.decode(mix_latents(za, zb, rows, n_lv))[0]
    # B's whole shape placed like A (every latent vertex from B, A's global row if any).
    b_like_a = bundle.decode(mix_latents(za, zb, range(n_lv), n_lv))[0]
    return MixReport(rows=[int(r) for r in rows], region=np.isin(fields.owner, rows),
                     change=np.linalg.norm(mixed - recon_a, axis=1),
                     recon_error=np.linalg.norm(recon_a - a, axis=1),
                     target_change=np.linalg.norm(b_like_a - recon_a, axis=1),
                     mixed=mixed, recon_a=recon_a, b_like_a=b_like_a)


def body_part_labels(positions: np.ndarray, vertices: Sequence[int]) -> list[str]:
    """Name placements from :func:`geodesic_extremities` on an upright body, by position.

    The first vertex is the centre ("torso"); the up axis is the axis of largest extent; of
    the others the highest is the "head", the two lowest are feet, the rest hands. Left and
    right are not told apart (the mesh has no known facing), so sides are numbered.
    """
    pos = np.asarray(positions, np.float64)
    vertices = [int(v) for v in vertices]
    labels = ["torso"] + [""] * (len(vertices) - 1)
    if len(vertices) < 2:
        return labels
    up = int(np.argmax(np.ptp(pos, axis=0)))
    others = sorted(range(1, len(vertices)), key=lambda i: pos[vertices[i], up])
    head, rest = others[-1], others[:-1]
    labels[head] = "head"
    for k, i in enumerate(rest[:2]):
        labels[i] = f"foot {k + 1}"
    for k, i in enumerate(rest[2:]):
        labels[i] = f"hand {k + 1}"
    return labels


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
