"""Which model a topology's frames should be coded with: none, PCA or the autoencoder.

Part of the pipeline layer (like :mod:`vcm.pipeline`): it composes :mod:`vcm.models` (PCA fit,
autoencoder training) and :mod:`vcm.codec` (trial coding, stream reading) so that callers
(``vcm archive``; later ``vcm compress --model-kind auto``) import neither.

The question is answered with **self-contained totals**: over all the frames of a topology that
will be coded (possibly many caches), the bytes of the streams plus the bytes of the model,
stored once. The measured starting point is a real stream without a model (in the archive,
that of the largest cache, which is kept when no model wins):

- ``none``: that stream's chunk payload per frame scaled to every cache's frame count, plus
  each stream's fixed part (header, topology section, index);
- a model: its decoder bytes once, plus the same payload scaled by the ratio of one trial chunk
  (:data:`TRIAL_FRAMES` frames from the middle of that cache) coded with the model to the same
  chunk coded without, with each stream's fixed part less the topology section (the model
  carries the mesh);
- before anything is fitted, a **floor** on the model's bytes (what any PCA bundle, resp. any
  compact autoencoder decoder, of this mesh must hold) against the most it could save (the
  whole estimated payload plus the topology sections) decides whether fitting can pay at all,
  so small topologies never pay for a fit, and the autoencoder is trained only where it can.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vcm.codec import CodecParams, compress, open_stream
from vcm.errors import InputError, VcmError
from vcm.formats import MeshSequence, Topology
from vcm.pipeline import BundleModel

#: ``model_kind`` values: decide by estimate, or force one.
MODEL_KINDS = ("auto", "none", "pca", "ae")
#: PCA sizes tried in this order, until one more no longer lowers the estimated total.
PCA_COMPONENTS = (8, 16, 32)
#: Frames a PCA basis is fitted on at most (spread evenly over the topology's caches): enough
#: for 32 components, and the SVD's cost grows with their square.
PCA_FIT_FRAMES = 64
#: ... and float32 bytes of them at most (64 frames of 1.2M vertices are 0.9 GB, several GB in
#: the SVD), never fewer than :data:`PCA_FIT_MIN_FRAMES` frames.
PCA_FIT_BUDGET_BYTES = 256 << 20
PCA_FIT_MIN_FRAMES = 8
#: Frames of the trial chunk a candidate model is coded on (with the codec's step search, once
#: per candidate step: the main cost of trying a model), and without a model for the ratio.
TRIAL_FRAMES = 16
#: ... and float32 bytes of them at most (at least 2 frames): 4 frames at 1.2M vertices.
TRIAL_BUDGET_BYTES = 64 << 20
#: Frames of the trial the latent step is searched on (then used for the trial and for every
#: cache of the topology), and float32 values of them at most (at least one frame; the search
#: codes them about 13 times).
STEP_SEARCH_FRAMES = 4
STEP_SEARCH_BUDGET_VALUES = 1 << 23


def fit_frames(n_vertices: int) -> int:
    """Frames a PCA basis of this mesh is fitted on at most: :data:`PCA_FIT_FRAMES` within
    :data:`PCA_FIT_BUDGET_BYTES` of float32 (not under :data:`PCA_FIT_MIN_FRAMES`)."""
    return int(min(PCA_FIT_FRAMES, max(PCA_FIT_MIN_FRAMES, PCA_FIT_BUDGET_BYTES // (12 * max(n_vertices, 1)))))


def trial_frames(n_frames: int, n_vertices: int) -> int:
    """Frames of the trial chunk: :data:`TRIAL_FRAMES` within :data:`TRIAL_BUDGET_BYTES` of
    float32 (at least 2), at most the cache's."""
    cap = max(2, TRIAL_BUDGET_BYTES // (12 * max(n_vertices, 1)))
    return int(max(0, min(TRIAL_FRAMES, cap, n_frames)))
#: Floor on the bytes a 12-bit zlib-coded PCA basis value costs (measured 1.2-1.5 bytes on the
#: shared sets; the floor errs on the side of trying a fit).
PCA_BYTES_PER_VALUE_FLOOR = 0.5
#: The autoencoder is trained only where an optimistic total beats the best so far: its
#: compact (8-bit) decoder at AE_DECODER_BYTES_PER_FRAME_VALUE bytes per training frame (at
#: most AE_DECODER_FRAMES_CAP of them) per vertex coordinate, never below
#: AE_DECODER_FLOOR_BYTES, and streams at AE_STREAM_RATIO_FLOOR of the model-free payload. The
#: decoder grows with the frames it is trained on (its linear path holds their PCA basis).
#: Measured heuristics, set below what was measured (docs/archive.md): 0.24 (horse-gallop, 48
#: frames), 0.70 (dance, 201 frames, counted as 100), 0.78 (samba, 175) bytes per frame value;
#: 22 KB at the smallest (100 vertices, channels [8, 16]); streams 0.88x (horse-gallop) and
#: 0.97x (dance) of the model-free ones at 0.1 % bounds, 0.07x estimated on ten samba shots.
AE_DECODER_BYTES_PER_FRAME_VALUE = 0.2
AE_DECODER_FRAMES_CAP = 100
AE_DECODER_FLOOR_BYTES = 16 * 1024
AE_STREAM_RATIO_FLOOR = 0.8
#: Training budget of the autoencoder: seconds per million vertex-frames that will use it,
#: within [AE_MIN_SECONDS, the caller's cap].
AE_SECONDS_PER_MVF = 60.0
AE_MIN_SECONDS = 20.0
#: Default cap on the training budget (the trainer's own default is 480 s).
AE_MAX_SECONDS = 480.0


def _codec_params(bound: float, frame_rate: float | None, chunk_frames: int | None,
                  threads: int | None) -> CodecParams:
    params = CodecParams(max_error=bound, chunk_frames=chunk_frames, frame_rate=frame_rate)
    if threads is not None and "threads" in {f.name for f in dataclasses.fields(CodecParams)}:
        params = dataclasses.replace(params, threads=threads)
    return params


# --------------------------------------------------------------------------- measurement
@dataclass(frozen=True)
class StreamSizes:
    """What one real stream without a model says about coding its topology's frames."""

    frames: int
    total_bytes: int
    payload_bytes: int
    topology_bytes: int
    #: The frames used for trials (the middle :func:`trial_frames`): first frame, count.
    trial_first: int
    trial_frames: int
    #: The stream's chunk length: trials are coded in chunks of it (None: one chunk).
    chunk_frames: int | None = None

    @property
    def fixed_bytes(self) -> int:
        """Header, topology section, index: what a stream costs whatever its length."""
        return self.total_bytes - self.payload_bytes

    def none_bytes(self, frames: int) -> float:
        """Estimated stream bytes (no model) of a cache of ``frames`` frames of this mesh."""
        return self.fixed_bytes + self.payload_bytes * frames / max(self.frames, 1)

    def model_bytes(self, frames: int, ratio: float) -> float:
        """Estimated stream bytes with a model whose chunks are ``ratio`` x the model-free ones
        (no topology section: the model carries the mesh)."""
        fixed = self.fixed_bytes - self.topology_bytes
        return fixed + ratio * self.payload_bytes * frames / max(self.frames, 1)


def measure_stream(path: str | os.PathLike[str]) -> StreamSizes:
    """Sizes of a stream written without a model, and its middle frames for trials."""
    stream = open_stream(path)
    index = list(stream.chunk_index)
    if not index:
        raise VcmError("the stream has no chunks", os.fspath(path))
    topo = stream.info().get("topology_bytes", 0) or 0
    n = int(stream.header.n_frames)
    count = trial_frames(n, int(stream.header.n_vertices))
    return StreamSizes(frames=n, total_bytes=int(stream.size),
                       payload_bytes=int(sum(e.size for e in index)), topology_bytes=int(topo),
                       trial_first=(n - count) // 2, trial_frames=count,
                       chunk_frames=int(stream.header.chunk_frames) or None)


def trial_step(frames: np.ndarray, topology: Topology, model: Any, bound: float,
               frame_rate: float | None = None, threads: int | None = None) -> float | None:
    """The latent step the codec's search picks for ``model`` on the first
    :data:`STEP_SEARCH_FRAMES` of ``frames``, at most :data:`STEP_SEARCH_BUDGET_VALUES` values
    (it codes the sample once per candidate step, about 13 times: on 4 frames that is cheap)."""
    per_frame = 3 * max(int(frames.shape[1]) if frames.ndim == 3 else 1, 1)
    head = frames[:max(1, min(STEP_SEARCH_FRAMES, STEP_SEARCH_BUDGET_VALUES // per_frame))]
    probe = io.BytesIO()
    compress(head, BundleModel(model), probe, _codec_params(bound, frame_rate, len(head), threads),
             topology=topology)
    steps = np.asarray(open_stream(probe.getvalue()).header.step, np.float64).reshape(-1)
    return float(steps[0]) if steps.size else None


def trial_chunk_bytes(frames: np.ndarray, topology: Topology, model: Any | None, bound: float,
                      frame_rate: float | None = None, threads: int | None = None,
                      step: float | None = None, chunk_frames: int | None = None) -> int:
    """Chunk payload bytes of ``frames`` coded (in memory) with ``model`` (a bundle) or none,
    at latent ``step`` (None: the codec searches it), in chunks of ``chunk_frames`` (None:
    one chunk)."""
    buf = io.BytesIO()
    chunk = len(frames) if chunk_frames is None else max(1, min(int(chunk_frames), len(frames)))
    params = _codec_params(bound, frame_rate, chunk, threads)
    if step is not None:
        params = dataclasses.replace(params, step=step)
    compress(frames, None if model is None else BundleModel(model), buf, params, topology=topology)
    stream = open_stream(buf.getvalue())
    return int(sum(e.size for e in stream.chunk_index))


# --------------------------------------------------------------------------- floors
def pca_floor_bytes(topology: Topology) -> int:
    """Fewest bytes any PCA bundle of this mesh takes: float32 mean, the cells, and
    ``min(PCA_COMPONENTS)`` basis rows at :data:`PCA_BYTES_PER_VALUE_FLOOR`."""
    v = topology.n_vertices
    cells = int(np.asarray(topology.cells).size) + (0 if topology.sizes is None
                                                    else int(np.asarray(topology.sizes).size))
    return int(12 * v + 4 * cells + min(PCA_COMPONENTS) * 3 * v * PCA_BYTES_PER_VALUE_FLOOR)


def ae_floor_bytes(topology: Topology, train_frames: int) -> int:
    """Fewest bytes the compact autoencoder decoder of this mesh trained on ``train_frames`` is
    expected to take (a measured heuristic, not a bound; see
    :data:`AE_DECODER_BYTES_PER_FRAME_VALUE`)."""
    frames = min(int(train_frames), AE_DECODER_FRAMES_CAP)
    per_frame = AE_DECODER_BYTES_PER_FRAME_VALUE * 3 * topology.n_vertices
    return int(max(AE_DECODER_FLOOR_BYTES, frames * per_frame))


def ae_time_budget(vertex_frames: int, cap: float | None = None) -> float:
    """Training seconds for an autoencoder that ``vertex_frames`` will use: scaled to them,
    within ``[AE_MIN_SECONDS, cap]`` (default cap :data:`AE_MAX_SECONDS`)."""
    cap = AE_MAX_SECONDS if cap is None else float(cap)
    return float(min(cap, max(AE_MIN_SECONDS, AE_SECONDS_PER_MVF * vertex_frames / 1e6)))


# --------------------------------------------------------------------------- the choice
@dataclass
class Estimate:
    """One candidate's estimated self-contained total over the topology's frames."""

    kind: str
    total_bytes: int | None
    model_bytes: int = 0
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "total_bytes": self.total_bytes, "model_bytes": self.model_bytes,
                "note": self.note}


@dataclass
class ModelChoice:
    """The model kind chosen for one topology, the model (None for ``"none"``) and why."""

    kind: str
    model: Any | None
    estimates: list[Estimate] = field(default_factory=list)
    seconds_training: float | None = None
    #: The latent step the trial found for the model: the caches are coded with it, so that
    #: each is not searched again (None: let the codec search).
    step: float | None = None

    def summary(self) -> str:
        """One line: every estimate, then the choice."""
        parts = []
        for e in self.estimates:
            size = f"~{e.total_bytes / 2**20:.2f} MiB" if e.total_bytes is not None else "not tried"
            parts.append(f"{e.kind} {size}" + (f" ({e.note})" if e.note else ""))
        return "; ".join(parts) + f" -> {self.kind}"


def spread_frames(counts: Sequence[int], n: int) -> list[list[int]]:
    """Up to ``n`` frame indices spread evenly over caches of ``counts`` frames, per cache."""
    total = int(sum(counts))
    want = np.unique(np.linspace(0, total - 1, min(n, total)).round().astype(np.int64)) if total else []
    out: list[list[int]] = [[] for _ in counts]
    bounds = np.cumsum([0, *counts])
    for w in want:
        c = int(np.searchsorted(bounds, w, side="right") - 1)
        out[c].append(int(w - bounds[c]))
    return out


def fit_pca(frames: np.ndarray, topology: Topology, k: int) -> Any:
    """A PCA bundle of ``k`` components fitted on ``frames``."""
    from vcm.models.pca_bundle import PCABundle

    return PCABundle.fit(frames, topology, k)


def train_autoencoder(frames: np.ndarray, topology: Topology, *, config: Any = None,
                      epochs: int | None = None, time_budget: float | None = None,
                      torch_threads: int | None = None,
                      log: Callable[[str], None] | None = None) -> Any:
    """Train an autoencoder (float16 weights, seeded) and return its compact 8-bit bundle: the
    decoder that is stored and that streams are coded with (the encoder keeps 12 bits)."""
    if torch_threads:
        import torch

        torch.set_num_threads(torch_threads)
    from vcm.models.config import ModelConfig
    from vcm.models.training import train

    if config is None or isinstance(config, (dict, str, os.PathLike)):
        cfg = (ModelConfig.load(config) if isinstance(config, (str, os.PathLike))
               else ModelConfig.from_dict(config or {}))
    else:
        cfg = config
    # start="linear": the archive's "ae" kind is the autoencoder's 8-bit decoder (format-archive.md),
    # not the piecewise-rigid model that `vcm train` may ship instead.
    bundle = train(frames, topology, cfg, epochs=epochs, time_budget=time_budget, progress=False,
                   float16=True, log=log, start="linear")
    if epochs is not None:  # reproducible: the same bytes on every worker and run
        bundle = bundle.without_timings()
    return bundle.compact(8)


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """An architecture file (``--config``) as a plain dict (checked by ``ModelConfig``)."""
    from vcm.models.config import ModelConfig

    return ModelConfig.load(path).to_dict()


def choose_model(topology: Topology, counts: Sequence[int],
                 sample: Callable[[Sequence[list[int]]], np.ndarray], sizes: StreamSizes,
                 trial: np.ndarray, bound: float, *, frame_rate: float | None = None,
                 model_kind: str = "auto", config: Any = None,
                 epochs: int | None = None, time_budget: float | None = None,
                 torch_threads: int | None = None, threads: int | None = None,
                 log: Callable[[str], None] = lambda msg: None) -> ModelChoice:
    """The model to code caches of ``counts`` frames of one ``topology`` with, by estimated
    self-contained total.

    ``sample(indices)`` returns the frames at ``indices`` (one list per cache, as
    :func:`spread_frames` gives) stacked ``[n, V, 3]``: the fitting and training frames are read
    through it, a cache at a time. ``sizes`` measures a real model-free stream of one of the
    caches and ``trial`` holds the frames of its trial chunk (``sizes.trial_first`` on).
    ``model_kind`` ``"pca"`` / ``"ae"`` forces that kind (still estimated), ``"none"`` returns
    at once. The autoencoder trains for ``time_budget`` seconds at most (default:
    :func:`ae_time_budget` of the frames), or exactly ``epochs`` epochs.
    """
    if model_kind not in MODEL_KINDS:
        raise InputError(f"model kind must be one of {', '.join(MODEL_KINDS)}, got {model_kind!r}")
    none_total = sum(sizes.none_bytes(f) for f in counts)
    estimates = [Estimate("none", int(none_total))]
    if model_kind == "none":
        return ModelChoice("none", None, estimates)
    # The most a model can save: every chunk payload and every stream's topology section.
    saving_cap = sum(sizes.payload_bytes * f / max(sizes.frames, 1) + sizes.topology_bytes
                     for f in counts)
    best_kind, best_total, best_model = "none", none_total, None
    trial_none: list[int] = []

    steps: dict[int, float | None] = {}

    def total_with(model: Any) -> tuple[float, int]:
        # The ratio of the trial frames' chunk bytes with the model to those without one
        # (coded here once, on the same frames and chunk length) scales the payload. The
        # step found for the model is kept: the caches are coded with it (no search each).
        if not trial_none:
            trial_none.append(trial_chunk_bytes(trial, topology, None, bound, frame_rate, threads,
                                                chunk_frames=sizes.chunk_frames))
        model_bytes = len(model.decoder_only_bytes())
        step = steps[id(model)] = trial_step(trial, topology, model, bound, frame_rate, threads)
        coded = trial_chunk_bytes(trial, topology, model, bound, frame_rate, threads, step,
                                  chunk_frames=sizes.chunk_frames)
        ratio = coded / max(trial_none[0], 1)
        return sum(sizes.model_bytes(f, ratio) for f in counts) + model_bytes, model_bytes

    # PCA
    floor = pca_floor_bytes(topology)
    if model_kind == "pca" or (model_kind == "auto" and floor < saving_cap):
        fit_on = sample(spread_frames(counts, fit_frames(topology.n_vertices)))
        pca_best: tuple[float, Any, int, int] | None = None
        fixed_sum = sum(sizes.model_bytes(f, 0.0) for f in counts)  # streams' parts besides payload
        prev: tuple[int, int] | None = None  # (components, model bytes) of the last fit
        skipped = ""
        for k in PCA_COMPONENTS:
            if k >= len(fit_on) and prev is not None:
                break
            # What this K has to beat: the best PCA so far, and (auto) the best total.
            target = pca_best[0] if pca_best is not None else math.inf
            if model_kind == "auto":
                target = min(target, best_total)
            if prev is not None:
                # More components: at least the floor's bytes per added basis value more.
                grown = prev[1] + (k - prev[0]) * 3 * topology.n_vertices * PCA_BYTES_PER_VALUE_FLOOR
                if grown + fixed_sum >= target:
                    break
            bundle = fit_pca(fit_on, topology, k)
            mbytes = len(bundle.decoder_only_bytes())
            prev = (k, mbytes)
            if mbytes + fixed_sum >= target:
                skipped = f"K={k}: the model alone {mbytes / 2**20:.2f} MiB"
                break  # not worth a trial: it cannot win even with empty chunks
            total, _ = total_with(bundle)
            if pca_best is not None and total >= pca_best[0]:
                break  # more components stopped paying for their basis
            pca_best = (total, bundle, mbytes, k)
        if pca_best is None:
            estimates.append(Estimate("pca", None, prev[1] if prev else 0, skipped))
        else:
            total, bundle, mbytes, k = pca_best
            estimates.append(Estimate("pca", int(total), mbytes, f"K={k}"))
            if model_kind == "pca" or total < best_total:
                best_kind, best_total, best_model = "pca", total, bundle
    else:
        estimates.append(_not_tried("pca", f"basis alone >= {floor / 2**20:.2f} MiB", model_kind))

    # Autoencoder: trained only where an optimistic total (its decoder's floor, its streams at
    # the lowest ratio measured) beats the best so far.
    seconds = None
    train_cap = _train_frame_cap(topology.n_vertices)
    floor = ae_floor_bytes(topology, min(sum(counts), train_cap))
    optimistic = floor + sum(sizes.model_bytes(f, AE_STREAM_RATIO_FLOOR) for f in counts)
    if model_kind == "ae" or (model_kind == "auto" and optimistic < best_total):
        vertex_frames = sum(counts) * topology.n_vertices
        budget = ae_time_budget(vertex_frames, time_budget) if epochs is None else time_budget
        train_on = sample(spread_frames(counts, train_cap))
        log(f"training an autoencoder on {len(train_on)} frames ("
            + (f"{epochs} epochs" if epochs is not None else f"budget {budget:.0f} s") + ")")
        t0 = time.perf_counter()
        bundle = train_autoencoder(train_on, topology, config=config, epochs=epochs,
                                   time_budget=budget, torch_threads=torch_threads, log=log)
        seconds = round(time.perf_counter() - t0, 1)
        del train_on
        total, mbytes = total_with(bundle)
        estimates.append(Estimate("ae", int(total), mbytes, f"trained {seconds:.0f} s"))
        if model_kind == "ae" or total < best_total:
            best_kind, best_total, best_model = "ae", total, bundle
    else:
        estimates.append(_not_tried("ae", f"at best ~{optimistic / 2**20:.2f} MiB", model_kind))
    step = steps.get(id(best_model)) if best_model is not None else None
    return ModelChoice(best_kind, best_model, estimates, seconds, step)


def _not_tried(kind: str, why_auto: str, model_kind: str) -> Estimate:
    """The estimate of a kind left out: why (auto), or the forced kind."""
    return Estimate(kind, None, 0, why_auto if model_kind == "auto" else f"model kind {model_kind}")


#: Bytes of float32 positions an autoencoder is trained on at most.
TRAIN_BYTES_CAP = 256 * 2**20


def _train_frame_cap(n_vertices: int) -> int:
    return max(16, TRAIN_BYTES_CAP // (12 * max(n_vertices, 1)))


# --------------------------------------------------------------------------- verification
def verify_stream(path: str | os.PathLike[str], model: Any | None, seq: MeshSequence,
                  threads: int | None = None) -> float:
    """Decode the whole stream again (with ``model``, a bundle, or none) and return the largest
    coordinate error against ``seq``; one chunk of each in memory at a time."""
    stream = open_stream(path)
    decode = None if model is None else model.decode
    topology = None if model is None else model.topology
    kwargs: dict[str, Any] = {"topology": topology}
    if threads is not None:
        import inspect

        if "threads" in inspect.signature(stream.frames).parameters:
            kwargs["threads"] = threads
    worst, covered = 0.0, 0
    where = os.fspath(path)
    if stream.header.n_frames != seq.n_frames:
        raise VcmError(f"verification failed: the stream has {stream.header.n_frames} frames, the "
                       f"source {seq.n_frames}", where)
    for start, dec in stream.frames(decode, **kwargs):
        if not 0 <= start <= seq.n_frames - len(dec):
            raise VcmError("verification failed: the stream's frames do not line up with the "
                           "source", where)
        block = seq.read(start, start + len(dec))
        if dec.shape != block.shape:
            raise VcmError("verification failed: the stream's frames do not line up with the "
                           "source", where)
        worst = max(worst, float(np.abs(dec.astype(np.float64) - block).max(initial=0.0)))
        covered += len(dec)
        if not math.isfinite(worst):
            raise VcmError("verification failed: the stream decodes to non-finite positions", where)
    if covered != seq.n_frames:
        raise VcmError(f"verification failed: the stream decoded {covered} of {seq.n_frames} frames",
                       where)
    return worst
