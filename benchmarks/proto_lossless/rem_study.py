"""Estimate (not a coding): what an adaptive model of each remainder's top bit would save on the
MAP_BINARY axes (the remainders are stored raw today; lossless.md calls their top bit not uniform).
Static entropy of the top bit given the remainder's width, per axis, against its raw bit.

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/rem_study.py
"""

from __future__ import annotations

import numpy as np
from common import MISSED, binary_fields, load

from vcm.codec import lossless


def h(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-12, 1 - 1e-12)
    return -(p * np.log2(p) + (1 - p) * np.log2(1 - p))


def main() -> None:
    for name in MISSED:
        x, _, _ = load(name)
        xc = x[:64]
        k, qs, _ = binary_fields(xc)
        parts = []
        for a in range(3):
            nb, r = lossless.binary_remainders(np.ascontiguousarray(xc[..., a]), k[..., a], qs[a])
            nb, r = nb.reshape(-1), r.reshape(-1)
            keep = (nb > 0) & (nb < 32)
            top = (r[keep] >> (nb[keep] - 1)) & 1
            saved = 0.0
            for w in np.unique(nb[keep]):
                sel = nb[keep] == w
                saved += sel.sum() * (1 - h(np.array(top[sel].mean()))).item()
            total = int(nb[nb < 32].sum())
            parts.append(f"axis {a}: remainder bits {total}, top-bit entropy saves {saved:.0f}"
                         f" ({saved / total:.3%})")
        print(name, "(first 64 frames):", "; ".join(parts))


if __name__ == "__main__":
    main()
