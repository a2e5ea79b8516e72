"""Candidate predictors for warp-softbody-twist (lossless-study.md §2): temporal orders, per-vertex
order choice from decoded values, a per-chunk least-squares blend and the neighbours' motion, each
measured as the exact bytes the kernel writes for the residuals on MAP_BINARY's integers k (the
three axes on the binary grid, remainder bits added; they do not depend on the predictor), in the
encoder's 64-frame chunks (frame 0 of each chunk intra, by the kernel's best weight).

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/softbody.py
"""

from __future__ import annotations

import json
import os
from math import comb

import numpy as np
from common import HERE, MISSED, best_weights, binary_fields, bpvf, coded_bytes, load, raw_bits
from poses import Rules, to_k

from vcm.codec import lossless
from vcm.codec.lossless import float_to_ordered
from vcm.codec.quantize import predict

NAME = "warp-softbody-twist"
CHUNK = int(os.environ.get("PROTO_CHUNK", 64))  # the encoder's lossless chunk (64 frames)
OTHER = 13651  # header, topology section and index of today's stream (breakdown.py)


def order_pred(k: np.ndarray, t: int, n: int) -> np.ndarray:
    """Integer extrapolation of frame t from the n frames before it (order n: binomial weights)."""
    n = min(n, t)
    p = np.zeros(k.shape[1:], np.int64)
    for j in range(1, n + 1):
        p += (-1) ** (j + 1) * comb(n, j) * k[t - j]
    return p


def field_bytes(rows: np.ndarray, k0: np.ndarray, tables, w0: int) -> list[int]:
    """Exact per-axis bytes of frame 0 (``k0``, weight ``w0``) and residual rows (weight 3)."""
    return coded_bytes(np.concatenate([k0[None], rows]), tables, w0, 3)


def _cdiv(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a + ib) / (c + id) in float64, spelled out (+ - * / in this order: one IEEE result)."""
    den = c * c + d * d
    return (a * c + b * d) / den, (b * c - a * d) / den


def rotation_pred(x64: np.ndarray, t: int, order: int) -> np.ndarray:
    """Frame t of a chunk predicted with the x-z plane as the complex plane (the twist's axis is
    y through x = z = 0): order 1, ``c[t-1] * (c[t-1] / c[t-2])`` (the last step's rotation and
    radial ratio repeated); order 2, that times the ratio's own change ``r1 / r2``; y and any
    value where a division fails (zero, non-finite) by the float order-3 extrapolation."""
    n = min(t, 3)
    p = [x64[t - 1], 2 * x64[t - 1] - x64[t - 2], (3 * x64[t - 1] - 3 * x64[t - 2]) + x64[t - 3]][n - 1].copy()
    if t < 2 or (order == 2 and t < 3):
        return p
    with np.errstate(all="ignore"):
        a, b = x64[t - 1, :, 0], x64[t - 1, :, 2]
        re, im = _cdiv(a, b, x64[t - 2, :, 0], x64[t - 2, :, 2])
        if order == 2:
            re2, im2 = _cdiv(x64[t - 2, :, 0], x64[t - 2, :, 2], x64[t - 3, :, 0], x64[t - 3, :, 2])
            qre, qim = _cdiv(re, im, re2, im2)
            re, im = re * qre - im * qim, re * qim + im * qre
        gx, gz = a * re - b * im, a * im + b * re
    ok = np.isfinite(gx) & np.isfinite(gz)
    p[:, 0] = np.where(ok, gx, p[:, 0])
    p[:, 2] = np.where(ok, gz, p[:, 2])
    return p


def chunk_candidates(k: np.ndarray, x: np.ndarray, R: Rules, tables, qs: list[int]) -> dict[str, list[int]]:
    """Per-axis exact bytes of each candidate on chunk ``k`` (MAP_BINARY integers of ``x``)."""
    n = len(k)
    x64 = x.astype(np.float64)
    w0 = int(np.argmin([sum(coded_bytes(k[:1], tables, w, 0)) for w in range(4)]))
    out = {}
    for tm in range(4):
        out[f"kernel tmode {tm} (best weights)"] = best_weights(predict(k, tm), tables)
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
    blend = field_bytes(bl, k[0], tables, w0)
    out["least-squares blend of orders 1-4 per chunk/axis"] = [b + 32 for b in blend]  # + 4 float64
    rot = {m: np.stack([k[t] - to_k(rotation_pred(x64, t, m), qs) for t in range(1, n)]) for m in (1, 2)}
    for m in (1, 2):
        out[f"rotation order {m} (x-z plane as complex numbers)"] = field_bytes(rot[m], k[0], tables, w0)
    cands = {"order 3": r3, "rot 1": rot[1], "rot 2": rot[2]}
    sel = np.empty_like(r3)
    for i in range(n - 1):
        cost = np.stack([R.nb_sum(np.abs(c[i]).astype(np.float64)) for c in cands.values()])
        both = np.stack([c[i] for c in cands.values()])
        sel[i] = np.take_along_axis(both, np.argmin(cost, axis=0)[None], 0)[0]
    key = "per vertex: order 3 / rotation 1 / rotation 2 by neighbours' |r| at t"
    out[key] = field_bytes(sel, k[0], tables, w0)
    st = np.stack(list(cands.values()))
    pick = np.zeros(st.shape[1:], np.int64)
    pick[1:] = np.argmin(np.abs(st[:, :-1]), axis=0)
    out["per vertex: order 3 / rotation 1 / rotation 2 by own |r| at t-1"] = field_bytes(
        np.take_along_axis(st, pick[None], axis=0)[0], k[0], tables, w0)
    out["raw share order 3"] = [raw_bits(r3) / 8 / sum(out["order 3"])] * 3
    # the y axis as today: its ordered bit patterns, integer order-3 differencing (no remainders)
    u = float_to_ordered(x)
    ub = field_bytes(np.stack([u[t] - order_pred(u, t, 3) for t in range(1, n)]), u[0], tables, 3)
    out["bits order 3"] = ub
    return out


def main() -> None:
    x, tables, _ = load(NAME)
    T, V, _ = x.shape
    R = Rules(tables, V)
    total: dict[str, float] = {}
    chunks = []
    for c0 in range(0, T, CHUNK):
        xc = x[c0:c0 + CHUNK]
        k, qs, rem = binary_fields(xc)
        cc = chunk_candidates(k, xc, R, tables, qs)
        rem_axis = [(int(lossless._remainder_widths(k[..., a], qs[a]).sum()) + 7) // 8 for a in range(3)]
        bits_y = cc.pop("bits order 3")[1]
        raw = cc.pop("raw share order 3")
        chunks.append({"first": c0, "n": len(xc), "Q": qs, "remainder_axis_bytes": rem_axis, "bits_y": bits_y,
                       "raw_share_order3": raw[0], "candidates": cc})
        for key, v in cc.items():
            # x and z on the binary grid; y the cheaper of the grid and its bit patterns (today's choice)
            b = v[0] + rem_axis[0] + v[2] + rem_axis[2] + min(v[1] + rem_axis[1], bits_y)
            total[key] = total.get(key, 0) + b
        print(f"chunk {c0}: Q {qs} remainders per axis {rem_axis}, y on bits {bits_y}")
    best = MISSED[NAME]
    print(f"{NAME}: T={T} V={V}, other {OTHER} B; bytes with remainders, y the cheaper of grid and bits")
    for key, v in sorted(total.items(), key=lambda kv: kv[1]):
        tot = v + OTHER
        print(f"  {key:62s} {int(v):9d} B  {bpvf(tot, T, V):6.2f} bpvf x{bpvf(tot, T, V) / best:.3f}")
    doc = {"T": T, "V": V, "other_bytes": OTHER, "chunk": CHUNK, "totals": total, "chunks": chunks}
    (HERE / f"softbody-{CHUNK}.json").write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
