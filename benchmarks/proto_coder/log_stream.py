"""Log the exact (axis, bucket, previous class, previous sign, residual) stream the kernel codes.

Prototype for docs/bench/fast-coder.md (issue 16). Runs ``vcm.compress`` on a mid-sequence
window of a shared set through the pure path (``VCM_KERNELS=python``, set here before vcm is
imported), with :func:`vcm.codec.kernels.reference.encode_value` and ``reference._finish``
wrapped in this process only (reference.py is not edited): every coding the encoder makes
(final chunk codings, trial windows, first-frame codings) is recorded with the bytes it
produced. The codings whose bytes appear in the written stream are the chunks' final
codings; they are written to ``OUT`` for ``proto_coder`` (format below), the rest are counted.

Usage (from the repository root)::

    python benchmarks/proto_coder/log_stream.py samba --frames 32 -o /tmp/samba.log

``PROTO_VCM_ROOT=DIR`` imports vcm from ``DIR`` (a ``git archive`` of a commit) instead of the
editable install, so that a tree with other helpers' uncommitted edits is not what is logged.

Log format (little-endian): ``b"VCMLOG1\\0"``, u32 codings; per coding u32 split (version 4's
three substreams), u32 bytes the kernel wrote, u64 values n, then n bytes axis, n bytes bucket,
n bytes previous class (0 / 1 / 2), n bytes previous sign context (0 / 1 / 2), n int64 residuals.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import tempfile
import time
from pathlib import Path

os.environ["VCM_KERNELS"] = "python"
if os.environ.get("PROTO_VCM_ROOT"):  # log another tree's vcm (e.g. a `git archive` of a commit)
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__module__.lower()
                        and "editable" not in getattr(f, "__name__", "").lower()]
    sys.path.insert(0, os.environ["PROTO_VCM_ROOT"])

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from _data import DATA, load_sequence  # noqa: E402

from vcm.codec.kernels import reference  # noqa: E402


def _sequence(name: str) -> tuple[np.ndarray, np.ndarray]:
    if name == "warp-softbody-twist":
        with np.load(next((DATA / name).glob("*.npz"))) as d:
            return np.asarray(d["positions"], np.float32), np.asarray(d["tets"], np.int32)
    return load_sequence(name)


class _Recorder:
    """Collects the values coded by each encoder list, keyed by the first encoder's id."""

    def __init__(self) -> None:
        self.current: dict[int, list[tuple[int, int, int, int, int]]] = {}
        self.codings: list[tuple[bool, bytes, list[tuple[int, int, int, int, int]]]] = []
        self.modes: list[str] = []  # per coding: "grid"/"loop" and its frames, for the summary
        self._mode: list[str] = []

    def wrap(self) -> None:
        encode_value, finish, chunk = reference.encode_value, reference._finish, reference._chunk

        def logged_chunk(tables, n, fine, w0, w1, src, e, d):
            if e is not None:
                self._mode.append(f"{'loop' if fine else 'grid'} {n} fr w{w0}/{w1}")
            return chunk(tables, n, fine, w0, w1, src, e, d)

        def logged_value(e, m, a, b, pc, sc, r):
            self.current.setdefault(id(m), []).append((a, b, pc, sc, r))
            return encode_value(e, m, a, b, pc, sc, r)

        def logged_finish(e, split):
            out = finish(e, split)
            # one _Models per chunk coding: the values coded since are this coding's; the
            # model object is not reachable from here, so the last started list is taken
            key = next(reversed(self.current))
            self.codings.append((split, out, self.current.pop(key)))
            self.modes.append(self._mode.pop() if self._mode else "?")
            return out

        reference.encode_value = logged_value
        reference._finish = logged_finish
        reference._chunk = logged_chunk


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("set")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("-o", "--out", required=True)
    args = ap.parse_args()

    import vcm
    from vcm.formats import Topology
    from vcm.pipeline import default_max_error

    x, cells = _sequence(args.set)
    x = np.ascontiguousarray(x, np.float32)
    bound = default_max_error(x.min(axis=(0, 1)), x.max(axis=(0, 1)))  # the whole set's, as the bench
    start = max(0, len(x) // 2 - args.frames // 2)
    window = np.ascontiguousarray(x[start:start + args.frames])
    mesh = cells if cells.shape[1] == 3 else Topology(window.shape[1], "tetra", cells)
    rec = _Recorder()
    rec.wrap()
    t = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "w.vcm"
        report = vcm.compress(window, path, cells=mesh, max_error=bound, threads=1)
        stream = path.read_bytes()
    cpu = time.process_time() - t
    kept = [i for i, c in enumerate(rec.codings) if c[1] and c[1] in stream]
    final = [rec.codings[i] for i in kept]
    n_all = sum(len(c[2]) for c in rec.codings)
    n_final = sum(len(c[2]) for c in final)
    with open(args.out, "wb") as f:
        f.write(b"VCMLOG1\0" + struct.pack("<I", len(final)))
        for split, blob, vals in final:
            arr = np.asarray(vals, np.int64).reshape(-1, 5)
            f.write(struct.pack("<IIQ", int(split), len(blob), len(arr)))
            for col in range(4):
                f.write(arr[:, col].astype(np.uint8).tobytes())
            f.write(arr[:, 4].astype("<i8").tobytes())
    print(f"{args.set}: frames {start}..{start + len(window) - 1} of {len(x)}, V={window.shape[1]}, "
          f"bound {bound:.6g}, stream {len(stream)} B ({report.bpvf:.3f} bpvf), codings {len(rec.codings)} "
          f"({n_all} values), final {len(final)} ({n_final} values, {sum(len(c[1]) for c in final)} B, "
          f"split {[int(c[0]) for c in final]}, {[rec.modes[i] for i in kept]}), {cpu:.0f} s CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
