"""Rate–distortion benchmark: every codec on identical frames, one table, one plot.

A codec is any object with ``name``, ``fit(train)``, ``compress(positions) -> bytes``,
``decompress(bytes) -> positions`` (input vertex order) and ``side_bytes`` (model/basis cost,
amortised in the table over 1,000 frames). :class:`AutoencoderCodec` wraps ``encode`` /
``decode`` callables (a trained model) in the same interface, through the real ``.vcm`` codec.

Errors: ``mean`` is the mean per-vertex Euclidean distance, ``max`` the largest absolute
coordinate difference, both also in % of the test frames' bounding-box diagonal.
"""

from __future__ import annotations

import datetime
import io
import json
import platform
import time
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vcm.formats.atomic import atomic_write
from vcm.formats.topology import Topology

AMORTISE_FRAMES = 1000


@dataclass
class Row:
    """One codec at one setting on one test set."""

    dataset: str
    codec: str
    setting: str
    frames: int
    vertices: int
    bytes: int
    side_bytes: int
    bpvf: float
    bpvf_amortised: float
    mean_error: float
    max_error: float
    mean_error_pct: float
    max_error_pct: float
    encode_fps: float
    decode_fps: float
    peak_mem_mb: float
    note: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


class AutoencoderCodec:
    """A trained autoencoder (or any encode/decode pair) as a benchmark codec.

    Args:
        encode / decode: numpy callables ``[n,V,3] -> [n,L,C]`` and back.
        latent_shape: (L, C).
        side_bytes: decoder model size (e.g. ``len(bundle.decoder_only_bytes())``).
        name: label in tables and plots.
        model_hash / topology_hash: 32-byte digests written to the stream header.
        **target: ``step``, ``mean_error``, ``rate`` and/or ``max_error`` for ``compress``.
    """

    def __init__(
        self,
        encode: Callable,
        decode: Callable,
        latent_shape: tuple[int, int],
        side_bytes: int,
        name: str = "Autoencoder",
        *,
        model_hash: bytes = bytes(32),
        topology_hash: bytes = bytes(32),
        temporal: str = "auto",
        **target,
    ) -> None:
        self.encode, self.decode, self.latent_shape = encode, decode, tuple(latent_shape)
        self.side_bytes, self.name = int(side_bytes), name
        self.model_hash, self.topology_hash, self.temporal = model_hash, topology_hash, temporal
        self.target = target
        self.last_report = None

    def fit(self, train: np.ndarray) -> AutoencoderCodec:
        return self

    def compress(self, positions: np.ndarray) -> bytes:
        from vcm.codec import CodecParams, compress
        from vcm.codec.model import CallableModel

        buf = io.BytesIO()
        model = CallableModel(self.encode, self.decode, self.latent_shape, self.model_hash,
                              self.topology_hash, n_vertices=positions.shape[1])
        params = CodecParams(temporal=self.temporal, spatial=False, **self.target)
        self.last_report = compress(positions, model, buf, params)
        return buf.getvalue()

    def decompress(self, data: bytes) -> np.ndarray:
        from vcm.codec import open_stream

        return open_stream(data).read(self.decode)


def _setting(codec) -> str:
    parts = []
    for attr, label in (("bits", "bits"), ("k", "K")):
        if getattr(codec, attr, None) is not None:
            parts.append(f"{label}={getattr(codec, attr)}")
    target = dict(getattr(codec, "target", {}) or {})
    for attr in ("step", "mean_error", "rate", "max_error"):
        v = getattr(codec, attr, None) if attr not in target else target[attr]
        if v is not None:
            parts.append(f"{attr}={v:g}")
    if getattr(codec, "last_choice", ""):  # e.g. the layout/predictor an HPC codec picked
        parts.append(codec.last_choice)
    return " ".join(parts)


def run_bench(
    test_positions: np.ndarray,
    train_positions: np.ndarray | None,
    topology: Topology | None,
    codecs: Sequence,
    *,
    dataset: str = "",
    progress: Callable[[str], None] | None = None,
    amortise_frames: int = AMORTISE_FRAMES,
) -> list[Row]:
    """Fit (on ``train_positions``), compress and decompress ``test_positions`` per codec.

    ``topology`` is informational here (codecs that need faces take them at construction).
    ``bpvf_amortised`` counts each codec's side bytes once over ``amortise_frames`` frames.
    Encode/decode speeds are wall-clock frames/s on this machine; peak memory is the Python
    heap peak (tracemalloc: numpy buffers included, native library allocations not).
    """
    del topology
    x = np.asarray(test_positions, np.float32)
    T, V, _ = x.shape
    diag = float(np.linalg.norm(x.max(axis=(0, 1)).astype(np.float64) - x.min(axis=(0, 1)))) or 1.0
    rows = []
    for codec in codecs:
        if train_positions is not None and hasattr(codec, "fit"):
            codec.fit(np.asarray(train_positions, np.float32))
        tracemalloc.start()
        t0 = time.perf_counter()
        data = codec.compress(x)
        t1 = time.perf_counter()
        out = np.asarray(codec.decompress(data), np.float64)
        t2 = time.perf_counter()
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        ok = ~np.isnan(out).any(axis=-1)
        d = out - x
        mean = float(np.linalg.norm(d, axis=-1)[ok].mean())
        mx = float(np.abs(d[ok]).max())
        side = int(getattr(codec, "side_bytes", 0))
        note = "" if ok.all() else f"{int((~ok).sum())} vertex-frames dropped"
        row = Row(
            dataset=dataset,
            codec=codec.name,
            setting=_setting(codec),
            frames=T,
            vertices=V,
            bytes=len(data),
            side_bytes=side,
            bpvf=8.0 * len(data) / (T * V),
            bpvf_amortised=8.0 * (len(data) + side * T / amortise_frames) / (T * V),
            mean_error=mean,
            max_error=mx,
            mean_error_pct=100 * mean / diag,
            max_error_pct=100 * mx / diag,
            encode_fps=T / max(t1 - t0, 1e-9),
            decode_fps=T / max(t2 - t1, 1e-9),
            peak_mem_mb=peak / 2**20,
            note=note,
        )
        rows.append(row)
        if progress:
            progress(f"{row.codec} {row.setting}: {row.bpvf:.3f} bpvf, {row.mean_error_pct:.4f} %")
    return rows


def markdown_table(rows: Sequence[Row], amortise_frames: int = AMORTISE_FRAMES) -> str:
    """GitHub markdown table of rows (rates in bpvf, errors in data units and %)."""
    head = (
        f"| codec | setting | bpvf | bpvf (side/{amortise_frames:,d} fr) | mean err | mean % | max err | max % "
        "| enc fr/s | dec fr/s | peak MB | note |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(
            f"| {r.codec} | {r.setting} | {r.bpvf:.3f} | {r.bpvf_amortised:.3f} | "
            f"{r.mean_error:.3g} | {r.mean_error_pct:.4f} | {r.max_error:.3g} | "
            f"{r.max_error_pct:.4f} | {r.encode_fps:.1f} | {r.decode_fps:.1f} | "
            f"{r.peak_mem_mb:.0f} | {r.note} |"
        )
    return "\n".join(lines) + "\n"


def plot_rd(rows: Sequence[Row], png_path: str | Path, title: str = "",
            amortise_frames: int | None = None, error_range: tuple[float, float] | None = None) -> None:
    """Rate–distortion plot: bpvf (log x) against mean error % of the bbox diagonal, one curve
    per codec. ``amortise_frames``: x is ``bpvf_amortised`` (side bytes counted once over that
    many frames; the rows must have been measured with it), else the stream alone.
    ``error_range``: only points with a mean error (%) inside it, and that y range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = error_range or (0.0, float("inf"))
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=120)
    markers = "osD^v<>pX*h"
    for i, name in enumerate(dict.fromkeys(r.codec for r in rows)):
        pts = sorted((r.bpvf_amortised if amortise_frames else r.bpvf, r.mean_error_pct) for r in rows
                     if r.codec == name and lo <= r.mean_error_pct <= hi)
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=markers[i % len(markers)], ms=4,
                    label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    if error_range:
        ax.set_ylim(error_range[0] * 0.8, error_range[1] * 1.25)
    ax.set_xlabel(f"bits per vertex per frame (model, basis, mesh: once per {amortise_frames:,d} frames)"
                  if amortise_frames else "bits per vertex per frame (stream only)")
    ax.set_ylabel("mean error (% of bbox diagonal)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    with atomic_write(png_path) as f:
        fig.savefig(f, format="png")
    plt.close(fig)


def timestamp() -> str:
    """Current UTC date and time as written in benchmark reports."""
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")


def machine_description() -> str:
    import os

    return f"{platform.node()} ({platform.machine()}, {os.cpu_count()} CPUs, {platform.python_version()})"


def _digest(h: bytes | str) -> bytes:
    return bytes.fromhex(h) if isinstance(h, str) else bytes(h)


def draco_matched_max_error(test: np.ndarray, bits: int) -> float:
    """Max coordinate error of Draco at ``bits`` on these frames (half a quantisation cell).

    Draco quantises each coordinate on a grid over the largest bbox extent; the error-bounded
    rows use this bound so they are compared with Draco at equal max error.
    """
    extent = float((test.max(axis=(0, 1)) - test.min(axis=(0, 1))).max())
    return 0.5 * extent / ((1 << bits) - 1)


def draco_frame_max_error(test: np.ndarray, bits: int) -> float:
    """Draco's own per-coordinate max error bound at ``bits`` on these frames.

    Draco quantises each frame on its own grid (the frame's largest bbox extent split into
    ``2^bits - 1`` steps), so its error is at most half the largest frame's step: tighter
    than :func:`draco_matched_max_error` (whole-sequence extent) when the object travels.
    """
    x = np.asarray(test, np.float64)
    extent = float((x.max(axis=1) - x.min(axis=1)).max())
    return 0.5 * extent / ((1 << bits) - 1)


def delta_bits_for(test: np.ndarray, max_error: float) -> int:
    """Fewest :class:`DeltaCodec` bits whose grid (bounding cube) keeps errors <= ``max_error``."""
    x = np.asarray(test, np.float64)
    extent = float((x.max(axis=(0, 1)) - x.min(axis=(0, 1))).max())
    return next((b for b in range(1, 31) if 0.5 * extent / ((1 << b) - 1) <= max_error), 30)


def hpc_codecs(max_error: float, notes: list[str] | None = None, calibrated: bool = False) -> list:
    """SZ3 and ZFP at per-coordinate max error ``max_error`` (those installed; a message for
    each missing one goes to ``notes``). ``calibrated`` adds ZFP with its tolerance raised
    while the bound still holds."""
    from vcm.codec import hpc_baselines as hpc

    absent = hpc.missing()
    if notes is not None:
        notes.extend(absent.values())
    out: list = []
    if "SZ3" not in absent:
        out.append(hpc.SZ3Codec(max_error))
    if "ZFP" not in absent:
        out.append(hpc.ZFPCodec(max_error))
        if calibrated:
            out.append(hpc.ZFPCodec(max_error, calibrate=True))
    return out


def bound_matched_codecs(topology: Topology, test: np.ndarray, bits: int = 11,
                         notes: list[str] | None = None, pca_k: int | None = 32,
                         train: np.ndarray | None = None) -> list:
    """Every baseline at Draco-``bits``'s per-coordinate max error on ``test`` (issue 11):
    Draco both modes, SZ3, ZFP (plain and calibrated), temporal delta at the coarsest grid
    within the bound (and at ``bits``, Draco's grid), PCA K + max-error fitted on ``train``
    (held-out) or, without it, on ``test`` itself (in-sample; basis cost in ``side_bytes``).
    Add a codec here with one line.
    """
    from vcm.codec.delta import DeltaCodec
    from vcm.codec.draco import DracoCodec
    from vcm.codec.model import CallableModel
    from vcm.codec.pca import PCAModel
    from vcm.codec.stream_codec import StreamCodec

    bound = draco_frame_max_error(test, bits)
    delta_bits = delta_bits_for(test, bound)
    out: list = [DracoCodec.for_topology(topology, bits=bits),
                 DracoCodec.for_topology(topology, bits=bits, preserve_order=True)]
    out += hpc_codecs(bound, notes, calibrated=True)
    out += [DeltaCodec(b) for b in sorted({bits, delta_bits})]
    out.append(StreamCodec(topology, bound))  # vcm's default: no model, self-contained
    if pca_k:
        fit_on = test if train is None else train
        pca = PCAModel.fit(fit_on, min(pca_k, len(fit_on) - 1))
        label = "in-sample" if train is None else "held-out"
        out.append(AutoencoderCodec(pca.encode, pca.decode, pca.latent_shape, pca.side_bytes,
                                    f"PCA K={pca.k} + max-error ({label})", max_error=bound))
        model = CallableModel(pca.encode, pca.decode, pca.latent_shape, pca.model_hash,
                              topology.hash_bytes(), size_bytes=pca.side_bytes)
        out.append(StreamCodec(topology, bound, model, f"vcm + PCA K={pca.k} model (-m, {label})"))
    return out


def standard_codecs(topology: Topology, train: np.ndarray, test: np.ndarray, model=None,
                    quick: bool = False, model_name: str = "vcm AE",
                    notes: list[str] | None = None) -> list:
    """The comparison every result is shown against: Draco (both modes), temporal delta,
    PCA, PCA + error-bounded residuals, SZ3 and ZFP at Draco-11's per-coordinate max error
    (when ``pysz`` / ``zfpy`` are installed; else a message in ``notes``), and the
    autoencoder when ``model`` is given.

    ``model`` is any object with ``encode``, ``decode``, ``latent_shape``,
    ``decoder_only_bytes()``, ``decoder_hash`` and ``topology_hash`` (a loaded model bundle).
    """
    from vcm.codec.delta import DeltaCodec
    from vcm.codec.draco import DracoCodec
    from vcm.codec.model import CallableModel
    from vcm.codec.pca import PCACodec, PCAModel
    from vcm.codec.stream_codec import StreamCodec

    # 2-5 bits extend the Draco curve down to the error range of an autoencoder trained on a
    # CPU budget (a few % of the bbox diagonal), so rates are compared at equal mean error by
    # interpolation rather than extrapolation.
    bits = (8, 11) if quick else (2, 3, 4, 5, 6, 8, 10, 11, 12, 14, 16)
    out: list = [DracoCodec.for_topology(topology, bits=b) for b in bits]
    out += [DracoCodec.for_topology(topology, bits=b, preserve_order=True)
            for b in ((11,) if quick else (8, 11, 14))]
    out += [DeltaCodec(b) for b in ((8, 11) if quick else (4, 6, 8, 10, 11, 12, 14))]
    out += [PCACodec(k) for k in ((16,) if quick else (4, 8, 16, 32, 64)) if k < len(train)]
    pca = PCAModel.fit(train, min(32, len(train) - 1))
    for b in (8, 11):
        out.append(AutoencoderCodec(pca.encode, pca.decode, pca.latent_shape, pca.side_bytes,
                                    f"PCA K={pca.k} + max-error",
                                    max_error=draco_matched_max_error(test, b)))
    out += hpc_codecs(draco_frame_max_error(test, 11), notes)
    # vcm's default stream (no model), at Draco's per-frame bounds of 8 and 11 bits.
    out += [StreamCodec(topology, draco_frame_max_error(test, b), name="vcm (no model)")
            for b in ((11,) if quick else (8, 11, 14))]
    if model is not None:
        floor = float(np.linalg.norm(model.decode(model.encode(test)) - test, axis=-1).mean())
        side = len(model.decoder_only_bytes())
        hashes = {"model_hash": _digest(model.decoder_hash),
                  "topology_hash": _digest(model.topology_hash)}
        for f in ((1.1, 2.0) if quick else (1.05, 1.2, 1.5, 2.0, 3.0)):
            out.append(AutoencoderCodec(model.encode, model.decode, model.latent_shape, side,
                                        model_name, mean_error=floor * f, **hashes))
        # The model as `vcm compress -m` uses it: per chunk latents + spatio-temporal residual
        # or the residual alone, whichever is smaller.
        latent_model = CallableModel(model.encode, model.decode, model.latent_shape,
                                     hashes["model_hash"], hashes["topology_hash"], size_bytes=side)
        for b in (8, 11):
            out.append(StreamCodec(topology, draco_frame_max_error(test, b), latent_model,
                                   f"{model_name} + max-error"))
    return out


#: Mean errors (% of the test frames' bbox diagonal) the rate-distortion curves aim at, and
#: the range a curve's points are drawn in (a bounded coder lands a little under its aim).
RD_ERRORS_PCT = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
RD_ERRORS_QUICK = (0.02, 0.2, 2.0)
RD_PLOT_RANGE = (0.008, 2.5)
#: Mean error / per-coordinate bound of the error-bounded coders (0.92-0.99 measured on the
#: shared sets, docs/preview.md): bounds of aim / this put their points near the aims.
BOUND_MEAN_RATIO = 0.95
#: ZFP's tolerance over the bounded coders' on the curves: ZFP's mean error is 1/40-1/50 of
#: its tolerance (measured on the demo cloth), so the same tolerances would leave the range.
ZFP_MEAN_RATIO = 40.0


def _latent_model(model, side: int):
    from vcm.codec.model import CallableModel

    return CallableModel(model.encode, model.decode, model.latent_shape, _digest(model.decoder_hash),
                         _digest(model.topology_hash), size_bytes=side)


def rd_codecs(topology: Topology, train: np.ndarray, test: np.ndarray, model=None, pca_model=None,
              quick: bool = False, notes: list[str] | None = None, model_name: str = "vcm + AE") -> list:
    """Every codec at settings whose mean errors span :data:`RD_ERRORS_PCT` on ``test``: vcm
    without a model, vcm + ``pca_model`` (a PCA bundle fitted on ``train``) and vcm + ``model``
    (with the bounded residual, and latents alone) at bounds aimed at those errors, Draco per
    frame (4-15 bits), SZ3 at the same bounds, ZFP at :data:`ZFP_MEAN_RATIO` times them, PCA
    alone (K 2-64) and temporal delta coding (6-16 bits). Those not installed are left out
    with a message in ``notes``. Models are objects with ``encode``, ``decode``,
    ``latent_shape``, ``decoder_only_bytes()``, ``decoder_hash``, ``topology_hash``.
    """
    import importlib.util

    from vcm.codec.delta import DeltaCodec
    from vcm.codec.pca import PCACodec
    from vcm.codec.stream_codec import StreamCodec

    notes = [] if notes is None else notes
    x = np.asarray(test, np.float64)
    diag = float(np.linalg.norm(x.max(axis=(0, 1)) - x.min(axis=(0, 1)))) or 1.0
    aims = [diag * e / 100 for e in (RD_ERRORS_QUICK if quick else RD_ERRORS_PCT)]
    bounds = [a / BOUND_MEAN_RATIO for a in aims]
    out: list = [StreamCodec(topology, b, name=MODEL_FREE_VCM) for b in bounds]
    if pca_model is not None:
        lm = _latent_model(pca_model, len(pca_model.decoder_only_bytes()))
        out += [StreamCodec(topology, b, lm, f"vcm + PCA K={pca_model.latent_shape[-1]}") for b in bounds]
    if model is not None:
        side = len(model.decoder_only_bytes())
        lm = _latent_model(model, side)
        out += [StreamCodec(topology, b, lm, f"{model_name} + residual") for b in bounds]
        floor = float(np.linalg.norm(model.decode(model.encode(test)) - test, axis=-1).mean())
        hashes = {"model_hash": lm.model_hash, "topology_hash": lm.topology_hash}
        out += [AutoencoderCodec(model.encode, model.decode, model.latent_shape, side, f"{model_name} latents",
                                 mean_error=a, **hashes) for a in aims if a > 1.05 * floor]
    if importlib.util.find_spec("DracoPy") is None:
        notes.append("Draco skipped: DracoPy not installed")
    else:
        from vcm.codec.draco import DracoCodec

        for b in (6, 10, 14) if quick else range(4, 16):
            out.append(DracoCodec.for_topology(topology, bits=b))
            out[-1].name = "Draco (per frame)"
    from vcm.codec import hpc_baselines as hpc

    absent = hpc.missing()
    notes.extend(absent.values())
    if "SZ3" not in absent:
        out += [hpc.SZ3Codec(b) for b in bounds]
    if "ZFP" not in absent:  # its mean error is 1/40-1/50 of its tolerance on the shared sets
        out += [hpc.ZFPCodec(b * ZFP_MEAN_RATIO) for b in bounds]
    out += [PCACodec(k) for k in ((4, 16) if quick else (2, 4, 8, 16, 32, 64)) if k < len(train)]
    out += [DeltaCodec(b) for b in ((8, 12) if quick else (6, 8, 10, 12, 14, 16))]
    return out


#: Codecs that store positions only: on the curves they pay for the mesh as side bytes.
POSITIONS_ONLY = ("Delta", "SZ3", "ZFP", "PCA")
MODEL_FREE_VCM = "vcm (no model)"


def count_mesh_once(rows: Sequence[Row], mesh_bytes: int, amortise_frames: int) -> None:
    """Count the mesh (``mesh_bytes``: vcm's topology section) once per topology, in place:
    moved from the model-free vcm stream's bytes to its side bytes, added to the side bytes
    of :data:`POSITIONS_ONLY` codecs; rates recomputed over ``amortise_frames``."""
    for r in rows:
        if r.codec == MODEL_FREE_VCM:
            r.bytes -= mesh_bytes
        elif r.codec not in POSITIONS_ONLY:
            continue
        r.side_bytes += mesh_bytes
        r.note = (r.note + "; " if r.note else "") + "mesh in side bytes"
        n = r.frames * r.vertices
        r.bpvf = 8.0 * r.bytes / n
        r.bpvf_amortised = 8.0 * (r.bytes + r.side_bytes * r.frames / amortise_frames) / n


def split_frames(positions: np.ndarray, test_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """First ``1 - test_fraction`` of frames to fit on, the rest as unseen test frames."""
    n = len(positions)
    n_train = min(max(1, int(round((1 - test_fraction) * n))), n - 1)
    return positions[:n_train], positions[n_train:]


def write_report(rows: Sequence[Row], prefix: str | Path, title: str, description: str,
                 amortise_frames: int = AMORTISE_FRAMES, curves: bool = False,
                 mesh_bytes: int | None = None) -> str:
    """Write ``prefix.md`` (dated table), ``prefix.png`` (rate–distortion) and ``prefix.json``
    (the rows, full precision, for analysis); return the md. ``curves``: the plot's rates count
    side bytes once over ``amortise_frames`` and its errors span :data:`RD_PLOT_RANGE`."""
    prefix = Path(prefix)
    stamp = timestamp()
    md = (f"# Codec benchmark: {title}\n\n{stamp} on {machine_description()}. {description} "
          "bpvf = 8 x bytes / (frames x vertices); mean error = mean per-vertex Euclidean "
          "distance, max = largest coordinate error; % of the test frames' bbox diagonal. "
          f"Side bytes (PCA basis, model decoder) counted once over {amortise_frames:,d} frames in the "
          f"second rate column.\n\n{markdown_table(rows, amortise_frames)}\n"
          f"![rate-distortion]({prefix.name}.png)\n")
    with atomic_write(prefix.with_name(prefix.name + ".md"), "w") as f:
        f.write(md)
    plot_rd(rows, prefix.with_name(prefix.name + ".png"), title=title,
            amortise_frames=amortise_frames if curves else None, error_range=RD_PLOT_RANGE if curves else None)
    with atomic_write(prefix.with_name(prefix.name + ".json"), "w") as f:
        json.dump({"title": title, "date": stamp, "machine": machine_description(), "description": description,
                   "amortise_frames": amortise_frames, "mesh_counted_once": mesh_bytes,
                   "rows": [r.as_dict() for r in rows]}, f, indent=1)
    return md


def bench_sequence(positions: np.ndarray, topology: Topology, model=None, *,
                   test_fraction: float = 0.2, output_prefix: str | Path = "bench",
                   quick: bool = False, title: str = "", progress=None, curves: bool = False,
                   frames_per_topology: int | None = None, pca_model=None) -> str:
    """The whole benchmark on one sequence: split, run every standard codec, write the report.

    ``curves``: the rate-distortion curves instead (:func:`rd_codecs`, ``pca_model`` fitted on
    the training frames by the caller), side bytes counted once over ``frames_per_topology``
    frames (default: the sequence's own count)."""
    positions = np.asarray(positions, np.float32)
    if len(positions) < 2:
        from vcm.errors import InputError

        raise InputError("benchmarking needs at least 2 frames (fit and test)")
    train, test = split_frames(positions, test_fraction)
    notes: list[str] = []
    amortise = AMORTISE_FRAMES
    if curves:
        amortise = int(frames_per_topology or len(positions))
        codecs = rd_codecs(topology, train, test, model, pca_model, quick, notes=notes)
    else:
        codecs = standard_codecs(topology, train, test, model, quick, notes=notes)
    for note in notes:
        if progress:
            progress(note)
    rows = run_bench(test, train, topology, codecs, dataset=title, progress=progress, amortise_frames=amortise)
    if curves:
        from vcm.codec.topology_section import encode_topology

        mesh = len(encode_topology(topology))
        count_mesh_once(rows, mesh, amortise)
    desc = (f"Test: last {len(test)} of {len(positions)} frames ({positions.shape[1]} vertices, "
            f"{topology.kind.value}); PCA fitted on the first {len(train)}. SZ3 and ZFP rows: "
            + ("per-coordinate max error in the setting column" if curves else
               f"per-coordinate max error = Draco-11's ({draco_frame_max_error(test, 11):.4g})")
            + ", best layout (and SZ3 predictor) in the setting column.")
    desc += "".join(f" {n}." for n in notes)
    if model is not None:
        desc += (" The autoencoder rows use the given model as it was trained: they are "
                 "unseen-frame figures only if its training frames excluded the test frames.")
    if curves:
        desc += (f" The mesh is a per-topology cost like a model: vcm's topology section ({mesh:,d} B) is "
                 "moved from the model-free stream's bytes to its side bytes and added to the side bytes of "
                 "the codecs that store positions only (Delta, SZ3, ZFP, PCA); a model or basis bundle holds "
                 "the cells already, Draco holds the mesh in every frame.")
        desc += (f" Curves: each codec swept over mean errors of {RD_ERRORS_PCT[0]:g}-{RD_ERRORS_PCT[-1]:g} % "
                 f"(plotted {RD_PLOT_RANGE[0]:g}-{RD_PLOT_RANGE[1]:g} %), rates with the model / basis / mesh "
                 f"counted once over {amortise:,d} frames of this topology.")
    return write_report(rows, output_prefix, title or "sequence", desc, amortise, curves,
                        mesh_bytes=mesh if curves else None)
