"""Rate at three bounds and lossless on every shared sequence, and where the bits of each vcm
stream go (issue 19): docs/bench/rate.json, docs/bench/rate-tables.md, docs/img/rate-*.png.

Usage (from the repository root; also ``python benchmarks/bench_codecs.py --hpc --rate``)::

    nice -n 10 python benchmarks/bench_rate_breakdown.py                 # all 13 sequences
    nice -n 10 python benchmarks/bench_rate_breakdown.py --sets dance samba --quick
    python benchmarks/bench_rate_breakdown.py --render                    # tables and plots from the json

Per set (whole sequence, no model): vcm (``vcm.codec.compress`` / ``open_stream(...).read()``)
at Draco-11's per-frame bound, 0.1 % and 1 % of the bounding-box diagonal, each decoded and
checked within its bound; Draco-11 (default mode) at its own bound; SZ3's best over the layouts
x predictors of ``vcm.codec.hpc_baselines`` at each bound (``--quick``: LORENZO_REG on
``[T,V,3]`` only); lossless vcm against fpzip, pcodec, blosc2 (zstd-9 + bytedelta) and zstd-19
(best of two layouts; ``--quick``: ``[T,V,3]``), all checked bit for bit.

Breakdown of each vcm stream, read back through ``open_stream`` (bytes as the stream holds
them; docs/format.md section 3): *header* (fixed header, chunk index, trailer), *model*
(embedded model section), *topology* (the topology section with its framing), *chunk side*
(each chunk record's 20-byte head and its payload's mode fields: kind, residual mode, step,
temporal order, weights, data size, and from version 4 the two substream lengths), *intra*
and *inter* (the range-coded data). Intra and inter share the range coders of a chunk, so the
intra part is measured by coding the chunks' first frames alone (one frame per chunk, same
bound: ``chunk_frames=1``) and the inter part is the rest of the data. *lever: one chunk*
recodes the sequence as one chunk at 1 % (how much the intra frames and per-chunk restarts
cost there); *replayed frames*: where a lag k has at least half the coordinates of frame t
equal to frame t - k bit for bit (a repeated cycle), the stream of frames 0..k-1 alone gives
what frames k.. cost.

Results merge into an existing rate.json per set, so the sets may be run in batches.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vcm.codec import CodecParams, compress, open_stream
from vcm.codec import hpc_baselines as hpc
from vcm.codec.bench import draco_frame_max_error, machine_description, timestamp
from vcm.formats import read_sequence
from vcm.formats.atomic import atomic_write

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
TAR = "frames.tar.xz"
#: The shared folders that are registered sequences (ipc-tetmeshes holds 16 static meshes of one
#: frame each, not a sequence) and the file or pattern each is read from.
SETS = {
    "dance": TAR, "samba": TAR, "horse-gallop": TAR, "horse-poses": TAR, "cat-poses": TAR,
    "lion-poses": TAR, "elephant-poses": TAR, "face-poses": TAR, "elastic-cow": TAR,
    "chicken-crossing": TAR, "lowpoly-cat-run": "frames/*.obj",
    "warp-cloth-bunny": "cloth_euler_300.npz", "warp-softbody-twist": "softgrid_150.npz",
}
BOUNDS = ("Draco-11", "0.1 %", "1 %")
PARTS = ("header", "model", "topology", "chunk side", "intra", "inter")
#: Targets of issue 19: vcm / Draco-11 at its bound, vcm / SZ3's best at every bound, lossless
#: vcm / the best of fpzip and pcodec.
TARGET_DRACO, TARGET_SZ3, TARGET_LOSSLESS = 0.33, 0.5, 0.85


def _bpvf(n_bytes: float, frames: int, vertices: int) -> float:
    return 8.0 * n_bytes / (frames * vertices)


def _diag(x: np.ndarray) -> float:
    return float(np.linalg.norm(x.max(axis=(0, 1)).astype(np.float64) - x.min(axis=(0, 1))))


def _max_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max())


def _chunk_data_split(payload: bytes, version: int = 3) -> tuple[int, int]:
    """(side bytes, range-coded data bytes) of one no-model chunk payload (docs/format.md
    3.3.1, 3.3.4, 3.3.5): kind, a version-5 reference field (1 byte held, 3 bytes lag), mode,
    then per mode its fixed fields and a u32 data size; from stream version 4 the data opens
    with the u32 lengths of the x and y substreams (side bytes too)."""
    fixed = {4: 8 + 3, 5: 8 + 3, 6: 4}  # after the mode byte r, before the u32 size
    ref = 0
    if version >= 5 and len(payload) >= 2 and payload[0] & 0x10:
        ref = 1 if payload[1] == 1 else 3
    m = 1 + ref  # where the mode byte is
    if len(payload) > m and payload[0] & 1 == 0 and payload[m] in fixed:
        at = m + 1 + fixed[payload[m]]
        if payload[m] == 4 and len(payload) > m + 9 and payload[m + 9] & 0x80:
            at += 1  # a rigid grid-first block (version 9, docs/format.md 3.3.9): its window byte
        (size,) = struct.unpack_from("<I", payload, at)
        lengths = 8 if version >= 4 else 0
        if at + 4 + size == len(payload) and size >= lengths:
            return at + 4 + lengths, size - lengths
    return m + 1, len(payload) - m - 1  # older modes: everything after kind and mode counts as data


def breakdown(path: Path) -> dict:
    """Bytes of each part of the stream at ``path`` (module docstring) and its chunk data."""
    r = open_stream(path)
    h = r.header
    side = data = 0
    per_chunk, keys = [], []
    for i, e in enumerate(r.chunk_index):
        payload = r.read_chunk(i)
        if r.reference(i) is None:  # a key chunk: its first frame is an intra frame
            keys.append(e.first_frame)
        s, d = _chunk_data_split(payload, h.version)
        side += (e.size - len(payload)) + s  # the record head (20 bytes) and mode fields
        data += d
        per_chunk.append(d)
    index = r.size - r.data_start - sum(e.size for e in r.chunk_index)  # index and trailer
    model = len(r.embedded_model) + 16 if r.embedded_model else 0
    topo = len(r.topology_section) + 16 if r.topology_section else 0
    header = h.header_size() + index
    assert header + model + topo + side + data == r.size, "breakdown does not tile the stream"
    return {"bytes": r.size, "header": header, "model": model, "topology": topo, "chunk side": side,
            "data": data, "chunk_data": per_chunk, "chunks": h.n_chunks, "chunk_frames": h.chunk_frames,
            "key_frames": keys, "version": h.version,
            "coding": r.info()["chunk_coding"]}


#: Whether vcm's bounded streams also try warp chunks (``--warp``; vcm's default does not).
WARP = False


def _vcm(x: np.ndarray, topology, e: float, path: Path, **kw) -> dict:
    """vcm without a model at bound ``e`` (0: lossless): bytes, times, checked max error."""
    t0 = time.perf_counter()
    kw.setdefault("warp", WARP and e > 0)
    compress(x, None, path, CodecParams(max_error=e, **kw), topology=topology)
    t1 = time.perf_counter()
    y = open_stream(path).read()
    t2 = time.perf_counter()
    if e == 0:
        assert y.tobytes() == x.tobytes(), f"{path.name}: lossless round trip is not bit-exact"
        err = 0.0
    else:
        err = _max_err(y, x)
        assert err <= e, f"{path.name}: max error {err:g} over the bound {e:g}"
    return {"bytes": path.stat().st_size, "encode_s": t1 - t0, "decode_s": t2 - t1, "max_error": err}


def _with_intra(x: np.ndarray, topology, e: float, path: Path) -> dict:
    """vcm at ``e`` plus its breakdown, the intra part measured on the chunks' first frames."""
    row = _vcm(x, topology, e, path)
    b = breakdown(path)
    firsts = np.ascontiguousarray(x[b.pop("key_frames")])  # the key chunks' first frames
    one = path.with_suffix(".intra.vcm")
    compress(firsts, None, one, CodecParams(max_error=e, chunk_frames=1), topology=topology)
    intra = breakdown(one)["chunk_data"]
    one.unlink()
    b["intra"] = min(sum(intra), b["data"])
    b["inter"] = b["data"] - b["intra"]
    b["intra_per_frame"] = b["intra"] / len(intra)
    del b["chunk_data"]
    return {**row, "breakdown": b}


def _motion_stats(x: np.ndarray, e: float) -> tuple[float, float]:
    """(share of zeros, empirical entropy in bits per value) of the grid's frame-to-frame
    differences at bound ``e`` (grid step 2E): what a memoryless coder of plain temporal deltas
    would spend, the yardstick for the inter frames' bits per coordinate."""
    if len(x) < 2:
        return float("nan"), float("nan")
    d = np.diff(np.rint(x.astype(np.float64) / (2 * e)).astype(np.int64), axis=0).ravel()
    p = np.unique(d, return_counts=True)[1] / d.size
    return float((d == 0).mean()), float(-(p * np.log2(p)).sum())


def _repeat_lag(x: np.ndarray, sample: int = 512) -> tuple[int, float]:
    """The lag k with the largest share of coordinates equal bit for bit to frame t - k (over a
    fixed sample of vertices), and that share: sequences that replay earlier frames (a cycle)."""
    T = len(x)
    if T < 2:
        return 0, 0.0
    s = x[:, :: max(1, x.shape[1] // sample)]
    shares = [float((s[k:] == s[:-k]).mean()) for k in range(1, T)]
    k = int(np.argmax(shares))
    return k + 1, shares[k]


def _entropy(r: np.ndarray) -> float:
    p = np.unique(r, return_counts=True)[1] / r.size
    return float(-(p * np.log2(p)).sum())


def predictor_study(x: np.ndarray, e: float, key_every: int = 64) -> dict[str, float]:
    """Zeroth-order entropy (bits per coordinate, frames 1..) of closed-loop residuals on a grid of
    step 2E along each vertex's own trajectory, no spatial prediction, for three temporal
    predictors: the previous decoded frame (order 1), linear extrapolation (order 2), and
    hierarchical interpolation (keys every ``key_every`` frames coded from the previous key, then
    midpoints of decoded frames at strides 32, 16, ..., 1: SZ3's interpolation and video's
    B-frames). Not a coder: a yardstick of what each predictor leaves to code."""
    x = np.asarray(x, np.float64)
    s, T = 2 * e, len(x)
    out = {}
    for order in (1, 2):
        dec, res = np.rint(x[0] / s) * s, []
        prev = None
        for t in range(1, T):
            pred = dec if order == 1 or prev is None else 2 * dec - prev
            r = np.rint((x[t] - pred) / s)
            prev, dec = dec, pred + r * s
            res.append(r)
        out[f"order {order}"] = _entropy(np.concatenate(res)) if res else float("nan")
    dec = np.full_like(x, np.nan)
    dec[0] = np.rint(x[0] / s) * s
    res = []
    keys = sorted(set(range(0, T, key_every)) | {T - 1})
    for a, b in zip(keys[:-1], keys[1:], strict=True):
        r = np.rint((x[b] - dec[a]) / s)
        dec[b] = dec[a] + r * s
        res.append(r)
    h = key_every // 2
    while h >= 1:
        for t in range(h, T, 2 * h):
            if np.isnan(dec[t, 0, 0]):
                hi = t + h if t + h < T and not np.isnan(dec[t + h, 0, 0]) else None
                pred = dec[t - h] if hi is None else 0.5 * (dec[t - h] + dec[hi])
                r = np.rint((x[t] - pred) / s)
                dec[t] = pred + r * s
                res.append(r)
        h //= 2
    out["interpolation"] = _entropy(np.concatenate(res)) if res else float("nan")
    return out


def _codec_row(codec, x: np.ndarray, e: float | None) -> dict:
    t0 = time.perf_counter()
    data = codec.compress(x)
    t1 = time.perf_counter()
    y = codec.decompress(data)
    t2 = time.perf_counter()
    row = {"bytes": len(data), "encode_s": t1 - t0, "decode_s": t2 - t1,
           "choice": getattr(codec, "last_choice", "")}
    if e is None:  # lossless
        assert y.tobytes() == x.tobytes(), f"{codec.name}: not bit-exact"
    else:
        ok = ~np.isnan(y).any(axis=-1)
        row["max_error"] = _max_err(y[ok], x[ok])
    return row


def _read(name: str):
    pattern = SETS[name]
    return read_sequence(sorted((DATA / name).glob(pattern)) if "*" in pattern else [DATA / name / pattern])


def measure_set(name: str, quick: bool, tmp: Path, progress=print, old: dict | None = None) -> dict:
    """Every measurement of one set (module docstring) as a JSON-ready dict. ``old``: a
    previous result of this set whose baselines (Draco-11, SZ3, the lossless codecs: their
    bytes do not depend on vcm) are kept, so only vcm is measured again (``--vcm-only``)."""
    from vcm.codec.draco import DracoCodec

    if old is not None:
        return _remeasure_vcm(name, old, tmp, progress)

    seq = _read(name)
    x = np.ascontiguousarray(seq.positions, np.float32)
    topo = seq.topology
    T, V, _ = x.shape
    diag = _diag(x)
    out = {"frames": T, "vertices": V, "cells": int(topo.n_cells), "cell_kind": topo.kind.value,
           "diag": diag, "bounds": {}, "lossless": {}}
    draco = DracoCodec.for_topology(topo, bits=11)
    try:
        out["draco11"] = _codec_row(draco, x, draco_frame_max_error(x, 11))
    except RuntimeError as err:  # default mode reorders; its mapping copy can disagree (duplicate points)
        out["draco11"] = {"bytes": len(draco.compress(x)), "note": f"Draco-11 not verified: {err}"}
    # Draco's frame at 1 quantisation bit is its connectivity and little else (positions ~free).
    out["draco_connectivity"] = len(DracoCodec.for_topology(topo, bits=1).compress(x[:1])) - 8
    sz3_kw = {"layouts": ("[T,V,3]",), "options": ("LORENZO_REG",)} if quick else {}
    for label, e in zip(BOUNDS, (draco_frame_max_error(x, 11), 1e-3 * diag, 1e-2 * diag), strict=True):
        zero, entropy = _motion_stats(x, e)
        row = {"max_error": e, "pct": 100 * e / diag, "zero_share": zero, "delta_entropy": entropy}
        row["vcm"] = _with_intra(x, topo, e, tmp / f"{name}.vcm")
        row["sz3"] = _codec_row(hpc.SZ3Codec(e, **sz3_kw), x, e)
        assert row["sz3"]["max_error"] <= e, "SZ3 over its bound"
        out["bounds"][label] = row
        progress(f"  {name} {label}: vcm {_bpvf(row['vcm']['bytes'], T, V):.3f} bpvf, "
                 f"SZ3 {_bpvf(row['sz3']['bytes'], T, V):.3f}")
    if out["bounds"]["1 %"]["vcm"]["breakdown"]["chunks"] > 1:
        one = _vcm(x, topo, out["bounds"]["1 %"]["max_error"], tmp / f"{name}.one.vcm", chunk_frames=T)
        out["lever_one_chunk"] = {"bound": "1 %", "bytes": one["bytes"], "chunk_frames": T}
    lag, share = _repeat_lag(x)
    out["repeat"] = {"lag": lag, "equal_share": share}
    if share >= 0.5:  # what the replayed frames cost: the whole stream less the one of frames 0..lag-1
        out["repeat"]["prefix_bytes"] = {
            label: _vcm(x[:lag], topo, out["bounds"][label]["max_error"], tmp / f"{name}.prefix.vcm")["bytes"]
            for label in BOUNDS}
    out["lossless"]["vcm"] = _with_intra(x, topo, 0.0, tmp / f"{name}.lossless.vcm")
    notes: list[str] = []
    for codec in hpc.lossless_codecs(notes, layouts=("[T,V,3]",) if quick else hpc.LOSSLESS_LAYOUTS):
        out["lossless"][codec.name] = _codec_row(codec, x, None)
    out["notes"] = notes
    progress(f"  {name} lossless: " + ", ".join(f"{k} {_bpvf(v['bytes'], T, V):.2f}"
                                               for k, v in out["lossless"].items()))
    return out


def _remeasure_vcm(name: str, old: dict, tmp: Path, progress=print) -> dict:
    """``old`` with every vcm row measured again (``--vcm-only``), baselines as they were."""
    seq = _read(name)
    x = np.ascontiguousarray(seq.positions, np.float32)
    topo = seq.topology
    T, V, _ = x.shape
    out = json.loads(json.dumps(old))
    out["baselines_from"] = old.get("baselines_from", old.get("date"))
    for label in BOUNDS:
        row = out["bounds"][label]
        row["vcm"] = _with_intra(x, topo, row["max_error"], tmp / f"{name}.vcm")
        progress(f"  {name} {label}: vcm {_bpvf(row['vcm']['bytes'], T, V):.3f} bpvf, "
                 f"SZ3 {_bpvf(row['sz3']['bytes'], T, V):.3f} (kept)")
    out.pop("lever_one_chunk", None)
    if out["bounds"]["1 %"]["vcm"]["breakdown"]["chunks"] > 1:
        one = _vcm(x, topo, out["bounds"]["1 %"]["max_error"], tmp / f"{name}.one.vcm", chunk_frames=T,
                   references="off")
        out["lever_one_chunk"] = {"bound": "1 %", "bytes": one["bytes"], "chunk_frames": T}
    if "prefix_bytes" in out.get("repeat", {}):
        lag = out["repeat"]["lag"]
        out["repeat"]["prefix_bytes"] = {
            label: _vcm(x[:lag], topo, out["bounds"][label]["max_error"], tmp / f"{name}.prefix.vcm")["bytes"]
            for label in BOUNDS}
    out["lossless"]["vcm"] = _with_intra(x, topo, 0.0, tmp / f"{name}.lossless.vcm")
    progress(f"  {name} lossless: vcm {_bpvf(out['lossless']['vcm']['bytes'], T, V):.2f} (others kept)")
    return out


# ---------------------------------------------------------------------------- report
def _lossless_best(s: dict) -> tuple[str, float] | None:
    cands = {k: v["bytes"] for k, v in s["lossless"].items() if k in ("fpzip", "pcodec")}
    return min(cands.items(), key=lambda kv: kv[1]) if cands else None


def summary_rows(result: dict) -> list[dict]:
    """One row per set: bpvf at each bound, the ratios the targets name, lossless."""
    rows = []
    for name, s in result["sets"].items():
        T, V = s["frames"], s["vertices"]
        row = {"set": name, "T": T, "V": V,
               "draco": _bpvf(s["draco11"]["bytes"], T, V)}
        for label in BOUNDS:
            b = s["bounds"][label]
            row[label] = (_bpvf(b["vcm"]["bytes"], T, V), _bpvf(b["sz3"]["bytes"], T, V), b["sz3"]["choice"])
        best = _lossless_best(s)
        row["lossless"] = (_bpvf(s["lossless"]["vcm"]["bytes"], T, V),
                           best and (best[0], _bpvf(best[1], T, V)))
        rows.append(row)
    return rows


#: What a zero symbol costs at least in the kernel's coder: its model's probability of a 0 stops
#: rising at 4065/4096 (12-bit models adapted by 1/32: docs/format.md 3.3.4).
ZERO_FLOOR_BITS = float(-np.log2(4065 / 4096))


def levers(s: dict, label: str) -> dict[str, float | None]:
    """Share of the vcm stream at ``label`` each lever would remove (render_tables' legend)."""
    k = s["bounds"][label]["vcm"]["breakdown"]
    T, V, cells = s["frames"], s["vertices"], s["cells"]
    out: dict[str, float | None] = {"T8": max(k["topology"] - cells, 0) / k["bytes"]}
    conn = s.get("draco_connectivity")
    out["TD"] = max(k["topology"] - conn, 0) / k["bytes"] if conn and s["cell_kind"] != "tetra" else None
    out["Z"] = ZERO_FLOOR_BITS * s["bounds"][label]["zero_share"] * (T - 1) * V * 3 / (8 * k["bytes"])
    out["I"] = None
    if label == "Draco-11" and conn and s["cell_kind"] != "tetra":
        draco_positions = s["draco11"]["bytes"] / T - conn
        out["I"] = max(k["intra_per_frame"] - draco_positions, 0) * k["chunks"] / k["bytes"]
    goal = TARGET_SZ3 * s["bounds"][label]["sz3"]["bytes"]
    rest = k["bytes"] - k["topology"]
    out["topology_budget"] = 8 * (goal - rest) / cells
    out["positions_factor"] = (goal - (k["bytes"] - k["intra"] - k["inter"])) / (k["intra"] + k["inter"])
    return out


def _loads(result: dict) -> str:
    per_set = sorted(float(s["load"]) for s in result["sets"].values() if "load" in s)
    return f"{per_set[0]:.1f}-{per_set[-1]:.1f} at the end of each set's run" if per_set else result["load"]


def _fmt_ratio(r: float, target: float) -> str:
    return f"**{r:.2f}**" if r > target else f"{r:.2f}"


def render_tables(result: dict) -> str:
    """rate-tables.md from rate.json: rates and ratios, lossless, breakdowns."""
    lines = [f"# Rate at three bounds and lossless, and where the bits go ({result['date']})", "",
             f"Machine: {result['machine']}; load average {_loads(result)}. Commit {result['commit']}. "
             "Reproduce: `nice -n 10 python benchmarks/bench_rate_breakdown.py"
             f"{' --quick' if result['quick'] else ''}`, then `--study` (read in docs/bench/rate.md).", ""]
    kept = sorted({s["baselines_from"] for s in result["sets"].values() if s.get("baselines_from")})
    if kept:
        lines += [f"vcm measured again (`--vcm-only`); Draco-11, SZ3 and the lossless codecs are the runs of "
                  f"{kept[0]}{' to ' + kept[-1] if len(kept) > 1 else ''} on the same frames "
                  "(their bytes do not depend on vcm).", ""]
    lines += ["## Rate (bpvf, whole sequence, every byte of each stream) and the ratios of issue 19", "",
             "Bold: a ratio over its target (x Draco-11 <= 0.33, x SZ3 <= 0.5, lossless <= 0.85).", "",
             "| set | T x V | Draco-11 | vcm @Draco-11 | x Draco-11 | x SZ3 | vcm @0.1 % | x SZ3 | vcm @1 % "
             "| x SZ3 | @1 % / @Draco-11 | lossless vcm | best of fpzip, pcodec | x best |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary_rows(result):
        cells = [r["set"], f"{r['T']} x {r['V']}", f"{r['draco']:.2f}"]
        for i, label in enumerate(BOUNDS):
            v, z, _ = r[label]
            cells.append(f"{v:.2f}")
            if i == 0:
                cells.append(_fmt_ratio(v / r["draco"], TARGET_DRACO))
            cells.append(_fmt_ratio(v / z, TARGET_SZ3))
        cells.append(f"{r['1 %'][0] / r['Draco-11'][0]:.2f}")
        lv, best = r["lossless"]
        cells += [f"{lv:.2f}", f"{best[1]:.2f} ({best[0]})" if best else "–",
                  _fmt_ratio(lv / best[1], TARGET_LOSSLESS) if best else "–"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [f"- {name}: {s['draco11']['note']}" for name, s in result["sets"].items()
              if "note" in s["draco11"]]
    lines += ["", "SZ3's best (bpvf, chosen layout and predictor) at each bound, and the bounds:", "",
              "| set | Draco-11 bound (% diag) | SZ3 | 0.1 % bound | SZ3 | 1 % bound | SZ3 |",
              "|---|---|---|---|---|---|---|"]
    for name, s in result["sets"].items():
        cells = [name]
        for label in BOUNDS:
            b = s["bounds"][label]
            bound = f"{b['max_error']:.3g}" + (f" ({b['pct']:.4f} %)" if label == "Draco-11" else "")
            cells += [bound,
                      f"{_bpvf(b['sz3']['bytes'], s['frames'], s['vertices']):.2f} ({b['sz3']['choice']})"]
        lines.append("| " + " | ".join(cells) + " |")
    names = sorted({k for s in result["sets"].values() for k in s["lossless"]} - {"vcm"})
    lines += ["", "## Lossless (bpvf, bit-exact float32; layout chosen in brackets)", "",
              "| set | vcm | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for name, s in result["sets"].items():
        L = s["lossless"]
        cells = [name, f"{_bpvf(L['vcm']['bytes'], s['frames'], s['vertices']):.2f}"]
        cells += [f"{_bpvf(L[n]['bytes'], s['frames'], s['vertices']):.2f} ({L[n]['choice']})"
                  if n in L else "–" for n in names]
        lines.append("| " + " | ".join(cells) + " |")
    notes = sorted({n for s in result["sets"].values() for n in s.get("notes", [])})
    lines += [""] + [f"- {n}" for n in notes]
    lines += ["", "## Where the bits go (share of the stream; bpvf of each part in brackets)", "",
              "Intra = the chunks' first frames (measured coded alone), inter = the other frames' data, "
              "chunk side = record heads and mode fields, header = fixed header + index + trailer. "
              "Zero share and H(Δq): the share of frame-to-frame differences of the grid indices (step 2E) "
              "that are 0, and their empirical entropy in bits per coordinate (a memoryless coder of plain "
              "temporal deltas). Draco-11 B/frame: Draco's whole frame (connectivity and positions); "
              "Draco conn. B: its frame at 1 quantisation bit (the connectivity, positions nearly free).", "",
              "| set | bound | bpvf | chunks | header | topology | chunk side | intra | inter | topology "
              "bits/cell | intra B/frame | Draco-11 B/frame | Draco conn. B | inter bits/coord | H(Δq) "
              "| zero share |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in result["sets"].items():
        T, V = s["frames"], s["vertices"]
        for label in (*BOUNDS, "lossless"):
            b = s["lossless"]["vcm"] if label == "lossless" else s["bounds"][label]["vcm"]
            k = b["breakdown"]
            shares = [f"{100 * k[p] / k['bytes']:.1f} % ({_bpvf(k[p], T, V):.3f})"
                      for p in ("header", "topology", "chunk side", "intra", "inter")]
            inter_values = max((T - k["chunks"]) * V * 3, 1)
            motion = ["", ""] if label == "lossless" else [
                f"{s['bounds'][label]['delta_entropy']:.3f}", f"{s['bounds'][label]['zero_share']:.3f}"]
            draco = f"{s['draco11']['bytes'] / T:.0f} | {s.get('draco_connectivity', '')}" \
                if label == "Draco-11" else " "
            lines.append(f"| {name} | {label} | {_bpvf(k['bytes'], T, V):.3f} | {k['chunks']} | "
                         + " | ".join(shares)
                         + f" | {8 * k['topology'] / s['cells']:.1f} | {k['intra_per_frame']:.0f} | {draco} | "
                         f"{8 * k['inter'] / inter_values:.3f} | " + " | ".join(motion) + " |")
    lines += ["", "## Lever measured: chunk length (change of the stream against the default 64 frames; "
              "one chunk at 1 %, 16, 32 and 128 frames from `--study`)", "",
              "| set | bound | default chunks | bpvf | one chunk | 16 frames | 32 frames | 128 frames |",
              "|---|---|---|---|---|---|---|---|"]
    for name, s in result["sets"].items():
        for label in BOUNDS if "lever_one_chunk" in s else ():  # else one chunk already
            b = s["bounds"][label]["vcm"]
            one = {"one": s["lever_one_chunk"]["bytes"], **s.get("chunk_sweep", {})} if label == "1 %" else {}
            sweep = {**s.get("chunk_sweep_all", {}).get(label, {}), **one}
            cells = [f"{100 * (sweep[c] / b['bytes'] - 1):+.1f} %" if c in sweep else "–"
                     for c in ("one", "16", "32", "128")]
            lines.append(f"| {name} | {label} | {b['breakdown']['chunks']} | "
                         f"{_bpvf(b['bytes'], s['frames'], s['vertices']):.3f} | " + " | ".join(cells) + " |")
    lines += ["", "## Levers: share of each stream a change would remove (estimates from the parts above)", "",
              "T8: the topology section at 8 bits per cell (issue 19's ceiling); TD: at Draco's connectivity "
              "bytes (triangle meshes); Z: the adaptive binary coder's floor on zeros (a zero costs at least "
              f"{ZERO_FLOOR_BITS:.4f} bits: the model's probability stops at 4065/4096), counted over the "
              "zero share of the frame-to-frame grid differences; I: intra frames at Draco-11's positions "
              "(its frame less its connectivity), Draco-11's bound only. To meet 0.5x SZ3: the topology "
              "section's budget in bits per cell with the rest as it is (negative: out of reach through the "
              "topology alone), and the factor the positions (intra + inter) need with the topology as it is.",
              "", "| set | bound | bpvf | x SZ3 | T8 | TD | Z | I | topology budget, bits/cell | positions x |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in result["sets"].items():
        for label in BOUNDS:
            lev = levers(s, label)
            k = s["bounds"][label]["vcm"]
            ratio = k["bytes"] / s["bounds"][label]["sz3"]["bytes"]
            cells = [f"{100 * lev[c]:.1f} %" if lev.get(c) is not None else "–" for c in ("T8", "TD", "Z", "I")]
            cells += [f"{lev['topology_budget']:.1f}", f"{lev['positions_factor']:.2f}"]
            lines.append(f"| {name} | {label} | {_bpvf(k['bytes'], s['frames'], s['vertices']):.3f} | "
                         f"{ratio:.2f} | " + " | ".join(cells) + " |")
    studied = {n: s for n, s in result["sets"].items() if "predictor_study" in s}
    if studied:
        lines += ["", "## Temporal predictors along trajectories (`--study`: zeroth-order entropy, bits per "
                  "coordinate, closed loop on the grid of step 2E, no spatial prediction)", "",
                  "| set | bound | order 1 | order 2 | interpolation | vcm inter bits/coord |",
                  "|---|---|---|---|---|---|"]
        for name, s in studied.items():
            for b in BOUNDS:
                st, k = s["predictor_study"][b], s["bounds"][b]["vcm"]["breakdown"]
                inter = 8 * k["inter"] / max((s["frames"] - k["chunks"]) * s["vertices"] * 3, 1)
                lines.append(f"| {name} | {b} | {st['order 1']:.3f} | {st['order 2']:.3f} | "
                             f"{st['interpolation']:.3f} | {inter:.3f} |")
    lines += ["", "## Replayed frames (a cycle): the lag with the most coordinates equal to frame t - lag", "",
              "| set | lag | equal share | "
              + " | ".join(f"frames lag.. at {b}: share of stream" for b in BOUNDS) + " |",
              "|---|---|---|---|---|---|"]
    for name, s in result["sets"].items():
        rep = s.get("repeat")
        if not rep or rep["equal_share"] < 0.05:
            continue
        cells = [name, str(rep["lag"]), f"{rep['equal_share']:.3f}"]
        for b in BOUNDS:
            whole = s["bounds"][b]["vcm"]["bytes"]
            pre = rep.get("prefix_bytes", {}).get(b)
            cells.append(f"{100 * (whole - pre) / whole:.1f} %" if pre else "")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(result: dict, img: Path) -> list[Path]:
    """rate-bpvf.png (bpvf against the bound per set) and rate-breakdown.png (stacked shares)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = result["sets"]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 6))
    cmap = plt.get_cmap("tab20")
    for i, (name, s) in enumerate(sets.items()):
        T, V = s["frames"], s["vertices"]
        pct = [s["bounds"][b]["pct"] for b in BOUNDS]
        rates = {c: [_bpvf(s["bounds"][b][c]["bytes"], T, V) for b in BOUNDS] for c in ("vcm", "sz3")}
        ax.plot(pct, rates["vcm"], "o-", color=cmap(i), label=name)
        ax.plot(pct, rates["sz3"], "x--", color=cmap(i), alpha=0.5)
        ax2.plot(pct, np.divide(rates["vcm"], rates["sz3"]), "o-", color=cmap(i), label=name)
    ax.set(xscale="log", yscale="log", xlabel="max error bound (% of bbox diagonal)", ylabel="bpvf",
           title="vcm (solid) and SZ3's best (dashed) against the bound")
    ax2.axhline(TARGET_SZ3, color="k", lw=1, ls=":")
    ax2.set(xscale="log", xlabel="max error bound (% of bbox diagonal)", ylabel="vcm / SZ3's best",
            title=f"vcm / SZ3's best (target <= {TARGET_SZ3})")
    for a in (ax, ax2):
        a.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7, ncol=2)
    paths = [img / "rate-bpvf.png"]
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    labels, parts = [], {p: [] for p in PARTS if p != "model"}
    for name, s in sets.items():
        for b in (*BOUNDS, "lossless"):
            k = (s["lossless"]["vcm"] if b == "lossless" else s["bounds"][b]["vcm"])["breakdown"]
            labels.append(f"{name} {b}")
            for p in parts:
                parts[p].append(100 * k[p] / k["bytes"])
    fig, ax = plt.subplots(figsize=(9, 0.22 * len(labels) + 1.5))
    left = np.zeros(len(labels))
    for p, vals in parts.items():
        ax.barh(labels, vals, left=left, label=p)
        left += np.asarray(vals)
    ax.invert_yaxis()
    ax.set(xlabel="share of the stream (%)", xlim=(0, 100), title="Where the bits go (vcm, no model)")
    ax.tick_params(axis="y", labelsize=6)
    ax.legend(fontsize=7, loc="lower right")
    paths.append(img / "rate-breakdown.png")
    fig.tight_layout()
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", default=None, choices=list(SETS), help="default: all 13")
    ap.add_argument("--quick", action="store_true", help="one SZ3 candidate, one lossless layout")
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench"))
    ap.add_argument("--img", default=str(ROOT / "docs" / "img"))
    ap.add_argument("--render", action="store_true", help="tables and plots from rate.json, no runs")
    ap.add_argument("--study", action="store_true",
                    help="only add the temporal predictor study (predictor_study) of --sets to rate.json")
    ap.add_argument("--vcm-only", action="store_true",
                    help="measure vcm again; keep each set's baselines (Draco, SZ3, lossless codecs) "
                    "from rate.json")
    ap.add_argument("--commit", default=None, help="the commit measured (default: this checkout's HEAD), "
                    "e.g. when vcm is imported from a snapshot of it")
    ap.add_argument("--warp", action="store_true",
                    help="vcm's bounded streams also try warp chunks (vcm compress --warp)")
    args = ap.parse_args(argv)
    global WARP
    WARP = args.warp
    out, img = Path(args.out), Path(args.img)
    js = out / "rate.json"
    result = json.loads(js.read_text()) if js.exists() else {"sets": {}}
    if args.study:
        for name in args.sets or list(SETS):
            seq = _read(name)
            x, s = np.ascontiguousarray(seq.positions, np.float32), result["sets"][name]
            s["predictor_study"] = {b: predictor_study(x, s["bounds"][b]["max_error"]) for b in BOUNDS}
            sweep = s.setdefault("chunk_sweep_all", {"1 %": s["chunk_sweep"]} if "chunk_sweep" in s else {})
            with tempfile.TemporaryDirectory() as tmp:
                for b in (b for b in BOUNDS if b not in sweep):
                    sweep[b] = {str(c): _vcm(x, seq.topology, s["bounds"][b]["max_error"], Path(tmp) / "c.vcm",
                                             chunk_frames=c)["bytes"] for c in (16, 32, 128) if c < len(x)}
            print(name, s["predictor_study"], sweep, flush=True)
        with atomic_write(js, "w") as f:
            json.dump(result, f, indent=1)
    elif not args.render:
        load0 = os.getloadavg()[0]
        with tempfile.TemporaryDirectory() as tmp:
            for name in args.sets or list(SETS):
                if not (DATA / name).exists():
                    print(f"skip {name}: {DATA / name} not found", file=sys.stderr)
                    continue
                t0 = time.perf_counter()
                old = result["sets"].get(name) if args.vcm_only else None
                if args.vcm_only and old is None:
                    print(f"skip {name}: no earlier result to keep the baselines of", file=sys.stderr)
                    continue
                result["sets"][name] = measure_set(name, args.quick, Path(tmp), old=old)
                result["sets"][name].update(seconds=time.perf_counter() - t0, date=timestamp(),
                                            load=f"{os.getloadavg()[0]:.1f}")
                print(f"{name}: {time.perf_counter() - t0:.0f} s (load {os.getloadavg()[0]:.1f})", flush=True)
        result["sets"] = {n: result["sets"][n] for n in SETS if n in result["sets"]}
        result.update(date=timestamp(), machine=machine_description(), commit=args.commit or _commit(),
                      quick=args.quick, warp=args.warp,
                      load=f"{load0:.1f} at start, {os.getloadavg()[0]:.1f} at end")
        with atomic_write(js, "w") as f:
            json.dump(result, f, indent=1)
    if not result["sets"]:
        print("no sets measured", file=sys.stderr)
        return 1
    with atomic_write(out / "rate-tables.md", "w") as f:
        f.write(render_tables(result))
    for p in plot(result, img):
        print(f"wrote {p}")
    print(f"wrote {js} and {out / 'rate-tables.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
