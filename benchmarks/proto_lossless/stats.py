"""Statistics of the softbody's order-3 residuals (lossless-study.md §3): typical size, sign
correlation in time and with the decoded neighbours, persistence of the magnitude per vertex; and
the rigid local-frame pose predictor tried on its first chunk.

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/stats.py
"""

from __future__ import annotations

import numpy as np
from common import binary_fields, coded_bytes, load
from poses import Rules, predictions, to_k
from softbody import order_pred

from vcm.codec.lossless import float_to_ordered


def corr(a: np.ndarray, b: np.ndarray) -> float:
    return round(float(np.corrcoef(a.ravel(), b.ravel())[0, 1]), 3)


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


if __name__ == "__main__":
    main()
