"""Error-bounded speed of vcm without a model against SZ3, Draco-11 and zstd, side by side in
one run, as users run them (issue 16 item 7).

Usage: ``python benchmarks/bench_bounded_speed.py [--sets dance,samba,...] [--large NPZ]
[--large-frames N] [--codecs vcm-api,vcm-cli,sz3,draco,zstd] [--archive] [--cli-io npz,obj]
[--breakdown] [--no-pyc]``; or
``--speedup samba,/tmp/elephant-42k.npz [--repeats 3]``: one thread against two (best of
the repeats, warm ``vcm.compress`` / ``vcm.decompress`` in a fresh process per set).

Every row runs in a fresh process (its peak RSS is that process's, input and output arrays
included), on the same frames, at vcm's default bound: Draco-11's quantisation error over
the sequence's bounding box (``vcm.pipeline.default_max_error``):

* ``vcm API cold``: ``import vcm`` + ``vcm.compress(positions, out, cells=faces,
  max_error=E)`` in a fresh process (traversal built, modules imported), then the same call
  again (``warm``); decoding likewise with ``vcm.decompress`` in another fresh process.
* ``vcm CLI``: ``vcm compress IN.npz -o OUT.vcm --max-error E`` and ``vcm decompress OUT.vcm
  -o OUT.npz``, wall time of the whole command (NPZ in and out, memory-mapped reads). With
  ``--cli-io obj`` also ``vcm CLI obj``: the set's own ``frames.tar.xz`` in (the OBJ frames the
  shared sets come as) and a folder of OBJ frames out (sets that come as NPZ have no such row).
  ``--breakdown`` adds, under each CLI row, where a fresh process spends it: Python's start
  (``python -c pass``), the imports the command makes, reading the input, coding, writing the
  output, and what is left (the interpreter's exit, the CLI's own checks), each phase timed in
  a fresh process doing the command's steps one after another (the input read whole first, so
  reading and coding do not overlap as they do in the command).
* ``SZ3``: ``pysz`` LORENZO_REG, absolute bound E, one pass over the ``[T, V, 3]`` array,
  OpenMP off.
* ``Draco-11``: ``DracoPy.encode(points, faces, quantization_bits=11, compression_level=7)``
  (the level of ``vcm.codec.draco.DracoCodec``; point-cloud mode for tetrahedra) and
  ``DracoPy.decode`` per frame, nothing else (its error is its own, at most E for a sequence
  that stays put).
* ``zstd-3``: the raw float32 bytes through ``zstd -3 -T1`` (lossless; the command-line tool,
  its process start included, as no Python binding is installed).

MB/s are of float32 positions (12 bytes per vertex-frame). The generated large sequence comes
from ``benchmarks/make_large_mesh.py``.

Fresh processes load vcm's modules from bytecode, as an installed vcm does: where the
environment sets ``PYTHONDONTWRITEBYTECODE`` (which makes every fresh process compile every
module again, about 0.1 s), the child processes run without it, with their bytecode cached
under the run's temporary folder (one warm-up import first); ``--no-pyc`` keeps the
environment as it is.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
from _data import load_sequence

SHARED_SETS = ("dance", "samba", "horse-gallop", "elastic-cow", "warp-cloth-bunny", "warp-softbody-twist")
CODECS = ("vcm-api", "vcm-cli", "sz3", "draco", "zstd")
HERE = Path(__file__).resolve().parent
VCM_CLI = Path(sys.executable).with_name("vcm")
#: The environment of every fresh process (see the module docstring: bytecode).
ENV = dict(os.environ)


# ---------------------------------------------------------------------------- workers (fresh processes)
def _load(npz: str) -> tuple[np.ndarray, np.ndarray]:
    with np.load(npz) as d:
        cells = d["faces"] if "faces" in d else d["tets"]
        return np.ascontiguousarray(d["positions"], np.float32), np.asarray(cells, np.int32)


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def worker(codec: str, npz: str, bound: float, tmp: str) -> dict:
    """Run one codec's phase in this (fresh) process; a dict of sizes, seconds and errors."""
    x, cells = _load(npz)
    if codec == "vcm-api-encode":
        out = os.path.join(tmp, "api.vcm")

        def enc():
            import vcm

            # [C, 4] cells are quads to vcm.compress: tetrahedra come as a Topology
            from vcm.formats import Topology

            mesh = cells if cells.shape[1] == 3 else Topology(len(x[0]), "tetra", cells)
            return vcm.compress(x, out, cells=mesh, max_error=bound)

        cold, _ = _timed(enc)
        warm, _ = _timed(enc)
        return {"bytes": os.path.getsize(out), "enc_cold": cold, "enc": warm}
    if codec == "vcm-api-decode":
        path = os.path.join(tmp, "api.vcm")

        def dec():
            import vcm

            return vcm.decompress(path)[0]

        cold, y = _timed(dec)
        warm, y = _timed(dec)
        return {"dec_cold": cold, "dec": warm, "max_err": float(np.abs(y.astype(np.float64) - x).max())}
    if codec == "sz3":
        import pysz

        conf = pysz.szConfig(x.shape)
        conf.errorBoundMode = pysz.szErrorBoundMode.ABS
        conf.absErrorBound = float(bound)
        conf.cmprAlgo = pysz.szAlgorithm.LORENZO_REG
        conf.openmp = False
        te, (comp, _) = _timed(lambda: pysz.sz.compress(x, conf))
        td, (y, _) = _timed(lambda: pysz.sz.decompress(comp, np.float32, x.shape))
        return {"bytes": int(comp.nbytes), "enc": te, "dec": td,
                "max_err": float(np.abs(y.astype(np.float64) - x).max())}
    if codec == "draco":
        import DracoPy

        faces = cells if cells.shape[1] == 3 else None  # tetrahedra: point-cloud mode, as DracoCodec
        te, blobs = _timed(lambda: [DracoPy.encode(f, faces, quantization_bits=11, compression_level=7)
                                    for f in x])
        td, meshes = _timed(lambda: [DracoPy.decode(b) for b in blobs])
        # Draco may reorder vertices: the error is measured on sorted coordinates per axis, a
        # lower bound that needs no index attribute (so the timed calls stay Draco's alone).
        # Where Draco drops or splits vertices no error is measured (NaN).
        err = max(float(np.abs(np.sort(np.asarray(m.points, np.float64), 0) - np.sort(f, 0)).max())
                  if len(m.points) == len(f) else float("nan") for m, f in zip(meshes, x, strict=True))
        return {"bytes": sum(len(b) for b in blobs), "enc": te, "dec": td, "max_err": err}
    if codec == "zstd":
        raw = x.tobytes()
        te, comp = _timed(lambda: subprocess.run(["zstd", "-3", "-T1", "-q", "-c"], input=raw,
                                                 capture_output=True, check=True).stdout)
        td, back = _timed(lambda: subprocess.run(["zstd", "-d", "-q", "-c"], input=comp,
                                                 capture_output=True, check=True).stdout)
        assert back == raw
        return {"bytes": len(comp), "enc": te, "dec": td, "max_err": 0.0}
    raise SystemExit(f"unknown codec {codec}")


def breakdown_worker(phase: str, src: str, out: str, bound: str) -> dict:
    """The steps of ``vcm compress SRC -o OUT --max-error BOUND --model-kind none`` (``phase``
    ``encode``) or ``vcm decompress SRC -o OUT`` (``decode``), one after another in this fresh
    process, each timed: seconds of imports (what ``vcm`` loads at start, then what the command
    loads), reading, coding and writing."""
    t0 = time.perf_counter()
    import vcm.cli.main  # noqa: F401 - what the `vcm` entry point imports before parsing
    from vcm.formats import MeshSequence, read_sequence, write_sequence

    if phase == "encode":
        from vcm.pipeline import compress_sequence
    else:
        from vcm.pipeline import open_decoded
    t1 = time.perf_counter()
    if phase == "encode":
        seq = read_sequence([src])
        mem = MeshSequence.from_arrays(seq.positions, seq.topology, name=src)
        t2 = time.perf_counter()
        compress_sequence(mem, out, model_kind="none", max_error=bound)
        t3 = time.perf_counter()
        return {"import": t1 - t0, "read": t2 - t1, "code": t3 - t2, "write": 0.0}
    dec = open_decoded(src)
    x = dec.positions
    t2 = time.perf_counter()
    write_sequence(MeshSequence.from_arrays(x, dec.topology), out)
    t3 = time.perf_counter()
    return {"import": t1 - t0, "read": 0.0, "code": t2 - t1, "write": t3 - t2}


# ---------------------------------------------------------------------------- driver
def _measure(cmd: list[str]) -> tuple[float, float, str]:
    """Wall seconds, peak RSS (MiB) of exactly this command, and its stdout.

    The RSS comes from ``/usr/bin/time``, which forks the command from its own small process:
    a child forked from this driver would report this driver's RSS as its own peak (Linux
    keeps the high-water mark across exec)."""
    with tempfile.NamedTemporaryFile("r", suffix=".rss") as rss_file:
        t = time.perf_counter()
        proc = subprocess.run(["/usr/bin/time", "-f", "%M", "-o", rss_file.name, *map(str, cmd)],
                              capture_output=True, env=ENV)
        wall = time.perf_counter() - t
        if proc.returncode:
            raise SystemExit(f"{' '.join(map(str, cmd[:4]))}... failed ({proc.returncode}): "
                             f"{proc.stderr.decode(errors='replace').strip()[-600:]}")
        rss = float(rss_file.read().strip().splitlines()[-1]) / 1024
    return wall, rss, proc.stdout.decode()


def _write_npz(path: Path, x: np.ndarray, cells: np.ndarray) -> None:
    key = "faces" if cells.shape[1] == 3 else "tets"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in (("positions", x), (key, cells)):
            with zf.open(name + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr))


def _sequence(name: str, large: str | None, large_frames: int | None) -> tuple[np.ndarray, np.ndarray]:
    if name == "large":
        with np.load(large) as d:
            x = d["positions"]
            x = np.ascontiguousarray(x[:large_frames] if large_frames else x, np.float32)
            return x, np.asarray(d["faces"], np.int32)
    if name == "warp-softbody-twist":
        from _data import DATA

        with np.load(next((DATA / name).glob("*.npz"))) as d:
            return np.asarray(d["positions"], np.float32), np.asarray(d["tets"], np.int32)
    return load_sequence(name)


def _obj_source(name: str) -> Path | None:
    """The shared set's own OBJ frames (``frames.tar.xz``), or None."""
    from _data import DATA

    path = DATA / name / "frames.tar.xz"
    return path if path.exists() else None


def _python_start() -> float:
    """Wall seconds of ``python -c pass`` (best of three): the interpreter's own start and exit."""
    return min(_measure([sys.executable, "-c", "pass"])[0] for _ in range(3))


def _breakdown(label: str, codec: str, src: Path, stream: Path, back: Path, bound: float, te: float,
               td: float, tmp: Path) -> list[str]:
    """Two rows of the breakdown table: where the CLI's encode and decode walls go."""
    start = _python_start()
    me = [sys.executable, str(Path(__file__).resolve()), "--breakdown-worker"]
    rows = []
    for phase, wall, inp, out in (("encode", te, src, tmp / "bd.vcm"), ("decode", td, stream, None)):
        if out is None:
            out = tmp / ("bd.npz" if back.suffix == ".npz" else "bd-obj")
        shutil.rmtree(out, ignore_errors=True) if out.is_dir() else out.unlink(missing_ok=True)
        _, _, text = _measure(me + [phase, str(inp), str(out), repr(bound)])
        b = json.loads(text.splitlines()[-1])
        other = wall - start - sum(b.values())
        rows.append(f"| {label} | {codec} {phase} | {wall:.3f} | {start:.3f} | {b['import']:.3f} | "
                    f"{b['read']:.3f} | {b['code']:.3f} | {b['write']:.3f} | {other:.3f} |")
    return rows


def bench_set(name: str, label: str, x: np.ndarray, cells: np.ndarray, codecs: tuple[str, ...],
              tmp: Path, cli_io: tuple[str, ...] = ("npz",), breakdown: list | None = None) -> list[dict]:
    """Every codec's row on one sequence (``name``: file stem, ``label``: as printed); with
    ``breakdown`` (a list), the CLI rows' breakdowns are appended to it."""
    from vcm.pipeline import default_max_error

    T, V, _ = x.shape
    npz = tmp / f"{name}.npz"
    _write_npz(npz, x, cells)
    bound = default_max_error(x.min(axis=(0, 1)), x.max(axis=(0, 1)))
    mb = T * V * 12 / 1e6
    me = [sys.executable, str(Path(__file__).resolve()), "--worker"]
    rows = []

    def row(codec, nbytes, enc, dec, rss_enc, rss_dec, err, note=""):
        rows.append({"set": label, "T": T, "V": V, "bound": bound, "codec": codec, "bpvf": 8 * nbytes / (T * V),
                     "enc_mbs": mb / enc, "dec_mbs": mb / dec, "rss_enc": rss_enc, "rss_dec": rss_dec,
                     "err_over_bound": err / bound, "note": note, "us_per_vf_enc": enc / (T * V) * 1e6})
        print(f"| {label} | {codec} | {rows[-1]['bpvf']:.2f} | {mb / enc:.2f} | {mb / dec:.2f} | "
              f"{rss_enc:.0f} / {rss_dec:.0f} | {err / bound:.3f} | {note}", flush=True)

    for codec in codecs:
        if codec == "vcm-api":
            _, rss_e, out = _measure(me + ["vcm-api-encode", str(npz), repr(bound), str(tmp)])
            enc = json.loads(out.splitlines()[-1])
            _, rss_d, out = _measure(me + ["vcm-api-decode", str(npz), repr(bound), str(tmp)])
            dec = json.loads(out.splitlines()[-1])
            row("vcm API cold", enc["bytes"], enc["enc_cold"], dec["dec_cold"], rss_e, rss_d, dec["max_err"],
                "fresh process, import vcm included")
            row("vcm API warm", enc["bytes"], enc["enc"], dec["dec"], rss_e, rss_d, dec["max_err"],
                "second call in the same process")
        elif codec == "vcm-cli":
            for io in cli_io:
                src = npz if io == "npz" else _obj_source(name)
                if src is None:
                    continue  # a set that comes as NPZ has no OBJ frames of its own
                stream = tmp / f"{name}.cli-{io}.vcm"
                back = tmp / (f"{name}.back.npz" if io == "npz" else f"{name}_back_obj")
                shutil.rmtree(back, ignore_errors=True) if back.is_dir() else back.unlink(missing_ok=True)
                enc_cmd = [str(VCM_CLI), "compress", str(src), "-o", str(stream), "--max-error", repr(bound),
                           "--model-kind", "none", "--force"]
                te, rss_e, _ = _measure(enc_cmd)
                td, rss_d, _ = _measure([str(VCM_CLI), "decompress", str(stream), "-o", str(back)])
                if io == "npz":
                    with np.load(back) as d:
                        y = np.asarray(d["positions"], np.float64)
                else:
                    from vcm.formats import read_sequence

                    y = read_sequence([back]).positions.astype(np.float64)
                err = float(np.abs(y - x).max())
                label_io = "vcm CLI" if io == "npz" else "vcm CLI obj"
                row(label_io, stream.stat().st_size, te, td, rss_e, rss_d, err,
                    "wall of each command" + ("" if io == "npz" else ": frames.tar.xz in, OBJ folder out"))
                if breakdown is not None:
                    breakdown.append(_breakdown(label, label_io, src, stream, back, bound, te, td, tmp))
        else:
            _, rss, out = _measure(me + [codec, str(npz), repr(bound), str(tmp)])
            r = json.loads(out.splitlines()[-1])
            shown = {"sz3": "SZ3 LORENZO_REG", "draco": "Draco-11", "zstd": "zstd-3"}[codec]
            note = {"draco": "error: sorted-coordinate lower bound", "zstd": "lossless, CLI"}.get(codec, "")
            row(shown, r["bytes"], r["enc"], r["dec"], rss, rss, r["max_err"], note)
    return rows


def bench_archive(sources: list[Path], tmp: Path) -> None:
    """``vcm archive`` without a model on one core: MB/s of float32 positions, verification included."""
    mb = 0.0
    for src in sources:
        with np.load(src) as d:
            mb += d["positions"].size * 4 / 1e6
    wall, rss, _ = _measure([str(VCM_CLI), "archive", *map(str, sources), "-o", str(tmp / "archive"),
                             "--model-kind", "none", "--threads", "1"])
    print(f"vcm archive --model-kind none --threads 1 over {len(sources)} caches ({mb:.1f} MB of float32): "
          f"{wall:.1f} s, {mb / wall:.2f} MB/s per core (verification included), peak RSS {rss:.0f} MiB")


def speedup_worker(npz: str, repeats: int) -> dict:
    """In this process: best-of-``repeats`` warm ``vcm.compress`` / ``vcm.decompress`` seconds
    at one and two threads (one warm-up call first: traversal built, modules imported)."""
    import vcm
    from vcm.formats import Topology
    from vcm.pipeline import default_max_error

    x, cells = _load(npz)
    mesh = cells if cells.shape[1] == 3 else Topology(len(x[0]), "tetra", cells)
    bound = default_max_error(x.min(axis=(0, 1)), x.max(axis=(0, 1)))
    out: dict = {}
    streams = {}
    for threads in (1, 2):
        path = f"{npz}.{threads}.vcm"
        vcm.compress(x, path, cells=mesh, max_error=bound, threads=threads)  # warm-up
        enc, dec = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            vcm.compress(x, path, cells=mesh, max_error=bound, threads=threads)
            enc.append(time.perf_counter() - t)
            t = time.perf_counter()
            vcm.decompress(path, threads=threads)
            dec.append(time.perf_counter() - t)
        streams[threads] = Path(path).read_bytes()
        out[threads] = (min(enc), min(dec))
    out["same_bytes"] = streams[1] == streams[2]
    return out


def bench_speedup(sets: list[tuple[str, str | None]], repeats: int, large_frames: int | None,
                  tmp: Path) -> None:
    """One thread against two, best of ``repeats`` warm calls, each set in a fresh process."""
    print("\n| set | encode s 1 thread / 2 threads | speedup | decode s 1 / 2 | speedup | same bytes |")
    print("|---|---|---|---|---|---|")
    for name, path in sets:
        x, cells = _sequence(name, path, large_frames)
        stem = name if path is None else Path(path).stem
        npz = tmp / f"{stem}.speed.npz"
        _write_npz(npz, x, cells)
        _, _, text = _measure([sys.executable, str(Path(__file__).resolve()), "--speedup-worker", str(npz),
                               str(repeats)])
        r = json.loads(text.splitlines()[-1])
        (e1, d1), (e2, d2) = r["1"], r["2"]
        print(f"| {stem} ({x.shape[0]} x {x.shape[1]:,}) | {e1:.3f} / {e2:.3f} | {e1 / e2:.2f}x | "
              f"{d1:.3f} / {d2:.3f} | {d1 / d2:.2f}x | {r['same_bytes']} |", flush=True)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--speedup-worker":
        print(json.dumps(speedup_worker(sys.argv[2], int(sys.argv[3]))))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--breakdown-worker":
        print(json.dumps(breakdown_worker(*sys.argv[2:6])))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _, _, codec, npz, bound, tmp = sys.argv
        print(json.dumps(worker(codec, npz, float(bound), tmp)))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", default=",".join(SHARED_SETS), help="comma-separated shared sets (or none)")
    ap.add_argument("--large", default="/tmp/elephant-677k.npz",
                    help="generated NPZ files, comma-separated ('' to skip)")
    ap.add_argument("--large-frames", type=int, default=0, help="first N frames of the large set (0: all)")
    ap.add_argument("--codecs", default=",".join(CODECS))
    ap.add_argument("--archive", action="store_true",
                    help="also time vcm archive (no model, one thread) over the shared sets")
    ap.add_argument("--speedup", default="",
                    help="instead: one vs two threads (best of --repeats warm API calls) on these sets "
                         "(shared names or NPZ paths, comma-separated)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cli-io", default="npz",
                    help="CLI rows for these inputs/outputs, comma-separated: npz (NPZ in and out), obj "
                         "(the set's frames.tar.xz in, a folder of OBJ frames out)")
    ap.add_argument("--breakdown", action="store_true",
                    help="also print where each CLI command's wall goes (start, imports, read, code, write)")
    ap.add_argument("--no-pyc", action="store_true",
                    help="keep PYTHONDONTWRITEBYTECODE for the fresh processes (every module compiled "
                         "each run)")
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args()
    from vcm.codec.bench import machine_description, timestamp

    names = [(s, None) for s in args.sets.split(",") if s and s != "none"]
    names += [("large", path) for path in args.large.split(",") if path]
    codecs = tuple(c for c in args.codecs.split(",") if c)
    print(f"{timestamp()} on {machine_description()}, load {os.getloadavg()[0]:.2f}")
    pyc_dir = tempfile.TemporaryDirectory(prefix="vcm-bench-pyc-")
    if ENV.get("PYTHONDONTWRITEBYTECODE") and not args.no_pyc:
        del ENV["PYTHONDONTWRITEBYTECODE"]
        ENV["PYTHONPYCACHEPREFIX"] = pyc_dir.name
        _measure([sys.executable, "-c", "import vcm.api, vcm.cli.main, vcm.pipeline.compressing, "
                                        "vcm.pipeline.decoding, vcm.formats.obj, vcm.formats.npz"])
        print(f"(PYTHONDONTWRITEBYTECODE is set here: fresh processes cache bytecode under {pyc_dir.name}, "
              "as an installed vcm has it; --no-pyc to compile every run)")
    if args.speedup:
        picked = [("large", s) if s.endswith(".npz") else (s, None) for s in args.speedup.split(",") if s]
        with tempfile.TemporaryDirectory(prefix="vcm-bench-") as tmp:
            bench_speedup(picked, args.repeats, args.large_frames or None, Path(tmp))
        print(f"end {timestamp()}, load {os.getloadavg()[0]:.2f}")
        return
    print("| set | codec | bpvf | encode MB/s | decode MB/s | peak RSS MiB enc / dec | max err / E | note |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    breakdown: list | None = [] if args.breakdown else None
    cli_io = tuple(io for io in args.cli_io.split(",") if io)
    with tempfile.TemporaryDirectory(prefix="vcm-bench-") as tmp:
        for name, path in names:
            x, cells = _sequence(name, path, args.large_frames or None)
            label = name if path is None else f"{Path(path).stem} {x.shape[1]:,} v x {x.shape[0]} fr"
            stem = name if path is None else Path(path).stem
            rows += bench_set(stem, label, x, cells, codecs, Path(tmp), cli_io if path is None else ("npz",),
                              breakdown)
        if args.archive:
            bench_archive([Path(tmp) / f"{name}.npz" for name, path in names if path is None], Path(tmp))
    if breakdown:
        print("\nWhere the CLI's wall goes, seconds (each phase timed in a fresh process; "
              "other = wall - the rest):")
        print("| set | command | wall | Python start | imports | read | code | write | other |")
        print("|---|---|---|---|---|---|---|---|---|")
        print("\n".join(r for pair in breakdown for r in pair))
    pyc_dir.cleanup()
    print(f"end {timestamp()}, load {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
