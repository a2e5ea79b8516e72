"""Fuzz the ``.vcm`` stream reader with mutated small version-2 streams.

Seeds: a model-free stream (topology section, spatial and closed-loop chunks) and one made
with a PCA model (latent chunks). Each input is a seed with one mutation:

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
from test_codec_common import grid_faces, wave_sequence  # noqa: E402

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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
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
