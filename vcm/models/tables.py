"""Padded neighbour tables split into width groups.

Neighbourhood sizes are uneven (a valence-12 vertex or a component link gives a 2-ring of 60
where the typical one is 19), and padding every row to the widest one wasted 3-4x of the gather
and contraction work on dance. Rows are therefore sorted by width and cut into at most
``MAX_GROUPS`` groups, each padded only to its own width; the cut points minimise the total
padded size. Layers compute each group separately and restore the row order with one
``index_select``. The result is exactly the unpadded operation (nothing is truncated).
"""

from __future__ import annotations

import numpy as np

MAX_GROUPS = 3


def split_widths(widths: np.ndarray, max_groups: int = MAX_GROUPS) -> list[np.ndarray]:
    """Row indices per group (ascending width), minimising ``sum(n_g * max_width_g)``."""
    widths = np.asarray(widths, np.int64)
    order = np.argsort(widths, kind="stable")
    w = widths[order]
    n = w.size
    if n == 0:
        return [order]
    # Candidate cuts: positions where the width changes. Brute force over <= 2 cuts.
    cuts = np.nonzero(np.diff(w))[0] + 1
    best = (n * int(w[-1]), ())
    for a in cuts:
        c = int(a) * int(w[a - 1]) + (n - int(a)) * int(w[-1])
        if c < best[0]:
            best = (c, (int(a),))
        if max_groups >= 3:
            for b in cuts[cuts > a]:
                c = (int(a) * int(w[a - 1]) + (int(b) - int(a)) * int(w[b - 1])
                     + (n - int(b)) * int(w[-1]))
                if c < best[0]:
                    best = (c, (int(a), int(b)))
    # A group costs a few extra kernel launches; only split when it saves a tenth of the work.
    if best[0] > 0.9 * n * int(w[-1]):
        return [order]
    bounds = [0, *best[1], n]
    return [order[bounds[i]:bounds[i + 1]] for i in range(len(bounds) - 1)]


def group_tables(index: np.ndarray, mask: np.ndarray, max_groups: int = MAX_GROUPS
                 ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``[(rows, index_g [n_g, K_g], mask_g [n_g, K_g]), ...]`` with valid entries left-packed."""
    index = np.asarray(index, np.int64)
    mask = np.asarray(mask, bool)
    # Left-pack valid entries (tables from graph_sampling already are; capped/edited ones may not).
    order = np.argsort(~mask, axis=1, kind="stable")
    index = np.take_along_axis(index, order, 1)
    mask = np.take_along_axis(mask, order, 1)
    widths = mask.sum(1)
    out = []
    for rows in split_widths(widths, max_groups):
        k = max(int(widths[rows].max()) if rows.size else 1, 1)
        out.append((rows.astype(np.int64), np.where(mask[rows, :k], index[rows, :k], 0),
                    mask[rows, :k]))
    return out


def table_entries(groups: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid entries of grouped tables as ``(row, col, flat)``, sorted by ``(row, col)``.

    ``flat`` is the entry's position in the concatenation of the groups' ``[n_g * K_g]``
    row-major tables (so per-entry parameters stored per group, like ``alpha``, can be
    gathered into entry order with one index)."""
    rows, cols, flat = [], [], []
    offset = 0
    for r, idx, msk in groups:
        n_g, k_g = idx.shape
        i, k = np.nonzero(msk)
        rows.append(r[i])
        cols.append(idx[i, k])
        flat.append(offset + i * k_g + k)
        offset += n_g * k_g
    row, col, pos = (np.concatenate(a).astype(np.int64) for a in (rows, cols, flat))
    order = np.lexsort((col, row))
    return row[order], col[order], pos[order]


def csr_structure(row: np.ndarray, col: np.ndarray, n_rows: int, n_cols: int
                  ) -> dict[str, np.ndarray]:
    """CSR index arrays of a sparse matrix with entries ``(row, col)`` (sorted by row), and of
    its transpose: ``crow``, ``col``; ``t_perm`` (entry order of the transpose), ``t_crow``,
    ``t_col``."""
    row = np.asarray(row, np.int64)
    col = np.asarray(col, np.int64)
    if row.size and np.any(np.diff(row) < 0):
        raise ValueError("entries must be sorted by row")
    crow = np.zeros(n_rows + 1, np.int64)
    np.cumsum(np.bincount(row, minlength=n_rows), out=crow[1:])
    t_perm = np.lexsort((row, col))
    t_crow = np.zeros(n_cols + 1, np.int64)
    np.cumsum(np.bincount(col, minlength=n_cols), out=t_crow[1:])
    return {"crow": crow, "col": col, "t_perm": t_perm, "t_crow": t_crow,
            "t_col": row[t_perm]}
