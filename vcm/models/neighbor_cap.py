"""The neighbourhood cap: which ``cap`` entries of each neighbour-table row a layer keeps
(docs/models.md, "Neighbour cap")."""

from __future__ import annotations

import numpy as np

__all__ = ["CAP_ORDERS", "TIE_TOLERANCE", "cap_table"]


#: Relative distance difference under which two neighbours count as tied (regular grids).
TIE_TOLERANCE = 1e-5
CAP_ORDERS = ("distance", "hops", "index")


def cap_table(index: np.ndarray, mask: np.ndarray, cap: int | None,
              centers: np.ndarray | None = None, points: np.ndarray | None = None,
              order: str = "distance", hops: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Keep at most ``cap`` valid entries of each row of a neighbour table.

    ``order="distance"`` (needs ``centers [N_rows, 3]``, the position of each row's vertex, and
    ``points [N_cols, 3]``, the positions the table indexes, e.g. the template): the ``cap``
    entries nearest in Euclidean distance. Among neighbours tied at the cut (equal distance
    within :data:`TIE_TOLERANCE`, as on a regular grid), each pick is the one that keeps the
    kept offsets' sum smallest, so every side of the ring is represented; a centrally symmetric
    neighbourhood stays symmetric whenever the cap allows it.

    ``order="hops"`` (also needs ``hops``, the table's hop distances, e.g.
    ``SamplingLevel.down_dist``): nearer rings first, and within the ring that the cap cuts,
    the nearest in distance with the same balanced tie-break.

    ``order="index"``: the first ``cap`` entries in table order (hops, then vertex index; the
    pre-2026-12-15 behaviour, one-sided on regular grids). Also used when no positions are
    given.

    Returns ``(index [N_rows, min(K, cap)], mask)`` with valid entries left-packed, nearest
    first. ``cap=None`` returns the table unchanged.
    """
    index = np.asarray(index, np.int64)
    mask = np.asarray(mask, bool)
    if order not in CAP_ORDERS:
        raise ValueError(f"unknown neighbour order {order!r}; expected one of {CAP_ORDERS}")
    if cap is None or index.shape[1] <= cap:
        return index, mask
    if cap < 1:
        raise ValueError("cap must be >= 1")
    if order == "index" or centers is None or points is None:
        return index[:, :cap], mask[:, :cap]
    pts = np.asarray(points, np.float64)
    off = pts[index] - np.asarray(centers, np.float64)[:, None, :]
    geo = np.where(mask, np.linalg.norm(off, axis=2), np.inf)
    dist = geo
    if order == "hops":
        if hops is None:
            raise ValueError("order 'hops' needs the table's hop distances")
        # Rank by ring first: each ring starts past the largest distance of the table.
        span = 2.0 * float(np.max(np.where(mask, geo, 0.0), initial=0.0)) + 1.0
        dist = geo + np.asarray(hops, np.float64) * span
    # Stable sort by distance: ties keep table order, which the tie-break below replaces.
    srt = np.argsort(dist, axis=1, kind="stable")
    dsort = np.take_along_axis(dist, srt, 1)
    keep = srt[:, :cap].copy()
    nxt = dsort[:, cap]
    finite = np.isfinite(nxt)  # rows with more valid entries than the cap
    cut = np.where(finite, dsort[:, cap - 1], 0.0)
    geo_cut = np.take_along_axis(geo, srt[:, cap - 1:cap], 1)[:, 0]
    tol = TIE_TOLERANCE * np.maximum(np.where(finite, geo_cut, 0.0), 1e-30)
    tied = finite & (np.where(finite, nxt, 0.0) - cut <= tol)
    for r in np.nonzero(tied)[0]:
        d = dist[r]
        sure = np.nonzero(d < cut[r] - tol[r])[0]
        sure = sure[np.argsort(d[sure], kind="stable")]
        group = list(np.nonzero(np.abs(d - cut[r]) <= tol[r])[0])
        total = off[r, sure].sum(0)
        picked = []
        while len(sure) + len(picked) < cap:
            # Smallest resulting imbalance; exact ties fall back to table order.
            cost = [np.linalg.norm(total + off[r, j]) for j in group]
            best = int(np.argmin(np.round(np.asarray(cost) / max(geo_cut[r], 1e-30), 9)))
            j = group.pop(best)
            picked.append(j)
            total = total + off[r, j]
        keep[r] = np.concatenate([sure, np.asarray(picked, np.int64)])
    new_index = np.take_along_axis(index, keep, 1)
    new_mask = np.take_along_axis(mask, keep, 1)
    return np.where(new_mask, new_index, 0), new_mask
