"""Topology-section size and speed per shared mesh, and a fuzz of the section reader.

Table (``python benchmarks/bench_connectivity.py``): bits per cell of every topology-section
coding (vcm.codec.topology_section: ``reference``, ``xz``, ``v2``, ``adaptive``; ``chosen`` is what streams
carry), zstd -19 of the raw int32 cells (the zstd command line tool, when installed) and, as
context only, DracoPy's whole-mesh size of frame 0 at quantisation 11 (positions included;
Draco reorders vertices). "horse-gallop subdivided" is frame 0 of horse-gallop through
trimesh's midpoint subdivision (67k triangles, cells in subdivision order), a stand-in for the
large meshes of issue 19. ``--large N`` adds a mesh of N copies of elephant-poses (2.03M
triangles at N = 24) for the encode / decode times. ``--orders``: how the meshes list their
cells (facets shared with earlier cells, reuse distances, vertex numbering). ``--profile NPZ``:
time, tracemalloc peak and VmHWM rise of each coding's encoder and decoder on one large mesh
(e.g. the 677k-vertex elephant of benchmarks/make_large_mesh.py). ``--cpu``: bits per cell of
methods 3 and 4 and of what streams carry, and the least CPU time of ``--runs`` warm
``encode_topology`` / ``decode_topology`` calls; it uses only public functions, so
``PYTHONPATH=OLD_TREE python benchmarks/bench_connectivity.py --cpu`` times an older vcm the same
way (``adaptive`` is what the writer uses: method 5 now, 4 in 0.5.0, 3 in 0.4.0; ``adaptive3``,
``adaptive4`` methods 3 and 4). ``--pair SO``: the compiled coder alone, an older build of
``_cconnect`` (the shared object at SO, e.g. a commit's _cconnect.c built in /tmp) against this
one, alternated in one process: bits per cell of methods 4 and 5 and the least CPU time of
``--runs`` rounds of old method-4, now method-4 and now method-5 encode and decode calls (with
``--profile NPZ``: on that mesh only).

Fuzz (``--fuzz N``): N inputs made from real sections (random truncations, bit flips, byte
overwrites, count fields set to edge values, random bytes behind a valid head) and well-formed
bodies of random symbols (``symbols``: they pass the entropy decoder and reach the checks on
targets, chains, references and the hash). Every input
must decode to the original mesh (the hash check makes that the only possible success) or
raise StreamError; anything else, or an input over the time limit, is a failure.
tests/test_connectivity.py runs a short fuzz through :func:`fuzz`.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import random
import shutil
import signal
import struct
import subprocess
import sys
import tarfile
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vcm.codec import connectivity as cc
from vcm.codec import connectivity_blocks as cb
from vcm.codec import entropy
from vcm.codec import topology_section as ts
from vcm.codec.topology_section import decode_topology, encode_topology, encode_topology_methods
from vcm.errors import StreamError
from vcm.formats.sequence_io import load_topology, read_mesh
from vcm.formats.topology import CellKind, Topology

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
TRIANGLE_SETS = ("dance", "samba", "horse-gallop", "elastic-cow", "elephant-poses", "face-poses",
                 "chicken-crossing", "cat-poses", "lion-poses")


def load_meshes(with_positions: bool = True) -> dict[str, tuple[Topology, np.ndarray | None]]:
    """``name -> (topology, frame-0 positions or None)`` for every shared mesh found."""
    out: dict[str, tuple[Topology, np.ndarray | None]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in TRIANGLE_SETS:
            tar_path = DATA / name / "frames.tar.xz"
            if not tar_path.is_file():
                continue
            with tarfile.open(tar_path, "r:xz") as tar:
                member = next(m for m in tar if m.isfile() and m.name.endswith(".obj"))
                obj = Path(tmp) / f"{name}.obj"
                obj.write_bytes(tar.extractfile(member).read())
            seq = read_mesh(obj)
            out[name] = (seq.topology, np.asarray(seq.read(0, 1))[0] if with_positions else None)
    if "horse-gallop" in out:  # a large OBJ-like mesh, as in issue 19 (its cells in subdivision order)
        from trimesh.remesh import subdivide

        topo, pos = out["horse-gallop"]
        v, f = subdivide(pos if pos is not None else np.zeros((topo.n_vertices, 3)), topo.cells)
        out["horse-gallop subdivided"] = (Topology(len(v), CellKind.TRIANGLE, f),
                                          v.astype(np.float32) if with_positions else None)
    cat = sorted((DATA / "lowpoly-cat-run" / "frames").glob("*.obj"))
    if cat:
        seq = read_mesh(cat[0])
        out["lowpoly-cat-run"] = (seq.topology, np.asarray(seq.read(0, 1))[0] if with_positions else None)
    for name, file, key, kind in (("warp-cloth-bunny", "cloth_euler_300.npz", "faces", CellKind.TRIANGLE),
                                  ("warp-softbody-twist", "softgrid_150.npz", "tets", CellKind.TETRA)):
        path = DATA / name / file
        if path.is_file():
            with np.load(path) as d:
                pos = d["positions"][0].astype(np.float32)
                out[name] = (Topology(pos.shape[0], kind, d[key]), pos)
    for msh in sorted((DATA / "ipc-tetmeshes").glob("*.msh")):
        out["ipc-" + msh.stem] = (load_topology(msh), None)
    return out


def zstd19(cells: np.ndarray) -> int | None:
    """Bytes of ``zstd -19`` of the raw little-endian int32 cells (None: no zstd tool)."""
    if shutil.which("zstd") is None:
        return None
    raw = np.ascontiguousarray(cells, "<i4").tobytes()
    return len(subprocess.run(["zstd", "-19", "-q", "-c"], input=raw, capture_output=True, check=True).stdout)


def draco11(topology: Topology, positions: np.ndarray | None) -> int | None:
    """DracoPy's size of the whole frame (positions at 11 bits and faces), triangle surfaces."""
    if positions is None or topology.kind not in (CellKind.TRIANGLE, CellKind.QUAD, CellKind.POLYGON):
        return None
    import DracoPy

    return len(DracoPy.encode(positions, topology.triangles(), quantization_bits=11, compression_level=7))


def table(large: int) -> None:
    print(f"# topology section, bits per cell; {datetime.date.today()} on {platform.node()}, "
          f"load {os.getloadavg()[0]:.1f}")
    print("| mesh | kind | cells | v2 | reference | xz | adaptive | chosen | zstd-19 raw | chosen / zstd | "
          "Draco-11 frame (total) | encode s | decode s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    meshes = load_meshes()
    if large:
        topo = meshes["elephant-poses"][0]
        nv = topo.n_vertices
        cells = np.concatenate([topo.cells.astype(np.int64) + i * nv for i in range(large)])
        meshes[f"elephant x{large}"] = (Topology(nv * large, CellKind.TRIANGLE, cells), None)
    for name, (topo, pos) in meshes.items():
        methods = encode_topology_methods(topo, every=not name.startswith("elephant x"))
        t0 = time.perf_counter()
        chosen = encode_topology(topo)  # what streams carry: the codings that can win, timed
        t1 = time.perf_counter()
        t2 = time.perf_counter()
        back = decode_topology(chosen, topo.n_vertices, topo.hash_bytes(), name)
        t3 = time.perf_counter()
        assert np.array_equal(back.cells, topo.cells), name
        z = zstd19(topo.cells)
        dr = draco11(topo, pos)

        def bpc(n: int | None, cells: int = topo.n_cells) -> str:
            return "-" if n is None else f"{8 * n / cells:.2f}"

        sizes = {k: (len(methods[k]) if k in methods else None) for k in ("v2", "reference", "xz", "adaptive")}
        ratio = "-" if z is None else f"{len(chosen) / z:.2f}"
        draco = "-" if dr is None else f"{bpc(dr)} ({dr} B)"
        print(f"| {name} | {topo.kind.value} | {topo.n_cells} | {bpc(sizes['v2'])} | {bpc(sizes['reference'])} "
              f"| {bpc(sizes['xz'])} | {bpc(sizes['adaptive'])} | {bpc(len(chosen))} | {bpc(z)} | {ratio} "
              f"| {draco} "
              f"| {t1 - t0:.2f} | {t3 - t2:.3f} |", flush=True)


def _cpu_min(fn, runs: int) -> float:
    """Least CPU seconds (``time.process_time``) of ``runs`` warm calls (one call first, untimed)."""
    fn()
    best = float("inf")
    for _ in range(runs):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def cpu_table(runs: int) -> None:
    """Bits per cell of what a stream carries, of each adaptive method, zstd-19 of the raw cells,
    and the least CPU time of warm ``encode_topology`` / ``decode_topology`` calls (hash included).
    Uses only the public functions, so it also times an older vcm (``PYTHONPATH=OLD_TREE``)."""
    import vcm

    print(f"# topology section, {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, "
          f"{platform.node()}, load {os.getloadavg()[0]:.1f}, vcm from {Path(vcm.__file__).parent}, "
          f"compiled={ts.compiled()}, least CPU of {runs} warm calls")
    print("| mesh | kind | cells | method 3 | method 4 | method 5 | chosen (method) | zstd-19 raw "
          "| chosen / zstd | encode ms | decode ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, (topo, _) in load_meshes(with_positions=False).items():
        methods = encode_topology_methods(topo, every=True)
        chosen = encode_topology(topo)
        h = topo.hash_bytes()
        enc = _cpu_min(lambda t=topo: encode_topology(t), runs)
        dec = _cpu_min(lambda c=chosen, t=topo, h=h: decode_topology(c, t.n_vertices, h, "bench"), runs)
        adaptive = {p[1]: p for k, p in methods.items() if k.startswith("adaptive")}  # by method byte
        m3, m4, m5 = adaptive.get(3), adaptive.get(4), adaptive.get(5)
        z = zstd19(topo.cells)

        def bpc(n_bytes: int | None, cells: int = topo.n_cells) -> str:
            return "-" if n_bytes is None else f"{8 * n_bytes / cells:.2f}"

        used = chosen[1] if chosen[0] & ts.NEW_LAYOUT else 0
        ratio = "-" if z is None else f"{len(chosen) / z:.2f}"
        print(f"| {name} | {topo.kind.value} | {topo.n_cells} | {bpc(m3 and len(m3))} | {bpc(m4 and len(m4))} "
              f"| {bpc(m5 and len(m5))} | {bpc(len(chosen))} ({used}) | {bpc(z)} | {ratio} | {1e3 * enc:.2f} "
              f"| {1e3 * dec:.2f} |",
              flush=True)


def _pair_calls(old, new, topo: Topology):
    """Old method-4, now method-4 and now method-5 encode and decode calls of one mesh."""
    flat = np.ascontiguousarray(topo.cells.reshape(-1), np.int32)
    starts = ts._starts(topo)
    k = topo.cells.shape[1] if starts is None else 0
    tetra = topo.kind is CellKind.TETRA
    args = (flat, topo.n_vertices, k, starts, tetra)
    b4, b5 = new.encode(*args, 4), new.encode(*args, 5)
    out = np.empty_like(flat)
    dec = (out, topo.n_vertices, k, starts, tetra)
    calls = {"enc": [lambda: old.encode(*args, 4), lambda: new.encode(*args, 4), lambda: new.encode(*args, 5)],
             "dec": [lambda: old.decode(b4, *dec, 4), lambda: new.decode(b4, *dec, 4),
                     lambda: new.decode(b5, *dec, 5)]}
    return calls, flat, out, b4, b5, old.encode(*args, 4) == b4


def pair_table(old_so: Path, runs: int, npz: Path | None = None) -> None:
    """The compiled coder alone: an older ``_cconnect`` build (``old_so``) against this one, in one
    process, each call alternated with the others, least CPU time of ``runs`` rounds (the shared
    meshes, or the faces of ``npz``)."""
    import importlib.util

    from vcm.codec.kernels import _cconnect as new

    spec = importlib.util.spec_from_file_location("old_build._cconnect", old_so)
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)
    print(f"# _cconnect {old_so} (old) against {new.__file__} (now), "
          f"{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, load {os.getloadavg()[0]:.1f}, "
          f"least CPU ms of {runs} alternated rounds")
    print("| mesh | cells | method 4 (same bytes) | method 5 | encode old m4 / now m4 / now m5 "
          "| decode old m4 / now m4 / now m5 |")
    print("|---|---|---|---|---|---|")
    if npz is None:
        meshes = load_meshes(with_positions=False)
    else:
        with np.load(npz) as d:
            faces = d["faces"]
        meshes = {npz.name: (Topology(int(faces.max()) + 1, CellKind.TRIANGLE, faces), None)}
    for name, (topo, _) in meshes.items():
        if not ts._adaptive_fits(topo, True):
            continue
        calls, flat, out, b4, b5, same = _pair_calls(old, new, topo)
        best = {key: [float("inf")] * 3 for key in calls}
        for fn in calls["enc"] + calls["dec"]:
            fn()  # warm
        for _ in range(runs):
            for key, fns in calls.items():
                for j, fn in enumerate(fns):
                    t0 = time.process_time()
                    fn()
                    best[key][j] = min(best[key][j], time.process_time() - t0)
        assert np.array_equal(out, flat)  # the last call decoded method 5

        def ms(xs: list[float]) -> str:
            return " / ".join(f"{1e3 * x:.2f}" for x in xs) + f" ({xs[2] / xs[0]:.2f}x)"

        print(f"| {name} | {topo.n_cells} | {8 * len(b4) / topo.n_cells:.2f} ({same}) "
              f"| {8 * len(b5) / topo.n_cells:.2f} | {ms(best['enc'])} | {ms(best['dec'])} |", flush=True)


def _vm_kib(field_name: str) -> int:
    """A VmRSS / VmHWM line of /proc/self/status, in KiB (0 where there is no /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def profile(path: Path, runs: int) -> None:
    """Time and peak memory of the section of one mesh (an .npz with ``faces`` or ``cells``, and
    ``positions`` for V): each coding's encoder and decoder, and ``encode_topology`` (what a
    stream carries). Peak = tracemalloc's peak (numpy buffers included) and the rise of VmHWM."""
    import gc
    import tracemalloc

    with np.load(path, mmap_mode="r") as d:
        faces = np.asarray(d["faces"] if "faces" in d.files else d["cells"], np.int32)
        nv = d["positions"].shape[1] if "positions" in d.files else int(faces.max()) + 1
    kind = CellKind.TRIANGLE if faces.shape[1] == 3 else CellKind.TETRA
    topo = Topology(nv, kind, faces)
    print(f"# {path.name}: {topo.n_cells} cells, {nv} vertices; {datetime.date.today()}, {platform.node()}, "
          f"load {os.getloadavg()[0]:.1f}, compiled={ts.compiled()}")
    print("| step | seconds (each run) | tracemalloc peak MiB | VmHWM rise MiB | bits per cell |")
    print("|---|---|---|---|---|")
    head = bytes([ts.NEW_LAYOUT | kind.code])
    counts = struct.pack("<III", nv, topo.n_cells, topo.cells.size)
    steps = {
        "encode_topology (default choice)": lambda: encode_topology(topo),
        "method 4 encode": lambda: head + bytes([4]) + counts + ts.encode_adaptive(topo, 4),
        "method 3 encode": lambda: head + bytes([3]) + counts + ts.encode_adaptive(topo, 3),
        "reference (method 1) encode": lambda: (head + bytes([ts.METHOD_REFERENCE]) + counts
                                                + cc.encode_connectivity(topo)),
    }
    payloads = {}
    for name, fn in steps.items():
        times, peak, rise = [], 0.0, 0.0
        for _ in range(runs):
            gc.collect()
            hwm0 = _vm_kib("VmHWM")
            tracemalloc.start()
            t0 = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t0)
            peak = max(peak, tracemalloc.get_traced_memory()[1] / 2**20)
            tracemalloc.stop()
            rise = max(rise, (_vm_kib("VmHWM") - hwm0) / 1024)
        payloads[name] = out
        print(f"| {name} | {' / '.join(f'{t:.2f}' for t in times)} | {peak:.0f} | {rise:.0f} "
              f"| {8 * len(out) / topo.n_cells:.2f} |", flush=True)
    for name in ("method 4 encode", "method 3 encode", "reference (method 1) encode"):
        payload = payloads[name]
        times, peak = [], 0.0
        for _ in range(runs):
            gc.collect()
            tracemalloc.start()
            t0 = time.perf_counter()
            back = decode_topology(payload, nv, topo.hash_bytes(), name)
            times.append(time.perf_counter() - t0)
            peak = max(peak, tracemalloc.get_traced_memory()[1] / 2**20)
            tracemalloc.stop()
            assert np.array_equal(back.cells, topo.cells)
            del back
        print(f"| {name.replace('encode', 'decode')} (hash included) | {' / '.join(f'{t:.2f}' for t in times)} "
              f"| {peak:.0f} | - | - |", flush=True)


def orders() -> None:
    """How the shared meshes list their cells (what the reference coding exploits)."""
    print(f"# cell orders; {datetime.date.today()}")
    print("| mesh | cells | shares a facet with an earlier cell | ... with the previous cell | "
          "median corners back to a vertex's previous use | new vertex = previous new + 1 |")
    print("|---|---|---|---|---|---|")
    for name, (topo, _) in load_meshes(with_positions=False).items():
        flat = topo.cells.reshape(-1).astype(np.int64)
        facets = cc.FACETS.get(topo.kind)
        if facets is not None:
            d = cc._facet_matches(flat.reshape(topo.n_cells, -1), facets)[0]
            shared, previous = f"{np.mean(d > 0):.2f}", f"{np.mean(d == 1):.2f}"
        else:
            shared = previous = "-"
        prev = cc._previous_occurrence(flat)
        back = np.flatnonzero(prev >= 0)
        first = flat[prev < 0]
        step = np.mean(first[1:] == first[:-1] + 1) if first.size > 1 else 0.0
        print(f"| {name} | {topo.n_cells} | {shared} | {previous} | {np.median(back - prev[back]):.0f} "
              f"| {step:.2f} |", flush=True)


# ------------------------------------------------------------------------------ fuzz
@dataclass
class Tally:
    """Outcomes of one kind of mutation."""

    tried: int = 0
    decoded: int = 0
    refused: int = 0
    failures: list[str] = field(default_factory=list)
    slowest: float = 0.0


class Hang(Exception):
    """Raised by the alarm when one input runs past its time limit."""


EDGES = (0, 1, 2, 3, 255, 2**16, 2**24, 2**27, 2**27 + 1, 2**31 - 1, 2**32 - 1)


def fuzz_seeds() -> list[Topology]:
    """Small meshes of every kind, coded by every method."""
    rng = np.random.default_rng(7)
    nx = 9
    quads = np.array([[y * nx + x, y * nx + x + 1, (y + 1) * nx + x + 1, (y + 1) * nx + x]
                      for y in range(6) for x in range(nx - 1)], np.int32)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    tets = np.array([[a, a + 1, a + nx, a + nx + 1] for a in range(40)], np.int32)
    sizes = np.array([3, 4, 5, 3, 4, 6] * 4, np.int32)
    poly = rng.integers(0, 60, int(sizes.sum())).astype(np.int32)
    return [
        Topology(63, CellKind.TRIANGLE, tris),
        Topology(63, CellKind.QUAD, quads),
        Topology(63, CellKind.TETRA, tets),
        Topology(60, CellKind.POLYGON, poly, sizes),
        Topology(63, CellKind.EDGE, quads[:, :2]),
        Topology(70, CellKind.TRIANGLE, rng.integers(0, 70, (30, 3))),
    ]


def _raw_block(values: np.ndarray) -> bytes:
    """An integer block in entropy.py's raw method (contexts play no part in decoding it)."""
    if values.size == 0:
        return bytes([entropy.METHOD_EMPTY])
    z = zlib.compress(np.asarray(values, "<i4").tobytes())
    return struct.pack("<BI", entropy.METHOD_RAW, len(z)) + z


def _as_copy_symbols(values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The copy-coded symbols of ``values``: literals, and copies where an item repeats."""
    sym = values + cc.COPY_WINDOW
    repeat = np.r_[False, values[1:] == values[:-1]] & (rng.random(values.size) < 0.5)
    sym[repeat] = 0  # copy of the previous item
    return sym


def random_body(topology: Topology, rng: np.random.Generator) -> bytes:
    """A well-formed reference-coded payload with random symbols (mostly in range), so the
    fuzz reaches the checks behind the entropy decoder: targets, chains, references, cycles."""
    n, n_cells = topology.cells.size, topology.n_cells
    plausible = rng.random() < 0.5
    head = bytes([0x80 | topology.kind.code, ts.METHOD_REFERENCE])
    head += ts._counts(topology) + ts._sizes_block(topology)
    facets = cc.FACETS.get(topology.kind)
    blocks, bucketed = [bytes([cc.LAYOUT_SEPARATE])], []
    n_unc = n
    counts = []
    if facets is not None:
        m, nf = len(facets[0]), len(facets)
        choice = rng.integers(0, cc.ATTACH_EXPLICIT + cc.WINDOW + 1, n_cells)
        if plausible:  # mostly none / explicit, chains only behind a cell with a shared facet
            choice = np.where(rng.random(n_cells) < 0.9, rng.integers(0, 2, n_cells), choice)
            choice[0] = cc.ATTACH_NONE
            behind = np.r_[False, choice[:-1] != cc.ATTACH_NONE]
            choice[(choice > cc.ATTACH_EXPLICIT) & ~behind] = cc.ATTACH_EXPLICIT + 0
        n_att = int((choice != cc.ATTACH_NONE).sum())
        fsym = rng.integers(0, nf * nf * len(cc._perms(m)) + (rng.random() < 0.1), n_att)
        blocks += [_raw_block(_as_copy_symbols(choice, rng)), _raw_block(fsym)]
        n_unc = n - n_att * m
        counts += [int((choice == cc.ATTACH_EXPLICIT).sum()), int((choice > cc.ATTACH_EXPLICIT).sum())]
    mode = rng.integers(0, cc._N_MODES + (rng.random() < 0.1), n_unc)
    if plausible:
        mode = np.where(rng.random(n_unc) < 0.7, rng.integers(cc.MODE_NEXT, cc.MODE_ANCHORED + 1, n_unc), mode)
    blocks.append(_raw_block(_as_copy_symbols(mode, rng)))
    counts += [int((mode == cc.MODE_REFERENCE).sum()), int((mode == cc.MODE_NEXT).sum()),
               int((mode == cc.MODE_ANCHORED).sum()), int((mode >= cc.MODE_NEAR).sum())]
    for c in counts:
        sym = rng.integers(0, 4 if plausible else 20, c)
        sym[rng.random(c) < 0.02] = rng.integers(0, cb.N_BUCKET_SYMBOLS + 2)
        blocks.append(_raw_block(sym))
        bucketed.append(np.clip(sym, 0, cb.N_BUCKET_SYMBOLS - 1))
    nbits = int(cb.bucket_bits(np.concatenate(bucketed)).sum()) if bucketed else 0
    bits = rng.integers(0, 256, (nbits + 7) // 8, dtype=np.uint8)
    if nbits % 8:
        bits[-1] &= (1 << (nbits % 8)) - 1
    return head + b"".join(blocks) + struct.pack("<I", bits.size) + bits.tobytes()


def _mutate(payload: bytes, topology: Topology, rng: random.Random) -> tuple[str, bytes]:
    b = bytearray(payload)
    kind = rng.choice(("truncate", "flip", "overwrite", "count", "body", "symbols", "symbols"))
    if kind == "symbols":
        return kind, random_body(topology, np.random.default_rng(rng.randrange(2**32)))
    if kind == "truncate":
        return kind, bytes(b[: rng.randrange(len(b))])
    if kind == "flip":
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b) * 8)
            b[i // 8] ^= 1 << (i % 8)
    elif kind == "overwrite":
        i = rng.randrange(len(b))
        b[i : i + 4] = bytes(rng.randrange(256) for _ in range(4))
    elif kind == "count":
        head = 2 if b[0] & 0x80 else 1
        field_at = head + 4 * rng.randrange(3)
        b[field_at : field_at + 4] = struct.pack("<I", rng.choice(EDGES))
    else:
        head = 14 if b[0] & 0x80 else 13
        b[head:] = bytes(rng.randrange(256) for _ in range(rng.randrange(2 * len(b))))
    return kind, bytes(b)


def _alarm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise Hang


REAL_SEEDS = ("elastic-cow", "chicken-crossing", "lowpoly-cat-run", "warp-cloth-bunny", "ipc-torus",
              "ipc-bar-2523")


def fuzz(inputs: int, seed: int = 0, time_limit: float = 5.0, real: bool = False) -> dict[str, Tally]:
    """Decode ``inputs`` mutated sections (of the small synthetic meshes, and with ``real`` of
    the smaller shared meshes too); tallies per mutation kind."""
    rng = random.Random(seed)
    topologies = fuzz_seeds()
    if real:
        meshes = load_meshes(with_positions=False)
        topologies += [meshes[name][0] for name in REAL_SEEDS if name in meshes]
    seeds = [(t, p) for t in topologies for p in encode_topology_methods(t, every=True).values()]
    tallies: dict[str, Tally] = {}
    use_alarm = hasattr(signal, "SIGALRM")
    if use_alarm:
        signal.signal(signal.SIGALRM, _alarm)
    for _ in range(inputs):
        topo, payload = seeds[rng.randrange(len(seeds))]
        kind, data = _mutate(payload, topo, rng)
        tally = tallies.setdefault(kind, Tally())
        tally.tried += 1
        t0 = time.perf_counter()
        try:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, time_limit)
            got = decode_topology(data, topo.n_vertices, topo.hash_bytes(), "fuzz")
            if np.array_equal(got.cells, topo.cells):
                tally.decoded += 1
            else:
                tally.failures.append(f"{kind}: decoded a different mesh")
        except StreamError:
            tally.refused += 1
        except Hang:
            tally.failures.append(f"{kind}: over {time_limit} s")
        except Exception as e:  # noqa: BLE001 - every other exception is the finding
            tally.failures.append(f"{kind}: {type(e).__name__}: {e}")
        finally:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
        tally.slowest = max(tally.slowest, time.perf_counter() - t0)
    return tallies


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fuzz", type=int, default=0, metavar="N", help="fuzz N inputs instead of the table")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--real", action="store_true", help="fuzz sections of small shared meshes too")
    ap.add_argument("--large", type=int, default=0, metavar="N", help="add N tiled copies of elephant-poses")
    ap.add_argument("--orders", action="store_true", help="how the meshes order their cells, instead")
    ap.add_argument("--profile", type=Path, metavar="NPZ",
                    help="time and memory of one mesh's section, instead of the table")
    ap.add_argument("--runs", type=int, default=2, help="runs of each --profile step (--cpu: warm calls)")
    ap.add_argument("--cpu", action="store_true",
                    help="bits per cell and least CPU ms of warm encode / decode calls, instead")
    ap.add_argument("--pair", type=Path, metavar="SO",
                    help="an older _cconnect build against this one (methods 4 and 5), instead")
    args = ap.parse_args()
    if args.pair:
        pair_table(args.pair, args.runs, args.profile)
        return 0
    if args.profile:
        profile(args.profile, args.runs)
        return 0
    if args.cpu:
        cpu_table(args.runs)
        return 0
    if args.orders:
        orders()
        return 0
    if args.fuzz:
        t0 = time.perf_counter()
        tallies = fuzz(args.fuzz, args.seed, real=args.real)
        what = ", real seeds" if args.real else ""
        print(f"# fuzz {args.fuzz} inputs, seed {args.seed}{what}, {time.perf_counter() - t0:.1f} s, "
              f"{datetime.date.today()}, load {os.getloadavg()[0]:.1f}")
        bad = 0
        for kind, t in sorted(tallies.items()):
            print(f"{kind:10s} tried {t.tried:6d} decoded {t.decoded:5d} refused {t.refused:6d} "
                  f"failed {len(t.failures)} slowest {t.slowest * 1e3:.1f} ms")
            for f in t.failures[:5]:
                print("   ", f)
            bad += len(t.failures)
        return 1 if bad else 0
    table(args.large)
    return 0


if __name__ == "__main__":
    sys.exit(main())
