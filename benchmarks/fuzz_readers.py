"""Fuzz vcm's sequence readers with mutated small files.

Seeds are small valid files written here (by vcm's writers, plus hand-written ascii PLY and
a polygon OBJ): NPZ, OBJ, PLY (binary and ascii), OFF, PC2, MDD, a tar of OBJ frames and, with
usd-core installed, USD stages (``.usda`` text, ``.usdc`` crate).
Each input is a seed truncated at some offset, with bits flipped, a 4-byte field set to an
edge value (0, -1, 2^31 ...), a number token replaced (``nan``, ``-1``, ``4294967296`` ...),
a line dropped or doubled, or (NPZ, tar) a member's bytes mutated and the container rebuilt
with valid checksums, so the parsers behind the CRC are reached too. The ``*-later`` kinds
put the mutated file second in a frame set, through the later-frame fast paths.

Every input is read through :func:`vcm.formats.read_sequence`, as the CLI does, and all its
positions are loaded. The outcome must be finite float32 positions of shape
``[n_frames, n_vertices, 3]``, or a :class:`vcm.errors.VcmError`. Anything else is a
failure: another exception type, a warning (it would reach the terminal beside the one-line
error), a read past the time limit (SIGALRM), or a tracemalloc peak over the memory cap.

Run: ``python benchmarks/fuzz_readers.py --seconds 120`` (or ``--inputs N`` per format);
prints inputs tried, refused and failed per format and the largest memory peak.
tests/test_security_formats.py runs a short pass of the same loop.
"""

from __future__ import annotations

import argparse
import datetime
import io
import os
import platform
import random
import signal
import struct
import sys
import tarfile
import tempfile
import time
import traceback
import tracemalloc
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vcm.errors import VcmError
from vcm.formats import MeshSequence, Topology, read_sequence, write_sequence
from vcm.formats.topology import CellKind

try:  # USD stages need usd-core (optional)
    import pxr  # noqa: F401

    _USD: tuple[str, ...] = ("usda", "usdc")
except ImportError:
    _USD = ()

KINDS = ("npz", "obj", "obj-later", "ply", "ply-ascii", "ply-later", "off", "off-later",
         "pc2", "mdd", "tar") + _USD

_INT_EDGES = (0, 1, -1, 2**31 - 1, -2**31, 2**31, 2**32 - 1, 2**16, 3)
_TOKENS = (b"-1", b"0", b"nan", b"inf", b"1e999", b"-0", b"2147483648", b"4294967296",
           b"9999999999999999999", b"1.5", b"x", b"", b"3 3", b"-2147483649", b"255")


sys.path.insert(0, str(Path(__file__).resolve().parent))  # run as a script or loaded by a test
from _fuzz import Hang, Tally  # noqa: E402


# ------------------------------------------------------------------------------- seeds
def _mesh() -> MeshSequence:
    """A 4 x 4 vertex grid of 9 quads, 3 frames, with colours."""
    g = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1).reshape(-1, 2)
    base = np.concatenate([g, np.zeros((16, 1))], 1).astype(np.float32)
    pos = np.stack([base + np.float32(0.1 * t) for t in range(3)])
    quads = [[i * 4 + j, i * 4 + j + 1, (i + 1) * 4 + j + 1, (i + 1) * 4 + j]
             for i in range(3) for j in range(3)]
    rgb = np.broadcast_to(np.linspace(0, 1, 48, dtype=np.float32).reshape(1, 16, 3), (3, 16, 3))
    return MeshSequence.from_arrays(pos, Topology(16, CellKind.QUAD, np.array(quads)),
                                    frame_rate=24.0, attributes={"rgb": rgb})


_PLY_ASCII = b"""ply
format ascii 1.0
element vertex 5
property float x
property float y
property float z
property uchar red
property uchar green
property uchar blue
element face 3
property list uchar int vertex_indices
end_header
0 0 0 255 0 0
1 0 0 0 255 0
1 1 0 0 0 255
0 1 0 9 9 9
0.5 0.5 1 1 2 3
3 0 1 4
4 0 1 2 3
3 2 3 4
"""

_OBJ_POLY = b"""# polygon mix
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0.5 0.5 1
vt 0 0
f 1/1 2/1 5/1
f 1 2 3 4
f -3 -2 -1
l 1 2
"""


def _one_frame(seq: MeshSequence, t: int) -> MeshSequence:
    return MeshSequence.from_arrays(seq.read(t, t + 1), seq.topology)


def make_seeds(root: Path) -> dict[str, list[Path]]:
    """Valid seed files per kind, written under ``root`` (the extra files a kind reads
    alongside, a first frame or a topology file, are written there too)."""
    seq = _mesh()
    out: dict[str, list[Path]] = {k: [] for k in KINDS}
    (root / "seed").mkdir(parents=True, exist_ok=True)
    s = root / "seed"
    out["npz"] = [write_sequence(seq, s / "a.npz")[0]]
    np.savez_compressed(s / "c.npz", positions=seq.positions, faces=seq.topology.cells)
    out["npz"].append(s / "c.npz")
    for ext in ("obj", "ply", "off"):
        f0 = write_sequence(_one_frame(seq, 0), s / f"1.{ext}")[0]
        f1 = write_sequence(_one_frame(seq, 1), s / f"2.{ext}")[0]
        out[ext] = [f0]
        out[f"{ext}-later"] = [f1]
    (s / "p.obj").write_bytes(_OBJ_POLY)
    out["obj"].append(s / "p.obj")
    (s / "a.ply").write_bytes(_PLY_ASCII)
    out["ply-ascii"] = [s / "a.ply"]
    out["pc2"] = [write_sequence(seq, s / "a.pc2")[0]]
    out["mdd"] = [write_sequence(seq, s / "a.mdd")[0]]
    out["tar"] = [write_sequence(seq, s / "a.tar")[0]]
    for ext in _USD:  # a text layer and a crate (binary) one, the time samples animated
        out[ext] = [write_sequence(seq, s / f"a.{ext}")[0]]
    return out


# --------------------------------------------------------------------------- mutations
def _flip(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def _field(data: bytes, rng: random.Random) -> bytes:
    if len(data) < 4:
        return data
    i = rng.randrange(len(data) - 3)
    v = rng.choice(_INT_EDGES)
    word = struct.pack(rng.choice("<>") + ("I" if v >= 2**31 else "i"), v)
    return data[:i] + word + data[i + 4:]


def _token(data: bytes, rng: random.Random) -> bytes:
    parts = data.split(b" ")
    i = rng.randrange(len(parts))
    tail = parts[i][-1:] if parts[i][-1:] == b"\n" else b""
    parts[i] = rng.choice(_TOKENS) + tail
    return b" ".join(parts)


def _lines(data: bytes, rng: random.Random) -> bytes:
    lines = data.split(b"\n")
    i = rng.randrange(len(lines))
    if rng.random() < 0.5:
        del lines[i]
    else:
        lines.insert(i, lines[rng.randrange(len(lines))])
    return b"\n".join(lines)


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One random mutation of ``data`` (see the module docstring)."""
    how = rng.random()
    if how < 0.3:
        return data[:rng.randrange(len(data))]
    if how < 0.55:
        return _flip(data, rng)
    if how < 0.7:
        return _field(data, rng)
    if how < 0.9:
        return _token(data, rng)
    return _lines(data, rng)


def _mutate_npz_member(data: bytes, rng: random.Random) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(data))
    names = src.namelist()
    victim = rng.choice(names)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as dst:
        for info in src.infolist():
            body = src.read(info)
            dst.writestr(info, mutate(body, rng) if info.filename == victim else body)
    return buf.getvalue()


def _mutate_tar_member(data: bytes, rng: random.Random) -> bytes:
    src = tarfile.open(fileobj=io.BytesIO(data))
    members = [m for m in src.getmembers() if m.isfile()]
    victim = rng.choice(members).name
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as dst:
        for m in src.getmembers():
            body = src.extractfile(m).read() if m.isfile() else b""
            if m.name == victim:
                body = mutate(body, rng)
                m.size = len(body)
            dst.addfile(m, io.BytesIO(body) if m.isfile() else None)
    return buf.getvalue()


def mutate_kind(kind: str, data: bytes, rng: random.Random) -> bytes:
    """A mutation of a seed of ``kind``: for NPZ and tar half are of one member's bytes
    inside a rebuilt container (valid CRC-32 / header checksums)."""
    if kind == "npz" and rng.random() < 0.5:
        return _mutate_npz_member(data, rng)
    if kind == "tar" and rng.random() < 0.5:
        return _mutate_tar_member(data, rng)
    return mutate(data, rng)


# ---------------------------------------------------------------------------- reading
def read_input(kind: str, path: Path, seed_dir: Path) -> tuple[int, int]:
    """Read ``path`` as the CLI would and check the result; returns (frames, vertices)."""
    if kind.endswith("-later"):
        ext = kind.split("-")[0]
        seq = read_sequence([seed_dir / f"1.{ext}", path])
    elif kind in ("pc2", "mdd"):
        seq = read_sequence(path, topology=seed_dir / "1.obj")
    else:
        seq = read_sequence(path)
    pos = seq.positions
    want = (seq.n_frames, seq.n_vertices, 3)
    if pos.dtype != np.float32 or pos.shape != want or not np.isfinite(pos).all():
        raise AssertionError(f"bad positions: {pos.dtype} {pos.shape}, want {want}")
    return want[0], want[1]


def _alarm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise Hang()


def fuzz(kinds: tuple[str, ...] = KINDS, inputs: int | None = 50, seconds: float | None = None,
         seed: int = 0, time_limit: float = 5.0, memory_cap: int = 64 * 2**20,
         workdir: Path | None = None,
         on_input: Callable[[str, int], None] | None = None) -> dict[str, Tally]:
    """Run the fuzz loop: ``inputs`` per kind, or round-robin over the kinds for
    ``seconds``. Returns a :class:`Tally` per kind; failures are one line each."""
    rng = random.Random(seed)
    tallies = {k: Tally() for k in kinds}
    with tempfile.TemporaryDirectory(prefix="vcm-fuzz-", dir=workdir) as tmp:
        root = Path(tmp)
        seeds = make_seeds(root)
        seed_dir = root / "seed"
        blobs = {k: [p.read_bytes() for p in seeds[k]] for k in kinds}
        old = signal.signal(signal.SIGALRM, _alarm)
        tracemalloc.start()
        start = time.monotonic()
        try:
            i = 0
            while True:
                if seconds is not None and time.monotonic() - start > seconds:
                    break
                if seconds is None and i >= inputs * len(kinds):
                    break
                kind = kinds[i % len(kinds)]
                i += 1
                k = seeds[kind][rng.randrange(len(blobs[kind]))]
                data = mutate_kind(kind, blobs[kind][seeds[kind].index(k)], rng)
                (root / "in").mkdir(exist_ok=True)
                path = root / "in" / (("2" if kind.endswith("-later") else "x")
                                      + "".join(k.suffixes))
                path.write_bytes(data)
                t = tallies[kind]
                t.tried += 1
                tracemalloc.reset_peak()
                signal.setitimer(signal.ITIMER_REAL, time_limit)
                try:
                    with warnings.catch_warnings(record=True) as said:
                        warnings.simplefilter("always")
                        try:
                            read_input(kind, path, seed_dir)
                            t.ok += 1
                        except VcmError:
                            t.refused += 1
                    # A warning reaches the user's terminal next to the one-line error.
                    for w in said:
                        if not issubclass(w.category, DeprecationWarning):
                            t.failures.append(f"{kind}: {w.category.__name__}: {w.message} "
                                              f"({os.path.basename(w.filename)}:{w.lineno})")
                except Hang:
                    t.failures.append(f"{kind}: no answer within {time_limit} s")
                except Exception as err:  # noqa: BLE001 - any other type is the finding
                    where = traceback.extract_tb(err.__traceback__)[-1]
                    t.failures.append(f"{kind}: {type(err).__name__}: {str(err)[:120]} "
                                      f"({os.path.basename(where.filename)}:{where.lineno})")
                finally:
                    signal.setitimer(signal.ITIMER_REAL, 0)
                peak = tracemalloc.get_traced_memory()[1]
                t.peak = max(t.peak, peak)
                if peak > memory_cap:
                    t.failures.append(f"{kind}: {peak} bytes allocated (cap {memory_cap})")
                if on_input is not None:
                    on_input(kind, i)
        finally:
            tracemalloc.stop()
            signal.signal(signal.SIGALRM, old)
    return tallies


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=None, help="run for this long")
    ap.add_argument("--inputs", type=int, default=200, help="inputs per kind (no --seconds)")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=5.0, help="seconds per read")
    args = ap.parse_args()
    kinds = tuple(args.kinds.split(","))
    t0 = time.monotonic()
    tallies = fuzz(kinds, inputs=args.inputs, seconds=args.seconds, seed=args.seed,
                   time_limit=args.time_limit)
    wall = time.monotonic() - t0
    print(f"# vcm reader fuzz, {datetime.date.today()}, {platform.machine()} "
          f"{os.cpu_count()} CPUs, python {platform.python_version()}, seed {args.seed}, "
          f"{wall:.0f} s")
    print(f"{'kind':<10} {'tried':>7} {'read':>6} {'refused':>8} {'failed':>7} {'peak MiB':>9}")
    for k, t in tallies.items():
        print(f"{k:<10} {t.tried:>7} {t.ok:>6} {t.refused:>8} {len(t.failures):>7} "
              f"{t.peak / 2**20:>9.2f}")
    total = sum(t.tried for t in tallies.values())
    failures = [f for t in tallies.values() for f in t.failures]
    print(f"total: {total} inputs, {len(failures)} failures")
    for f in dict.fromkeys(failures):
        print("  " + f)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
