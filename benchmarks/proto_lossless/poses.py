"""Candidate predictors for the pose sets (lossless-study.md §2), each measured as the exact bytes
the kernel writes for its residuals on MAP_BINARY's integers k (all three axes on the binary grid,
their raw remainder bits added: those do not depend on the predictor).

Every prediction reads only what a decoder has when it reaches vertex v of frame t in traversal
order: frames < t, and in frame t the vertices decoded before v (the kernel's parallelogram rules
and mean neighbours are such vertices). Predictions are float64 IEEE arithmetic (+ - * / sqrt,
in a fixed order) on the decoded float32 values, then ``trunc(P / 2^Q)`` (exact) gives the
predicted k; the residual k - k_pred is coded by the kernel with weight 3 (no further spatial
prediction), frame 0 by the kernel's own best spatial weight (the same for every candidate).

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/poses.py [sets]
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
from common import HERE, MET_POSES, MISSED, best_weights, binary_fields, bpvf, coded_bytes, load, raw_bits

from vcm.codec import lossless
from vcm.codec.lossless import float_to_ordered
from vcm.codec.quantize import predict


class Rules:
    """The traversal's parallelogram rules and mean neighbours as flat arrays over vertex ids."""

    def __init__(self, tables, V: int) -> None:
        order, mptr, midx, pptr, pidx = (np.asarray(a, np.int64) for a in tables.astuple())
        n_rules = np.diff(pptr)
        self.owner = np.repeat(order, n_rules)  # vertex id each rule predicts
        r = pidx.reshape(-1, 3)
        self.a, self.b, self.o = r[:, 0], r[:, 1], r[:, 2]
        self.count = np.bincount(self.owner, minlength=V).astype(np.float64)
        n_mean = np.diff(mptr)
        self.m_owner = np.repeat(order, n_mean)
        self.m_nb = midx
        self.m_count = np.bincount(self.m_owner, minlength=V).astype(np.float64)
        self.V = V

    def rule_mean(self, per_rule: np.ndarray) -> np.ndarray:
        """Mean over each vertex's rules of a per-rule [R, 3] quantity (NaN where none)."""
        out = np.zeros((self.V, 3))
        np.add.at(out, self.owner, per_rule)
        with np.errstate(invalid="ignore", divide="ignore"):
            return out / self.count[:, None]

    def nb_sum(self, per_vertex: np.ndarray) -> np.ndarray:
        """Sum over each vertex's decoded mean neighbours of a per-vertex [V] or [V, k] quantity."""
        out = np.zeros((self.V,) + per_vertex.shape[1:])
        np.add.at(out, self.m_owner, per_vertex[self.m_nb])
        return out


def _frames(x: np.ndarray, R: Rules) -> np.ndarray:
    """Per rule, the orthonormal frame [R, 3, 3] (rows e1, e2, n) of triangle (a, b, o) in ``x``."""
    u = x[R.a] - x[R.o]
    w = x[R.b] - x[R.o]
    e1 = u / np.linalg.norm(u, axis=1, keepdims=True)
    n = np.cross(u, w)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return np.stack([e1, e2, n], axis=1)


def predictions(xt: np.ndarray, xs: np.ndarray, R: Rules) -> dict[str, np.ndarray]:
    """Float64 predictions [V, 3] of frame t (``xt``, of which each prediction reads only the rule
    vertices) from a reference frame ``xs`` (decoded): intra parallelogram, delta parallelogram
    (the kernel's tmode 1 + weight 2), the rigid local frame and the similarity local frame."""
    pt = xt[R.a] + xt[R.b] - xt[R.o]
    ps = xs[R.a] + xs[R.b] - xs[R.o]
    off = xs[R.owner] - ps  # the reference's parallelogram error, in its own orientation
    out = {"intra": R.rule_mean(pt), "delta": R.rule_mean(pt + off)}
    with np.errstate(invalid="ignore", divide="ignore"):
        Ft, Fs = _frames(xt, R), _frames(xs, R)
        local = np.einsum("rij,rj->ri", Fs, off)  # the error in the reference triangle's frame
        rigid = np.einsum("rji,rj->ri", Ft, local)  # ... placed in frame t's triangle
        out["rigid"] = R.rule_mean(pt + rigid)
        scale = (np.linalg.norm(xt[R.a] - xt[R.o], axis=1) + np.linalg.norm(xt[R.b] - xt[R.o], axis=1)) / (
            np.linalg.norm(xs[R.a] - xs[R.o], axis=1) + np.linalg.norm(xs[R.b] - xs[R.o], axis=1))
        out["similar"] = R.rule_mean(pt + rigid * scale[:, None])
    # degenerate triangles (zero edge or area): NaN; fall back to the delta prediction there
    for key in ("rigid", "similar"):
        bad = ~np.isfinite(out[key])
        out[key][bad] = out["delta"][bad]
    # vertices without rules: the reference's value moved by the mean neighbours' motion, or kept
    none = R.count == 0
    if none.any():
        d = R.nb_sum(xt - xs)
        with np.errstate(invalid="ignore", divide="ignore"):
            mv = xs + d / R.m_count[:, None]
        mv[R.m_count == 0] = xs[R.m_count == 0]
        for v in out.values():
            if v is out["intra"]:  # the mean neighbours' value, or 0 (the kernel's weights)
                mean = R.nb_sum(xt)[none] / np.maximum(R.m_count[none, None], 1)
                v[none] = np.where(R.m_count[none, None] > 0, mean, 0.0)
            else:
                v[none] = mv[none]
    return out


def to_k(p: np.ndarray, qs: list[int]) -> np.ndarray:
    """Predicted k: trunc(P / 2^Q) per axis (P finite float64), as k is of x."""
    k = np.empty(p.shape, np.int64)
    for a in range(3):
        k[:, a] = np.trunc(np.ldexp(p[:, a], -qs[a])).astype(np.int64)
    return k


def select_by_neighbours(res: dict[str, np.ndarray], R: Rules) -> np.ndarray:
    """Per vertex and axis, the residual of the candidate whose |residual| summed over the vertex's
    decoded mean neighbours (same frame, known to the decoder) is least; ties to the first."""
    names = list(res)
    cost = np.stack([R.nb_sum(np.abs(res[n]).astype(np.float64)) for n in names])  # [C, V, 3]
    pick = np.argmin(cost, axis=0)
    stacked = np.stack([res[n] for n in names])
    return np.take_along_axis(stacked, pick[None], axis=0)[0]


def _other_breakdowns() -> dict:
    """breakdown.py's results for sets other than the four (breakdown-SETS.json files)."""
    out = {}
    for f in HERE.glob("breakdown-*.json"):
        out.update(json.loads(f.read_text()))
    return out


def run(name: str) -> dict:
    x, tables, _ = load(name)
    T, V, _ = x.shape
    R = Rules(tables, V)
    k, qs, rem = binary_fields(x)
    x64 = x.astype(np.float64)
    out = {"T": T, "V": V, "remainder_bytes": (rem + 7) // 8, "Q": qs}
    # the kernel's own: best temporal mode (0..3 differencing) and best weights, exact bytes
    kern = {}
    for tm in range(4 if T > 3 else 2):
        kern[tm] = sum(best_weights(predict(k, tm), tables))
    out["kernel_tmode"] = kern
    f0 = best_weights(k[:1], tables)
    out["frame0_bytes"] = sum(f0)
    w0 = int(np.argmin([sum(coded_bytes(k[:1], tables, w, 0)) for w in range(4)]))
    cands: dict[str, list[np.ndarray]] = {}
    bits: dict[str, list[np.ndarray]] = {}  # the same predictions on the ordered bit patterns
    for t in range(1, T):
        refs = {"prev": [t - 1], "first": [0], "all": list(range(t))}
        pred_t: dict[str, np.ndarray] = {}
        for rname, ss in refs.items():
            preds = [predictions(x64[t], x64[s], R) for s in ss]
            for pname in preds[0]:
                if pname == "intra" and rname != "prev":
                    continue
                p = np.mean([pp[pname] for pp in preds], axis=0) if len(preds) > 1 else preds[0][pname]
                pred_t[pname if pname == "intra" else f"{pname}/{rname}"] = p
        each = [predictions(x64[t], x64[s], R)["rigid"] for s in range(t)]
        pred_t["median(rigid/s, s<t)"] = np.median(np.stack(each), axis=0)
        res_t = {key: k[t] - to_k(p, qs) for key, p in pred_t.items()}
        ut = float_to_ordered(x[t])
        bit_t = {key: ut - float_to_ordered(p.astype(np.float32)) for key, p in pred_t.items()}
        sel = {"select(intra,delta/prev,rigid/prev)": ("intra", "delta/prev", "rigid/prev"),
               "select(rigid/*)": ("rigid/prev", "rigid/first", "rigid/all")}
        for key, names in sel.items():
            res_t[key] = select_by_neighbours({n: res_t[n] for n in names}, R)
            bit_t[key] = select_by_neighbours({n: bit_t[n] for n in names}, R)
        # every earlier frame as the rigid map's reference, one per vertex by the neighbours
        key = "select(rigid/s, s<t)"
        res_t[key] = select_by_neighbours({s: k[t] - to_k(p, qs) for s, p in enumerate(each)}, R)
        bit_t[key] = select_by_neighbours({s: ut - float_to_ordered(p.astype(np.float32))
                                           for s, p in enumerate(each)}, R)
        for key, r in res_t.items():
            cands.setdefault(key, []).append(r)
            bits.setdefault(key, []).append(bit_t[key])
    if os.environ.get("PROTO_DUMP"):  # the residual fields, for ctx_study.py (not kept in the repo)
        np.savez(Path(os.environ["PROTO_DUMP"]) / f"{name}.npz", k0=k[:1], w0=w0,
                 **{key.replace("/", "_"): np.stack(rows) for key, rows in cands.items()})
    u0 = float_to_ordered(x[:1])
    wb = int(np.argmin([sum(coded_bytes(u0, tables, w, 0)) for w in range(4)]))
    rem_axis = [(int(lossless._remainder_widths(k[..., a], qs[a]).sum()) + 7) // 8 for a in range(3)]
    out["remainder_axis_bytes"] = rem_axis
    table = {}
    for key, rows in cands.items():
        field = np.concatenate([k[:1], np.stack(rows)])
        b = coded_bytes(field, tables, w0, 3)
        bb = coded_bytes(np.concatenate([u0, np.stack(bits[key])]), tables, wb, 3)
        # per axis the smaller of the binary grid (kernel + remainders) and the bit patterns
        mixed = [min(b[a] + rem_axis[a], bb[a]) for a in range(3)]
        table[key] = {"bytes": sum(b), "axis": b, "bits_axis": bb, "mixed_bytes": sum(mixed),
                      "raw_bits": raw_bits(np.stack(rows))}
    # per frame, the best candidate of each frame (a per-frame choice: a byte each in a format)
    per_frame = []
    for t in range(1, T):
        sizes = {key: sum(coded_bytes(rows[t - 1][None], tables, 3, 3)) for key, rows in cands.items()}
        per_frame.append(sizes)
    out["per_frame"] = per_frame
    out["candidates"] = table
    # header, topology section, index and chunk fields of today's stream (breakdown.py)
    other = {"horse-poses": 15887, "cat-poses": 12718, "lion-poses": 9055,
             **{k: v["other_bytes"] for k, v in _other_breakdowns().items()}}.get(name, 0)
    out["other_bytes"] = other
    best = {**MISSED, **MET_POSES}[name]
    print(f"{name}: T={T} V={V} Q={qs} remainders {out['remainder_bytes']} B; frame 0 {out['frame0_bytes']} B;"
          f" kernel by tmode {kern}")
    for key, v in sorted(table.items(), key=lambda kv: kv[1]["bytes"]):
        tot = v["bytes"] + out["remainder_bytes"] + other
        mix = v["mixed_bytes"] + other
        v["total_grid_bpvf"], v["total_mixed_bpvf"] = bpvf(tot, T, V), bpvf(mix, T, V)
        print(f"  {key:40s} {v['bytes']:8d} B  grid {bpvf(tot, T, V):6.2f} bpvf x{bpvf(tot, T, V) / best:.3f}"
              f"  per-axis best {bpvf(mix, T, V):6.2f} x{bpvf(mix, T, V) / best:.3f}"
              f"  raw share {v['raw_bits'] / 8 / v['bytes']:.2f}")
    return out


def main() -> None:
    sets = sys.argv[1:] or [s for s in MISSED if s.endswith("poses")]
    res = {s: run(s) for s in sets}
    tag = "-" + "-".join(sys.argv[1:]) if sys.argv[1:] else ""
    (HERE / f"poses{tag}.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
