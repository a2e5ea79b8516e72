"""Candidate predictors for warp-softbody-twist (lossless-study.md §2): temporal orders, per-vertex
order choice from decoded values, a per-chunk least-squares blend and the neighbours' motion, each
measured as the exact bytes the kernel writes for the residuals on MAP_BINARY's integers k (the
three axes on the binary grid, remainder bits added; they do not depend on the predictor), in the
encoder's 64-frame chunks (frame 0 of each chunk intra, by the kernel's best weight).

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/softbody.py
"""

from __future__ import annotations

import json
from math import comb

import numpy as np
from common import HERE, MISSED, best_weights, binary_fields, bpvf, coded_bytes, load, raw_bits
from poses import Rules

from vcm.codec.quantize import predict

NAME = "warp-softbody-twist"
CHUNK = 64
OTHER = 13651  # header, topology section and index of today's stream (breakdown.py)


def order_pred(k: np.ndarray, t: int, n: int) -> np.ndarray:
    """Integer extrapolation of frame t from the n frames before it (order n: binomial weights)."""
    n = min(n, t)
    p = np.zeros(k.shape[1:], np.int64)
    for j in range(1, n + 1):
        p += (-1) ** (j + 1) * comb(n, j) * k[t - j]
    return p


def field_bytes(rows: np.ndarray, k0: np.ndarray, tables, w0: int) -> int:
    return sum(coded_bytes(np.concatenate([k0[None], rows]), tables, w0, 3))


def chunk_candidates(k: np.ndarray, x: np.ndarray, R: Rules, tables) -> dict[str, int]:
    n = len(k)
    w0 = int(np.argmin([sum(coded_bytes(k[:1], tables, w, 0)) for w in range(4)]))
    out = {}
    for tm in range(4):
        out[f"kernel tmode {tm} (best weights)"] = sum(best_weights(predict(k, tm), tables))
    res = {m: np.stack([k[t] - order_pred(k, t, m) for t in range(1, n)]) for m in range(1, 7)}
    for m in range(1, 7):
        out[f"order {m}"] = field_bytes(res[m], k[0], tables, w0)
    # per vertex and axis, the order whose residual was least at frame t-1 (the decoder has it)
    for opts in ((1, 2, 3), (2, 3, 4), (1, 2, 3, 4, 5)):
        st = np.stack([res[m] for m in opts])  # [C, n-1, V, 3]
        pick = np.zeros(st.shape[1:], np.int64)
        pick[0] = opts.index(min(opts[-1], 3)) if 3 in opts else 0
        pick[1:] = np.argmin(np.abs(st[:, :-1]), axis=0)
        out[f"per-vertex order of least |r| at t-1 {opts}"] = field_bytes(
            np.take_along_axis(st, pick[None], axis=0)[0], k[0], tables, w0)
        # ... at frame t on the decoded mean neighbours
        sel = np.empty_like(res[1])
        for i in range(n - 1):
            cost = np.stack([R.nb_sum(np.abs(st[c, i]).astype(np.float64)) for c in range(len(opts))])
            sel[i] = np.take_along_axis(st[:, i], np.argmin(cost, axis=0)[None], axis=0)[0]
        out[f"per-vertex order of least neighbour |r| at t {opts}"] = field_bytes(sel, k[0], tables, w0)
    # order 3 plus the decoded neighbours' order-3 residual at t (mean, rounded): motion shared locally
    r3 = res[3]
    nb = np.stack([R.nb_sum(r3[i].astype(np.float64)) for i in range(n - 1)])
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.where(R.m_count[None, :, None] > 0, np.rint(nb / np.maximum(R.m_count, 1)[None, :, None]), 0)
    for g, lab in ((0.5, "1/2"), (0.25, "1/4")):
        out[f"order 3 + {lab} neighbours' order-3 residual"] = field_bytes(
            r3 - np.rint(g * corr).astype(np.int64), k[0], tables, w0)
    # least-squares blend of the order 1..4 predictions per chunk and axis (coefficients would be
    # sent as float64: 4 x 3 x 8 bytes, counted)
    bl = np.empty_like(r3)
    for a in range(3):
        P = np.stack([(k[1:, :, a] - res[m][..., a]).reshape(-1) for m in (1, 2, 3, 4)], axis=1)
        P = P.astype(np.float64)
        y = k[1:, :, a].reshape(-1).astype(np.float64)
        c, *_ = np.linalg.lstsq(P, y, rcond=None)
        bl[..., a] = (y - np.rint(P @ c)).reshape(n - 1, -1).astype(np.int64)
    out["least-squares blend of orders 1-4 per chunk/axis"] = field_bytes(bl, k[0], tables, w0) + 96
    out["raw share order 3"] = raw_bits(r3) / 8 / out["order 3"]
    return out


def main() -> None:
    x, tables, _ = load(NAME)
    T, V, _ = x.shape
    R = Rules(tables, V)
    total: dict[str, float] = {}
    rem_total = 0
    chunks = []
    for c0 in range(0, T, CHUNK):
        xc = x[c0:c0 + CHUNK]
        k, qs, rem = binary_fields(xc)
        rem_total += (rem + 7) // 8
        cc = chunk_candidates(k, xc, R, tables)
        chunks.append({"first": c0, "n": len(xc), "Q": qs, "remainder_bytes": (rem + 7) // 8, **cc})
        for key, v in cc.items():
            total[key] = total.get(key, 0) + v
        print(f"chunk {c0}: Q {qs} remainders {(rem + 7) // 8}")
    best = MISSED[NAME]
    print(f"{NAME}: T={T} V={V} remainders {rem_total} B, other {OTHER} B")
    for key, v in sorted(total.items(), key=lambda kv: kv[1]):
        if key.startswith("raw share"):
            continue
        tot = v + rem_total + OTHER
        print(f"  {key:62s} {int(v):9d} B  {bpvf(tot, T, V):6.2f} bpvf x{bpvf(tot, T, V) / best:.3f}")
    (HERE / "softbody.json").write_text(json.dumps({"T": T, "V": V, "remainder_bytes": rem_total,
                                                     "other_bytes": OTHER, "chunks": chunks}, indent=1))


if __name__ == "__main__":
    main()
