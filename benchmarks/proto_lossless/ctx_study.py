"""Estimate (not a coding): what a magnitude context from the vertex's own previous residual would
save in the kernel's coder (lossless-study.md §2c). ctx_cost.c sums the ideal code length of the
kernel's binarisation and adaptive models with the bucket taken from the neighbours (mode 0, checked
against the kernel's real bytes), the vertex's own last |r| (1) or their mean (2).

    cc -O2 -shared -fPIC -o /tmp/x_ctx_cost.so benchmarks/proto_lossless/ctx_cost.c -lm
    PROTO_DUMP=/tmp/x_dump python benchmarks/proto_lossless/poses.py   # the pose residual fields
    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/ctx_study.py
"""

from __future__ import annotations

import ctypes
import json
import os

import numpy as np
from common import HERE, binary_fields, coded_bytes, load
from poses import to_k
from softbody import CHUNK, order_pred, rotation_pred

from vcm.codec.lossless import float_to_ordered

LIB = ctypes.CDLL(os.environ.get("PROTO_CTX_LIB", "/tmp/x_ctx_cost.so"))
DUMP = os.environ.get("PROTO_DUMP", "/tmp/x_dump")


def ctx_bits(r: np.ndarray, tables, mode: int) -> list[float]:
    """Ideal bits per axis of residual field ``r`` [n, V, 3] (weight 3: coded as they are)."""
    r = np.ascontiguousarray(r, np.int64)
    order, mptr, midx = (np.ascontiguousarray(a, np.int32) for a in (tables.order, tables.mptr, tables.midx))
    out = (ctypes.c_double * 3)()
    p = ctypes.c_void_p
    rc = LIB.ctx_cost(p(r.ctypes.data), r.shape[0], r.shape[1], p(order.ctypes.data), p(mptr.ctypes.data),
                      p(midx.ctypes.data), mode, out)
    assert rc == 0
    return list(out)


def study(label: str, r: np.ndarray, tables) -> dict:
    real = sum(coded_bytes(r, tables, 3, 3))
    est = {m: sum(ctx_bits(r, tables, m)) / 8 for m in (0, 1, 2)}
    print(f"  {label:48s} kernel {real:9d} B; model mode 0 {est[0]:11.0f} ({est[0] / real - 1:+.2%}); "
          f"own prev {est[1] / est[0] - 1:+.2%}; mean {est[2] / est[0] - 1:+.2%}")
    return {"kernel_bytes": real, "model_bytes": est}


def main() -> None:
    res = {}
    for name in ("horse-poses", "cat-poses", "lion-poses"):
        x, tables, _ = load(name)
        d = np.load(f"{DUMP}/{name}.npz")
        print(name)
        res[name] = {key: study(key, d[key], tables) for key in ("select(rigid_s, s<t)", "delta_prev")}
    name = "warp-softbody-twist"
    x, tables, _ = load(name)
    print(name)
    res[name] = {}
    for c0 in range(0, len(x), CHUNK):
        xc = x[c0:c0 + CHUNK]
        k, qs, _ = binary_fields(xc)
        u = float_to_ordered(xc)
        for dom, f in (("grid", k), ("bits", u)):
            r = np.stack([f[t] - order_pred(f, t, 3) for t in range(1, len(f))])
            res[name][f"{dom} order 3, chunk {c0}"] = study(f"{dom} order 3, frames {c0}+1..", r, tables)
        x64 = xc.astype(np.float64)
        r = np.stack([k[t] - to_k(rotation_pred(x64, t, 1), qs) for t in range(1, len(k))])
        res[name][f"grid rotation 1, chunk {c0}"] = study(f"grid rotation 1, frames {c0}+1..", r, tables)
    (HERE / f"ctx_study-{CHUNK}.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
