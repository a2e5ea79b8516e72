"""Fuzz the ``.vcmm`` model-bundle reader with mutated small bundles.

The seed is a small valid bundle (a tiny autoencoder trained here for two epochs on a 10x9 grid,
``--model FILE``, or ``--model tests/data/v2-strip-prigid.vcmm`` for the piecewise-rigid kind,
container version 2, whose mutants keep that version; ``--packed`` turns the seed into the
packed layout of docs/format-bundle.md §5 first: an autoencoder's compact form, a piecewise-rigid
model refitted to its own decoded frames). Each input is the seed:

- ``truncate``: cut at a random offset;
- ``flip``: 1-8 random bits flipped anywhere (mostly stopped by the CRC32 / SHA-256 checks);
- ``table``: a section-table offset/length or the section count set to an edge value, with the
  header CRC recomputed, so the checks behind the CRC are reached;
- ``meta``: the JSON metadata with a number replaced by an edge value (``-1``, ``1e400``,
  ``5e8`` ...), bits flipped or a key dropped, the container rebuilt with valid checksums;
- ``section``: bits flipped, a byte range cut or a 4/8-byte field set to an edge value inside
  one other section (``decoder``, ``encoder``, ``cells``, ``template``, ``hierarchy`` ...),
  the container rebuilt with valid checksums, so the ONNX wire-format checks and the
  array/NPZ readers see hostile bytes.

Every input goes through :func:`vcm.models.loader.load_model` and, when accepted, ``info()`` and
(autoencoders) ``hierarchy_arrays()``; with ``--decode`` also a decode of two frames (creating onnxruntime
sessions from the graphs the checks let through). The outcome must be success or a
:class:`vcm.errors.VcmError`. Anything else is a failure: another exception type, a call past
the time limit (SIGALRM), a warning, or a tracemalloc peak over the memory cap (onnxruntime's own
allocations are not traced; decoding is bounded by the checked vertex and latent counts).

Run: ``python benchmarks/fuzz_models.py --seconds 180 [--decode]``; prints inputs tried,
accepted, refused and failed per kind and the largest memory peak.
tests/test_security_models.py runs a short pass of the same loop.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import random
import signal
import struct
import sys
import tempfile
import time
import traceback
import tracemalloc
import warnings
import zlib
from pathlib import Path

import numpy as np

from vcm.errors import VcmError
from vcm.models.bundle import ModelBundle, pack_sections, unpack_sections
from vcm.models.loader import load_model

KINDS = ("truncate", "flip", "table", "meta", "section")
_EDGES = (0, 1, -1, 2**31 - 1, 2**31, 2**32 - 1, 2**63 - 1, 2**64 - 1, 3, 5 * 10**8)
_JSON_EDGES = ("-1", "0", "1e400", "-1e400", "500000000", "1.5", "true", "null", '"x"',
               "[]", "{}", "2147483648", "18446744073709551616", "NaN", "Infinity")


sys.path.insert(0, str(Path(__file__).resolve().parent))  # run as a script or loaded by a test
from _fuzz import Hang, Tally  # noqa: E402


def make_seed(path: Path) -> bytes:
    """Train the tiny seed bundle (torch) and write it to ``path``; returns its bytes."""
    from vcm.formats.topology import CellKind, Topology
    from vcm.models.config import ModelConfig
    from vcm.models.training import train

    nx, ny = 10, 9
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), \
        idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    t = np.arange(12)[:, None]
    pos = np.stack([np.broadcast_to(u.ravel(), (12, nx * ny)),
                    np.broadcast_to(v.ravel(), (12, nx * ny)),
                    0.2 * np.sin(6 * u.ravel() + 0.5 * t)], -1).astype(np.float32)
    cfg = ModelConfig(channels=[8, 16], latent_channels=6, target_latent_vertices=4)
    bundle = train(pos, Topology(nx * ny, CellKind.TRIANGLE, tris), cfg, epochs=2,
                   progress=False, batch_size=8)
    bundle.save(path)
    return path.read_bytes()


def packed_seed(data: bytes) -> bytes:
    """The seed in the packed layout (flag ``FLAG_PACKED``): ``compact(8)`` of an autoencoder
    (needs onnx), or a piecewise-rigid model fitted again, with the same regions, to frames its
    model decodes (the fit writes the packed layout)."""
    from vcm.models.prigid_bundle import PiecewiseRigidBundle

    model = load_model(data)
    if isinstance(model, ModelBundle):
        return model.compact(8).to_bytes()
    if not isinstance(model, PiecewiseRigidBundle):
        raise SystemExit("--packed takes an autoencoder or a piecewise-rigid seed")
    rng = np.random.default_rng(0)
    z = rng.normal(scale=0.05, size=(8, 1, model.code_size)).astype(np.float32)
    frames = model.decode(z).astype(np.float64)
    return PiecewiseRigidBundle.fit(frames, model.topology, model.sources, model.decay, model.k,
                                    error=0.01, metadata={"training": {}}).to_bytes()


# --------------------------------------------------------------------------- mutations
def _flip_bits(data: bytes, rng: random.Random, most: int = 8) -> bytes:
    if not data:
        return data
    out = bytearray(data)
    for _ in range(rng.randint(1, most)):
        i = rng.randrange(len(out))
        out[i] ^= 1 << rng.randrange(8)
    return bytes(out)


def _edit_bytes(data: bytes, rng: random.Random) -> bytes:
    """Bits flipped, a range cut out, or a 4/8-byte field set to an edge value."""
    choice = rng.random()
    if choice < 0.4 or len(data) < 16:
        return _flip_bits(data, rng)
    if choice < 0.6:
        i = rng.randrange(len(data))
        return data[:i] + data[i + rng.randint(1, 64):]
    size = rng.choice((4, 8))
    i = rng.randrange(len(data) - size)
    value = rng.choice(_EDGES) % (1 << (8 * size))
    return data[:i] + value.to_bytes(size, "little") + data[i + size:]


def _table(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    n = struct.unpack_from("<I", out, 8)[0]
    if rng.random() < 0.2:
        struct.pack_into("<I", out, 8, rng.choice(_EDGES) % 2**32)
    else:
        entry = 16 + 72 * rng.randrange(max(n, 1))
        struct.pack_into("<Q", out, entry + rng.choice((24, 32)), rng.choice(_EDGES) % 2**64)
    n = struct.unpack_from("<I", out, 8)[0]
    table = bytes(out[16:16 + 72 * n])
    struct.pack_into("<I", out, 12, zlib.crc32(bytes(out[:12]) + table))
    return bytes(out)


def _meta(meta: bytes, rng: random.Random) -> bytes:
    text = meta.decode("utf-8", "replace")
    choice = rng.random()
    if choice < 0.5:
        # Replace one number (counts, scale, channels ...) by an edge value.
        spans, i = [], 0
        while i < len(text):
            if text[i] in "-0123456789" and (i == 0 or text[i - 1] in ":[, "):
                j = i + 1
                while j < len(text) and text[j] in "0123456789.eE+-":
                    j += 1
                spans.append((i, j))
                i = j
            else:
                i += 1
        if spans:
            a, b = rng.choice(spans)
            return (text[:a] + rng.choice(_JSON_EDGES) + text[b:]).encode()
    if choice < 0.75:
        try:
            obj = json.loads(text)
            part = obj[rng.choice(sorted(obj))]
            if isinstance(part, dict) and part:
                del part[rng.choice(sorted(part))]
            return json.dumps(obj).encode()
        except (ValueError, TypeError, KeyError):
            pass
    return _flip_bits(meta, rng, 3)


def mutate(kind: str, data: bytes, rng: random.Random) -> bytes:
    """One mutant of bundle ``data`` (see the module docstring for the kinds)."""
    if kind == "truncate":
        return data[:rng.randrange(len(data))]
    if kind == "flip":
        return _flip_bits(data, rng)
    if kind == "table":
        return _table(data, rng)
    version, flags, sections = unpack_sections(data, required=("meta",))
    if kind == "meta":
        sections["meta"] = _meta(sections["meta"], rng)
    else:
        name = rng.choice(sorted(n for n in sections if n != "meta"))
        sections[name] = _edit_bytes(sections[name], rng)
    return pack_sections(sections, flags, version=version)


# --------------------------------------------------------------------------- running
def load_input(data: bytes, decode: bool = False) -> None:
    """What a reader does with a bundle of any kind: parse, summarise, read the tables (and
    decode)."""
    b = load_model(data, "fuzz.vcmm")
    b.info()
    if isinstance(b, ModelBundle):
        b.hierarchy_arrays()
        b.threads = 1
    if decode:
        b.decode(np.zeros((2, *b.latent_shape), np.float32))


def _alarm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise Hang()


def fuzz(seed_bytes: bytes, kinds: tuple[str, ...] = KINDS, inputs: int | None = 50,
         seconds: float | None = None, seed: int = 0, time_limit: float = 5.0,
         memory_cap: int = 64 * 2**20, decode: bool = False) -> dict[str, Tally]:
    """Run mutants of ``seed_bytes`` round-robin over ``kinds`` until each kind has had
    ``inputs`` inputs or ``seconds`` have passed; returns a :class:`Tally` per kind."""
    rng = random.Random(seed)
    tallies = {k: Tally() for k in kinds}
    start = time.monotonic()
    old = signal.signal(signal.SIGALRM, _alarm)
    try:
        while True:
            if seconds is not None and time.monotonic() - start > seconds:
                break
            if inputs is not None and all(t.tried >= inputs for t in tallies.values()):
                break
            for kind in kinds:
                t = tallies[kind]
                if inputs is not None and t.tried >= inputs:
                    continue
                data = mutate(kind, seed_bytes, rng)
                t.tried += 1
                tracemalloc.start()
                signal.setitimer(signal.ITIMER_REAL, time_limit)
                began = time.perf_counter()
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    try:
                        load_input(data, decode)
                        t.ok += 1
                    except VcmError as exc:
                        t.refused += 1
                        if "\n" in str(exc):
                            t.failures.append(f"{kind}: multi-line message {str(exc)!r:.200}")
                    except Hang:
                        t.failures.append(f"{kind}: no answer within {time_limit} s")
                    except Exception:  # noqa: BLE001 - any other exception is the finding
                        t.failures.append(f"{kind}: {traceback.format_exc(limit=-3)}")
                    finally:
                        signal.setitimer(signal.ITIMER_REAL, 0)
                        elapsed = time.perf_counter() - began
                        peak = tracemalloc.get_traced_memory()[1]
                        tracemalloc.stop()
                if caught:
                    t.failures.append(f"{kind}: warning {caught[0].message!s:.200}")
                t.slowest = max(t.slowest, elapsed)
                t.peak = max(t.peak, peak)
                if peak > memory_cap:
                    t.failures.append(f"{kind}: traced peak {peak} bytes over {memory_cap}")
    finally:
        signal.signal(signal.SIGALRM, old)
    return tallies


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, help="seed bundle (default: train a tiny one)")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--inputs", type=int, default=None, help="stop after N inputs per kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--decode", action="store_true", help="also decode accepted bundles")
    ap.add_argument("--packed", action="store_true", help="fuzz the packed layout (§5) of the seed")
    args = ap.parse_args()
    if args.model:
        seed_bytes = args.model.read_bytes()
    else:
        with tempfile.TemporaryDirectory() as d:
            seed_bytes = make_seed(Path(d) / "seed.vcmm")
    if args.packed:
        seed_bytes = packed_seed(seed_bytes)
    began = time.monotonic()
    tallies = fuzz(seed_bytes, inputs=args.inputs, seconds=args.seconds, seed=args.seed,
                   decode=args.decode)
    took = time.monotonic() - began
    print(f"# fuzz_models {datetime.date.today()} on {platform.node()} "
          f"({platform.processor() or platform.machine()}, {os.cpu_count()} cores), seed "
          f"{args.seed}, {len(seed_bytes)}-byte seed bundle, packed={args.packed}, decode={args.decode}, "
          f"{took:.0f} s")
    print("| kind | tried | accepted | refused | failures | max peak MiB | slowest s |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for kind, t in tallies.items():
        print(f"| {kind} | {t.tried} | {t.ok} | {t.refused} | {len(t.failures)} | "
              f"{t.peak / 2**20:.1f} | {t.slowest:.2f} |")
    failures = [f for t in tallies.values() for f in t.failures]
    for f in failures[:20]:
        print(f, file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
