"""Shared set-up of the lossless study (docs/bench/lossless-study.md): the four missed sets, their
traversal, and exact coded sizes of integer fields through vcm's kernel.

``PROTO_VCM_ROOT=DIR`` imports vcm from ``DIR`` (a ``git archive`` of 1dee2cc, built in place)
instead of the editable install, so other helpers' uncommitted edits are not what is measured.
"""

from __future__ import annotations

import os
import struct
import sys
from pathlib import Path

if os.environ.get("PROTO_VCM_ROOT"):  # measure another tree's vcm (a `git archive` of a commit)
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__module__.lower()
                        and "editable" not in getattr(f, "__name__", "").lower()]
    sys.path.insert(0, os.environ["PROTO_VCM_ROOT"])

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from bench_rate_breakdown import _read  # noqa: E402  (the 13 sets, read as the benches do)

from vcm.codec import kernels, lossless, spatial  # noqa: E402

#: The four sets where lossless vcm misses 0.85 x the best of fpzip and pcodec, with that best
#: (bytes of docs/bench/lossless.json as bpvf).
MISSED = {"warp-softbody-twist": 49.91, "horse-poses": 63.17, "cat-poses": 65.47, "lion-poses": 66.77}
#: Sets already under 0.85x, to see the pose predictor elsewhere (best of fpzip, pcodec).
MET_POSES = {"elephant-poses": 63.13, "face-poses": 58.06, "horse-gallop": 41.21}


def load(name: str) -> tuple[np.ndarray, kernels.KernelTables, object]:
    """float32 positions [T, V, 3], the kernel tables of the mesh's traversal, the topology."""
    seq = _read(name)
    x = np.ascontiguousarray(seq.positions, np.float32)
    trav = spatial.traversal_for(seq.topology)
    return x, trav.tables, seq.topology


def coded_bytes(field: np.ndarray, tables: kernels.KernelTables, w0: int = 3, w1: int = 3) -> list[int]:
    """Exact bytes per axis of integer field [n, V, 3] coded grid-first by the kernel (stream
    version 4's split: three axis substreams; weight 3 = no spatial prediction, so ``field``
    is the residual itself)."""
    data = kernels.encode_grid(np.ascontiguousarray(field, np.int64), tables, w0, w1, split=True)
    lx, ly = struct.unpack_from("<II", data)
    return [lx, ly, len(data) - 8 - lx - ly]


def best_weights(field: np.ndarray, tables: kernels.KernelTables) -> list[int]:
    """Exact per-axis bytes of ``field`` with the best (w0, w1) of the kernel's 4 x 4 (frame 0, rest)."""
    best = None
    for w0 in range(4):
        for w1 in range(4) if len(field) > 1 else (0,):
            b = coded_bytes(field, tables, w0, w1)
            if best is None or sum(b) < sum(best):
                best = b
    return best


def raw_bits(r: np.ndarray) -> int:
    """Bits the kernel's coder writes raw (``direct``) for residuals ``r``: k - 1 per value of
    magnitude class k = floor(log2 |r|) >= 1 (the rest is modelled: zero flag, sign, class, one bit)."""
    mag = np.abs(np.asarray(r, np.int64)).reshape(-1)
    mag = mag[mag > 1]
    k = np.frexp(mag.astype(np.float64))[1] - 1
    return int(np.maximum(k - 1, 0).sum())


def binary_fields(x: np.ndarray) -> tuple[np.ndarray, list[int], int]:
    """MAP_BINARY of all three axes of chunk ``x``: k [n, V, 3], Q per axis, remainder bits."""
    ks, qs, rem = [], [], 0
    for a in range(3):
        xa = np.ascontiguousarray(x[..., a])
        q = lossless.binary_q(xa)
        k = lossless.binary_k(xa, q)
        ks.append(k)
        qs.append(q)
        rem += int(lossless._remainder_widths(k, q).sum())
    return np.stack(ks, axis=-1), qs, rem


def bpvf(n_bytes: float, T: int, V: int) -> float:
    return 8.0 * n_bytes / (T * V)
