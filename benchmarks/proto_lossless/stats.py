"""Statistics of the softbody's order-3 residuals (lossless-study.md §3): typical size, sign
correlation in time and with the decoded neighbours, persistence of the magnitude per vertex; and
the rigid local-frame pose predictor tried on its first chunk.

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/stats.py
"""

from __future__ import annotations

import numpy as np
from common import binary_fields, coded_bytes, load
from poses import Rules, predictions, to_k
from softbody import _cdiv, order_pred, rotation_pred

from vcm.codec.lossless import float_to_ordered


def corr(a: np.ndarray, b: np.ndarray) -> float:
    return round(float(np.corrcoef(a.ravel(), b.ravel())[0, 1]), 3)


def neighbour_rotation(x64: np.ndarray, t: int, R: Rules, own_change: bool) -> np.ndarray:
    """Frame t (>= 3) with x-z rotated by the decoded neighbours' mean ratio c_t / c_(t-1) of this
    step (``own_change``: the vertex's own last ratio times the neighbours' change of ratio);
    rotation order 1 where a ratio is not finite or there is no neighbour."""
    p1 = rotation_pred(x64, t, 1)
    with np.errstate(all="ignore"):
        re, im = _cdiv(x64[t, :, 0], x64[t, :, 2], x64[t - 1, :, 0], x64[t - 1, :, 2])
        re1, im1 = _cdiv(x64[t - 1, :, 0], x64[t - 1, :, 2], x64[t - 2, :, 0], x64[t - 2, :, 2])
        ok = np.isfinite(re) & np.isfinite(im) & np.isfinite(re1) & np.isfinite(im1)
        re, im, re1, im1 = (np.where(ok, a, 0.0) for a in (re, im, re1, im1))
        cnt = R.nb_sum(ok.astype(float))
        nre, nim = R.nb_sum(re) / cnt, R.nb_sum(im) / cnt
        if own_change:
            cre, cim = _cdiv(nre, nim, R.nb_sum(re1) / cnt, R.nb_sum(im1) / cnt)
            nre, nim = re1 * cre - im1 * cim, re1 * cim + im1 * cre
        a, b = x64[t - 1, :, 0], x64[t - 1, :, 2]
        gx, gz = a * nre - b * nim, a * nim + b * nre
    good = np.isfinite(gx) & np.isfinite(gz) & (cnt > 0)
    p = p1.copy()
    p[:, 0] = np.where(good, gx, p1[:, 0])
    p[:, 2] = np.where(good, gz, p1[:, 2])
    return p


def main() -> None:
    x, tables, _ = load("warp-softbody-twist")
    xc = x[:64]
    k, qs, _ = binary_fields(xc)
    R = Rules(tables, x.shape[1])
    for name, f in (("grid k", k), ("bit patterns", float_to_ordered(xc))):
        r = np.stack([f[t] - order_pred(f, t, 3) for t in range(3, 64)])
        lg = np.log2(np.abs(r) + 1)
        nb = np.stack([R.nb_sum(r[i].astype(float)) for i in range(0, len(r), 6)]) / np.maximum(
            R.m_count, 1)[None, :, None]
        rr = r[::6]
        print(f"{name}, frames 3-63, per axis: mean log2(|r|+1) {lg.mean(axis=(0, 1)).round(2)}, median "
              f"{np.median(lg, axis=(0, 1)).round(2)}")
        print("  corr log|r| t vs t-1", [corr(lg[1:, :, a], lg[:-1, :, a]) for a in range(3)])
        print("  corr r t vs t-1", [corr(r[1:, :, a], r[:-1, :, a]) for a in range(3)])
        print("  corr r vs decoded neighbours' mean r", [corr(rr[..., a], nb[..., a]) for a in range(3)])
    x64 = xc.astype(np.float64)
    r3 = np.stack([k[t] - order_pred(k, t, 3) for t in range(1, 64)])
    rigid = np.stack([k[t] - to_k(predictions(x64[t], x64[t - 1], R)["rigid"], qs) for t in range(1, 64)])
    for label, rows in (("order 3", r3), ("rigid/prev", rigid)):
        print(f"first chunk, {label}: kernel bytes per axis",
              coded_bytes(np.concatenate([k[:1], rows]), tables, 3, 3))
    for c0 in (0, 64):  # the rotation of this step taken from the decoded neighbours
        xc = x[c0:c0 + 64]
        k, qs, _ = binary_fields(xc)
        x64 = xc.astype(np.float64)
        rows = {"rotation 1": [k[t] - to_k(rotation_pred(x64, t, 1), qs) for t in range(1, 64)]}
        for label, own in (("neighbours' rotation", False), ("own rotation x neighbours' change", True)):
            rows[label] = rows["rotation 1"][:2] + [k[t] - to_k(neighbour_rotation(x64, t, R, own), qs)
                                                    for t in range(3, 64)]
        for label, rr in rows.items():
            b = coded_bytes(np.concatenate([k[:1], np.stack(rr)]), tables, 3, 3)
            print(f"chunk {c0}, {label}: kernel bytes x + z {b[0] + b[2]}")


if __name__ == "__main__":
    main()
