"""Round trip of the best pose candidate (lossless-study.md §4): the residuals of "select(rigid/s,
s<t)" coded by the kernel (weight 3), decoded by ``kernels.decode_grid``, and the positions rebuilt
frame by frame and traversal group by group from decoded values only; checked bit for bit. It shows
that the prediction needs no kernel change: the kernel's contexts read residuals only, so the
decoder decodes every residual first and reconstructs afterwards.

Prototype shortcut, stated: the remainder bits are handed to the rebuild as an array (a format
would store them in traversal order, so that a vertex's width, known once its k is, finds them).

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/roundtrip.py [set [window]]
"""

from __future__ import annotations

import sys
import time

import numpy as np
from common import binary_fields, load
from poses import Rules, predictions, to_k

from vcm.codec import kernels, lossless, spatial


def sub_rules(R: Rules, members: np.ndarray) -> Rules:
    """The rules and mean neighbours of the vertices ``members`` only (same order)."""
    S = object.__new__(Rules)
    inside = np.zeros(R.V, bool)
    inside[members] = True
    keep = inside[R.owner]
    S.owner, S.a, S.b, S.o = R.owner[keep], R.a[keep], R.b[keep], R.o[keep]
    mk = inside[R.m_owner]
    S.m_owner, S.m_nb = R.m_owner[mk], R.m_nb[mk]
    S.count, S.m_count, S.V = R.count, R.m_count, R.V
    return S


def refs(t: int, window: int) -> range:
    """The reference frames of frame t: the last ``window`` (0: every earlier frame)."""
    return range(max(0, t - window) if window else 0, t)


def encode(x: np.ndarray, R: Rules, tables, qs: list[int], k: np.ndarray, window: int) -> tuple[bytes, int]:
    x64 = x.astype(np.float64)
    w0 = int(np.argmin([len(kernels.encode_grid(k[:1], tables, w, 0, split=True)) for w in range(4)]))
    rows = []
    for t in range(1, len(x)):
        res = [k[t] - to_k(predictions(x64[t], x64[s], R)["rigid"], qs) for s in refs(t, window)]
        cost = np.stack([R.nb_sum(np.abs(r).astype(np.float64)) for r in res])
        rows.append(np.take_along_axis(np.stack(res), np.argmin(cost, axis=0)[None], axis=0)[0])
    field = np.concatenate([k[:1], np.stack(rows)])
    return kernels.encode_grid(field, tables, w0, 3, split=True), w0


def decode(data: bytes, n: int, w0: int, tables, groups: list[np.ndarray], R: Rules, qs: list[int],
           rem: np.ndarray, window: int) -> np.ndarray:
    y = kernels.decode_grid(data, n, tables, w0, 3, split=True)
    V = y.shape[1]
    out = np.empty((n, V, 3), np.float32)
    subs = [sub_rules(R, g) for g in groups]

    def values(kk: np.ndarray, rr: np.ndarray) -> np.ndarray:
        return np.stack([lossless.binary_values(kk[:, a], rr[:, a], qs[a], "rt") for a in range(3)], axis=1)

    out[0] = values(y[0], rem[0])
    for t in range(1, n):
        xt = np.full((V, 3), np.nan)
        kt = np.zeros((V, 3), np.int64)
        rs = refs(t, window)
        kp = np.zeros((len(rs), V, 3), np.int64)
        ref = out[rs.start:t].astype(np.float64)
        for g, S in zip(groups, subs, strict=True):
            for i in range(len(rs)):
                kp[i, g] = to_k(predictions(xt, ref[i], S)["rigid"], qs)[g]
            cost = np.stack([S.nb_sum(np.abs(kt - kp[i]).astype(np.float64)) for i in range(len(rs))])[:, g]
            pick = np.argmin(cost, axis=0)
            kt[g] = np.take_along_axis(kp[:, g], pick[None], axis=0)[0] + y[t, g]
            xt[g] = values(kt[g], rem[t, g])
        out[t] = xt.astype(np.float32)
    return out


def main() -> None:
    name = sys.argv[1] if len(sys.argv) > 1 else "horse-poses"
    window = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    x, tables, topo = load(name)
    trav = spatial.traversal_for(topo)
    R = Rules(tables, x.shape[1])
    k, qs, _ = binary_fields(x)
    rem = np.stack([lossless.binary_remainders(np.ascontiguousarray(x[..., a]), k[..., a], qs[a])[1]
                    for a in range(3)], axis=-1)
    c0 = time.process_time()
    data, w0 = encode(x, R, tables, qs, k, window)
    c1 = time.process_time()
    y = decode(data, len(x), w0, tables, trav.groups, R, qs, rem,
               window)
    c2 = time.process_time()
    same = y.tobytes() == x.tobytes()
    print(f"{name} (window {window or 'all'}): kernel bytes {len(data)}; {len(trav.groups)} traversal groups;"
          f" bit-exact round trip: {same}; CPU s encode {c1 - c0:.2f}, decode {c2 - c1:.2f} (numpy prototype)")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
