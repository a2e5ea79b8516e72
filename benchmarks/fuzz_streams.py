"""Fuzz the ``.vcm`` stream reader with mutated small streams, or the compiled kernel directly.

Seeds: a model-free stream (topology section, version 4 kernel chunks), a lossless one, and
one made with a PCA model (latent chunks). Each input is a seed with one mutation:

- ``truncate``: cut at a random offset;
- ``flip``: 1-8 random bits flipped anywhere (mostly stopped by the CRCs);
- ``header``: one header field set to an edge value with the header CRC recomputed, so the
  checks behind the CRC (caps, counts, flags) are reached;
- ``chunk``: bits flipped inside one chunk payload with the chunk CRC recomputed, so the
  entropy decoder, the traversal and the residual checks see hostile bytes.

Every input is opened and fully decoded. The outcome must be a clean ``VcmError`` or a decode
whose frames are finite and of the right shape (a mutation the checks cannot see must not
crash). Anything else is a failure: another exception type, a decode past the time limit, or a
tracemalloc peak over the cap.

Run: ``python benchmarks/fuzz_streams.py --seconds 120``; prints inputs tried, accepted,
refused and failed per kind and the largest memory peak.

``--kernel N``: N inputs straight into the compiled decoder (``_ckernel.code_chunk``), which
is fast enough for 10^5 and more: range-coded blocks of four small meshes and one that
decodes on three threads (grid-first, closed-loop, lossless-sized values; version 3's one
stream and version 4's three substreams) with bits flipped, truncated, extended, replaced by
random bytes, with random weights, frame counts, fine-grid factors, substream lengths, the
other version's layout, one or three threads; closed-loop blocks also into the float32 output
(the ``unit`` argument), half of those over a base reconstruction (``rec``); decoded grid-first
blocks through ``unpredict_f32`` (random temporal mode, step, reconstruction and frame count).
Each must decode to values within the kernel's cap (2^50; finite float32) or raise
``ValueError``; a crash kills the process and a hang is stopped by a watchdog (faulthandler,
which also fires inside C code) after 20 s. Run it
under AddressSanitizer with an ``-fsanitize=address`` build of the extension (docs/security.md).
"""

from __future__ import annotations

import argparse
import datetime
import io
import platform
import random
import signal
import struct
import sys
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import grid_faces, wave_sequence  # noqa: E402

from vcm.codec import CallableModel, CodecParams, compress, open_stream  # noqa: E402
from vcm.codec.pca import PCAModel  # noqa: E402
from vcm.errors import VcmError  # noqa: E402
from vcm.formats import CellKind, Topology  # noqa: E402

KINDS = ("truncate", "flip", "header", "chunk")
EDGES = (0, 1, 2, 3, 2**16, 2**24, 2**31 - 1, 2**32 - 1)
MEMORY_CAP_MB = 256


class Hang(Exception):
    pass


def seeds() -> dict[str, tuple[bytes, object]]:
    x = wave_sequence(40)
    topo = Topology(x.shape[1], CellKind.TRIANGLE, grid_faces())
    out = {}
    buf = io.BytesIO()
    compress(x, None, buf, CodecParams(max_error=1e-3, chunk_frames=16), topology=topo)
    out["no-model"] = (buf.getvalue(), None)
    buf = io.BytesIO()
    compress(x[:20], None, buf, CodecParams(max_error=0.0, chunk_frames=8), topology=topo)
    out["lossless"] = (buf.getvalue(), None)
    pca = PCAModel.fit(x, 6)
    model = CallableModel(pca.encode, pca.decode, pca.latent_shape, pca.model_hash, topo.hash_bytes())
    buf = io.BytesIO()
    compress(x, model, buf, CodecParams(max_error=1e-3, step=1e-3, chunk_frames=16), topology=topo,
             embedded_model=b"opaque")
    out["pca"] = (buf.getvalue(), (pca.decode, topo, pca.latent_shape))
    return out


def mutate(data: bytes, kind: str, rng: random.Random) -> bytes:
    b = bytearray(data)
    if kind == "truncate":
        return bytes(b[: rng.randrange(len(b))])
    if kind == "flip":
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == "header":
        # the u32/u16/u8/f64 fields of the fixed header (offsets from docs/format.md §3.1)
        field = rng.choice([(10, "<H"), (12, "<I"), (80, "<I"), (84, "<I"), (88, "<I"), (92, "<I"),
                            (96, "<I"), (100, "<I"), (104, "<B"), (105, "<B"), (108, "<d")])
        off, f = field
        value = rng.choice(EDGES) if f != "<d" else rng.choice((0.0, -1.0, 1e300, float("nan")))
        if f != "<d":
            value = value % (1 << (8 * struct.calcsize(f)))
        struct.pack_into(f, b, off, value)
        (hsize,) = struct.unpack_from("<I", data, 12)
        if hsize <= len(b):
            struct.pack_into("<I", b, hsize - 4, zlib.crc32(bytes(b[: hsize - 4])))
        return bytes(b)
    # chunk: flip inside one chunk payload, fix its CRC
    r = open_stream(data)
    e = r.chunk_index[rng.randrange(len(r.chunk_index))]
    start, end = e.offset + 20, e.offset + e.size
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(start, end)
        b[i] ^= 1 << rng.randrange(8)
    crc = zlib.crc32(bytes(b[start:end]), zlib.crc32(bytes(b[e.offset + 4 : e.offset + 16])))
    struct.pack_into("<I", b, e.offset + 16, crc)
    return bytes(b)


def run_one(data: bytes, ctx) -> str:
    r = open_stream(data)
    decode, topo, shape = ctx if ctx is not None else (None, None, None)
    r.check(latent_shape=shape)  # as vcm.pipeline does before decoding with a model
    out = r.read(decode, topology=topo)
    if out.shape[1:] != (r.header.n_vertices, 3) or not np.isfinite(out).all():
        raise AssertionError("decoded garbage shape or non-finite values")
    return "accepted"


def kernel_seeds() -> list[tuple]:
    """(tables, coded bytes, n, fine, w0, w1, split) of real kernel blocks: four small meshes,
    and a larger sheet whose version-4 blocks decode on three threads; both layouts."""
    from vcm.codec import kernels, spatial
    from vcm.codec.quantize import predict

    x = wave_sequence(12)
    nx, ny = 24, 16
    tri = grid_faces()
    idx = np.arange(nx * ny).reshape(nx, ny)
    tets = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    meshes = [(Topology(nx * ny, CellKind.TRIANGLE, tri), x), (Topology(nx * ny, CellKind.TETRA, tets), x),
              (Topology(nx * ny, CellKind.TRIANGLE, tri[: len(tri) // 3]), x),  # isolated vertices
              (Topology(nx * ny, CellKind.EDGE, np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1)), x),
              # 1,536 vertices x 12 frames: above the kernel's threading threshold
              (Topology(48 * 32, CellKind.TRIANGLE, grid_faces(48, 32)), wave_sequence(12, 48, 32))]
    out = []
    for topo, xs in meshes:
        t = spatial.traversal_for(topo).tables
        q = np.rint(xs / 1e-3).astype(np.int64)
        big = np.asarray(xs, np.float32).view(np.int32).astype(np.int64)  # lossless-sized values
        for split in (False, True):
            for y, w in ((predict(q, 2), (1, 2)), (predict(big, 1), (3, 0))):
                out.append((t, kernels.encode_grid(y, t, *w, split=split), len(y), 0, *w, split))
            blob, _ = kernels.encode_loop(xs.astype(np.float64) / (1e-3 / 16), t, 16, 2, 1, split=split)
            out.append((t, blob, len(xs), 16, 2, 1, split))
    return out


def _fuzz_unpredict(ck, y: np.ndarray, n: int, rng: random.Random) -> bool:
    """``unpredict_f32`` on a decoded block: a random temporal mode, step and reconstruction, a
    frame count that may not divide the buffer (refused); True when its output is finite."""
    m = n if rng.random() < 0.9 else rng.randint(0, n + 2)
    rec = np.float32(rng.uniform(-1e3, 1e3)) * np.ones(len(y), np.float32) if rng.random() < 0.5 else None
    out = np.empty(len(y), np.float32)
    try:
        s, limit = rng.choice((1e-6, 1e-3, 1.0)), rng.choice((0, 1 << 46))
        r = ck.unpredict_f32(y, m, rng.randrange(4), s, rec, limit, out)
    except ValueError:
        return True
    return r == -1 or bool(np.isfinite(out).all())


def fuzz_kernel(n_inputs: int, rng: random.Random) -> int:
    """``--kernel``: mutated blocks straight into the compiled decoder; returns the exit code."""
    import faulthandler

    from vcm.codec.kernels import _ckernel

    base = kernel_seeds()
    stats = {"accepted": 0, "refused": 0, "failed": 0}
    t0 = time.monotonic()
    edges = (0, 1, 3, 4, 7, 8, 0x7FFFFFFF, 0xFFFFFFF8, 0xFFFFFFFF)
    for _ in range(n_inputs):
        tables, blob, n, fine, w0, w1, split = rng.choice(base)
        b = bytearray(blob)
        how = rng.randrange(8)
        if how == 0:
            b = b[: rng.randrange(len(b) + 1)]
        elif how == 1:
            b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
        elif how == 2:
            b = bytearray(rng.randbytes(rng.randrange(2 * len(b) + 8)))
        elif how == 3:
            w0, w1 = rng.randrange(4), rng.randrange(4)
            fine = rng.choice((0, 1, 16, 256))
        elif how == 4:
            n = rng.randint(1, n + 3)
        elif how == 5 and len(b) >= 8:  # version 4's substream lengths: edges, off by a few, swapped
            at = rng.choice((0, 4))
            old = struct.unpack_from("<I", b, at)[0]
            struct.pack_into("<I", b, at, rng.choice(edges + (old + 1, max(old - 1, 0), len(b))) & 0xFFFFFFFF)
        elif how == 6:
            split = not split  # a block read with the other version's layout
        for _ in range(rng.randint(0, 8) if how not in (2, 5, 6) else 0):
            if b:
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
        f32 = fine >= 1 and rng.random() < 0.4  # closed loop with the float32 output (the unit argument)
        out = np.empty(n * len(tables.order) * 3, np.float32 if f32 else np.int64)
        faulthandler.dump_traceback_later(20, exit=True)  # a hang inside C ends the run
        # a third of the three-thread calls hand their chunk over to the axis threads at a
        # random frame (chunk_run's state carried into axis_run: the path a chunk takes when it
        # is the last call running)
        handoff = split and rng.random() < 0.3
        try:
            threads = rng.choice((1, 3))
            if handoff and hasattr(_ckernel, "handoff_at"):
                _ckernel.handoff_at(rng.randint(1, n + 1))
            if f32:
                unit = rng.choice((1e-3 / 16, 0.5))
                rec = None  # half with a base reconstruction (reference and model chunks)
                if rng.random() < 0.5:
                    rec = np.full(len(out), rng.uniform(-1e3, 1e3), np.float32)
                    if rng.random() < 0.05:
                        rec = rec[: rng.randrange(len(rec) + 1)]  # a wrong size: refused
                tab = tables.astuple()
                _ckernel.code_chunk(False, bytes(b), n, tab, fine, w0, w1, out, split, threads, False, unit,
                                    rec)
                ok = bool(np.isfinite(out).all())
            else:
                _ckernel.code_chunk(False, bytes(b), n, tables.astuple(), fine, w0, w1, out, split, threads)
                ok = np.abs(out).max(initial=0) <= 1 << 50
                if ok and hasattr(_ckernel, "unpredict_f32"):  # the decoder's pass after the kernel
                    ok = _fuzz_unpredict(_ckernel, out, n, rng)
            stats["accepted" if ok else "failed"] += 1
        except ValueError:
            stats["refused"] += 1
        finally:
            faulthandler.cancel_dump_traceback_later()
            if handoff and hasattr(_ckernel, "handoff_at"):
                _ckernel.handoff_at(0)
    dt = time.monotonic() - t0
    handed = _ckernel.handoffs() if hasattr(_ckernel, "handoffs") else 0
    print(f"fuzz_streams --kernel {n_inputs} inputs in {dt:.0f} s on {platform.node()}: "
          f"accepted {stats['accepted']}, refused {stats['refused']}, failed {stats['failed']}, "
          f"crashes 0, hangs 0 (the process survived); {handed} handed over to the axis threads")
    return 1 if stats["failed"] else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kernel", type=int, default=0, metavar="N", help="N inputs into the compiled decoder")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    if args.kernel:
        return fuzz_kernel(args.kernel, rng)
    base = seeds()
    stats = {k: {"tried": 0, "accepted": 0, "refused": 0, "failed": 0} for k in KINDS}
    peak_mb, failures = 0.0, []
    signal.signal(signal.SIGALRM, lambda *_: (_ for _ in ()).throw(Hang()))
    t_end = time.monotonic() + args.seconds
    while time.monotonic() < t_end:
        name = rng.choice(sorted(base))
        data, ctx = base[name]
        kind = rng.choice(KINDS)
        bad = mutate(data, kind, rng)
        stats[kind]["tried"] += 1
        tracemalloc.start()
        signal.alarm(10)
        try:
            stats[kind][run_one(bad, ctx)] += 1
        except VcmError:
            stats[kind]["refused"] += 1
        except Exception as exc:  # noqa: BLE001 - every other outcome is a finding
            stats[kind]["failed"] += 1
            failures.append(f"{name}/{kind}: {type(exc).__name__}: {exc}")
        finally:
            signal.alarm(0)
            peak = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
        peak_mb = max(peak_mb, peak)
        if peak > MEMORY_CAP_MB:
            stats[kind]["failed"] += 1
            failures.append(f"{name}/{kind}: memory peak {peak:.0f} MiB")
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"fuzz_streams {when} on {platform.node()} ({platform.machine()}), seed {args.seed}, "
          f"{args.seconds:.0f} s")
    print("| kind | tried | accepted | refused | failed |\n|---|---|---|---|---|")
    for k, s in stats.items():
        print(f"| {k} | {s['tried']} | {s['accepted']} | {s['refused']} | {s['failed']} |")
    print(f"largest memory peak: {peak_mb:.1f} MiB (cap {MEMORY_CAP_MB})")
    for f in failures[:20]:
        print("FAIL", f)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
