"""Compression: one :class:`~vcm.formats.MeshSequence` into a ``.vcm`` stream (a file, or
bytes in memory), with a model, without one, or with one fitted here (``model_kind``)."""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from vcm.codec import CompressReport, auto_chunk_frames, compress
from vcm.errors import InputError
from vcm.formats import MeshSequence
from vcm.formats.sequence import DEFAULT_CHUNK
from vcm.pipeline.blas import one_blas_thread
from vcm.pipeline.bounds import coding_params, default_max_error, is_share, parse_error
from vcm.pipeline.models import BundleModel, fit_pca_ladder, train_model

MODEL_KINDS = ("auto", "none", "pca", "ae")
#: ``model_kind="auto"`` tries a PCA model only on sequences at least this long: below it the
#: basis costs more than it saves at Draco-11-like bounds on every sequence measured
#: (docs/codec.md, "Model-free coding").
AUTO_MODEL_MIN_FRAMES = 500
#: float32 bytes of the frames :func:`choose_pca` fits on, and of its trial chunk, at most.
PCA_FIT_BUDGET_BYTES = 256 << 20
PCA_TRIAL_BUDGET_BYTES = 64 << 20
#: Frames, and float32 values at most (32 MiB), the trial's latent step is searched on.
PCA_STEP_FRAMES = 4
PCA_STEP_BUDGET_VALUES = 1 << 23
#: Components ``auto`` and ``pca`` try (the smallest estimated total wins).
PCA_COMPONENTS = (8, 16, 32)


@dataclass
class CompressChoice:
    """What :func:`compress_sequence` decided, for the user: model kind and why."""

    kind: str
    report: CompressReport
    note: str = ""


def compress_sequence(
    seq: MeshSequence,
    out: str | os.PathLike[str] | IO[bytes],
    *,
    model: Any | None = None,
    model_kind: str = "auto",
    max_error: str | float | None = None,
    mean_error: float | None = None,
    rate: float | None = None,
    step: float | None = None,
    lossy: bool = False,
    lossless: bool = False,
    temporal: str = "auto",
    chunk_frames: int | None = None,
    time_budget: float | None = None,
    progress: bool = False,
    embed_model: bool = False,
    threads: int | None = None,
    warp: bool = False,
) -> CompressChoice:
    """Compress ``seq`` into ``out`` (a path, written atomically, or a binary file object).

    Args:
        model: a trained bundle (``-m``); its decoder stays outside the stream.
        model_kind: without ``model``: ``"none"`` (positions predicted from earlier frames
            and decoded neighbours only), ``"pca"`` (fit a PCA basis, :func:`choose_pca`, and
            embed it), ``"ae"`` (train an autoencoder here and embed its compact decoder),
            ``"auto"`` (``"pca"`` from :data:`AUTO_MODEL_MIN_FRAMES` frames when it is
            estimated smaller, else ``"none"``).
        max_error: per-coordinate bound in data units or ``"P%"`` of the bbox diagonal; 0 is
            lossless; default: Draco's 11-bit quantisation error over the bounding box, unless
            a latent target (``mean_error``, ``rate``, ``step``) or ``lossy`` asks for latents only.
        lossy: latents only, no error bound (needs a model).
        lossless: every coordinate decodes bit-exact (``max_error=0``).
        embed_model: with ``model``, embed its decoder so the stream decodes on its own
            (``vcm archive --embed-model``).
        threads: coding threads (None: every usable core); the bytes do not depend on it.
        warp: also try warp chunks (:attr:`vcm.codec.CodecParams.warp`: smaller streams of
            large motion at fine bounds, encoding up to 15x slower).
    """
    if model_kind not in MODEL_KINDS:
        raise InputError(f"--model-kind must be one of {', '.join(MODEL_KINDS)}, got {model_kind!r}")
    if model is not None and model_kind == "ae":
        raise InputError("give either -m MODEL or --train / --model-kind ae, not both")
    if lossless and lossy:
        raise InputError("--lossless and --lossy contradict each other")
    if lossless:
        if max_error is not None and parse_error(max_error, 0, 1, allow_zero=True) != 0:
            raise InputError("--lossless means a max error of 0: drop --max-error")
        max_error = 0.0
    if lossy and max_error is not None:
        raise InputError("--lossy means no error bound: drop --max-error")
    latent_target = any(x is not None for x in (mean_error, rate, step)) or lossy
    # The settings are checked once, here, before a frame is read or a model trained (a bound
    # that needs the bounding box, or the default one, is a stand-in of 1 until then).
    if max_error is None:
        early_bound = None if latent_target else 1.0
    else:
        early_bound = 1.0 if is_share(max_error) else parse_error(max_error, allow_zero=True)
    coding_params(max_error=early_bound, step=step, mean_error=mean_error, rate=rate, temporal=temporal,
                  chunk_frames=chunk_frames, threads=threads,
                  has_model=model is not None or model_kind in ("pca", "ae") or latent_target)
    if latent_target and model is None and model_kind != "ae":
        raise InputError("latent-only coding (--lossy, --mean-error, --rate, --step) needs a model: "
                         "give -m MODEL.vcmm or --model-kind ae")
    # One pass over the frames for the bounding box, only where the bound depends on it.
    share = is_share(max_error)
    lo, hi = seq.bbox() if share or (max_error is None and not latent_target) else (None, None)
    if max_error is not None:
        bound = parse_error(max_error, lo, hi, allow_zero=True)
    else:
        bound = None if latent_target else default_max_error(lo, hi)
    embedded = None
    latent_model = None
    kind = "none"
    note = ""
    if model is not None:
        model.check_topology(seq.topology, what=seq.name or None)
        latent_model, kind = BundleModel(model), f"{getattr(model, 'kind', 'ae')} (given)"
        if embed_model:
            embedded = model.decoder_only_bytes()
    elif model_kind in ("pca", "auto") and bound and (
            model_kind == "pca" or seq.n_frames >= AUTO_MODEL_MIN_FRAMES):
        with one_blas_thread():
            bundle, note, trial_step = choose_pca(seq, bound, force=model_kind == "pca", threads=threads,
                                                  chunk_frames=chunk_frames)
        if bundle is not None:
            # Coded at the step the trial found: a second search on the whole sequence's sample
            # cost more than the trial itself at large V.
            step = trial_step
            embedded = bundle.decoder_only_bytes()
            latent_model, kind = BundleModel(bundle), f"pca K={bundle.k} (fitted, embedded)"
    elif model_kind == "auto" and bound == 0:
        note = "no model: lossless streams are coded without one"
    elif model_kind == "auto":
        note = f"no model: a fitted one pays for its bytes from about {AUTO_MODEL_MIN_FRAMES} frames"
    elif model_kind == "ae":
        bundle = train_model(seq.positions, seq.topology, time_budget=time_budget, progress=progress)
        # The embedded decoder is the compact one (8-bit weights, zlib), and the stream is coded
        # with exactly it, so the error-bounded residual absorbs what quantisation adds.
        bundle = bundle.compact(8)
        embedded = bundle.decoder_only_bytes()
        latent_model, kind = BundleModel(bundle), "ae (trained, compact 8-bit, embedded)"
    params = coding_params(
        max_error=bound, step=step, mean_error=mean_error, rate=rate, temporal=temporal,
        chunk_frames=chunk_frames, frame_rate=seq.frame_rate, threads=threads,
        has_model=latent_model is not None, warp=warp,
    )
    with one_blas_thread():
        report = compress(
            seq.chunks(params.chunk_frames or DEFAULT_CHUNK), latent_model, out, params, topology=seq.topology,
            embedded_model=embedded, progress=progress, total_frames=seq.n_frames,
        )
    return CompressChoice(kind, report, note)


def encode_sequence_bytes(seq: MeshSequence, **options: Any) -> tuple[bytes, CompressChoice]:
    """:func:`compress_sequence` into memory: the stream's bytes and what was decided."""
    buf = io.BytesIO()
    choice = compress_sequence(seq, buf, **options)
    return buf.getvalue(), choice


def _sample_frames(seq: MeshSequence, n: int) -> np.ndarray:
    idx = np.unique(np.linspace(0, seq.n_frames - 1, min(n, seq.n_frames)).round().astype(int))
    return np.concatenate([seq.read(int(i), int(i) + 1) for i in idx])


def trial_sizes(n_frames: int, n_vertices: int) -> tuple[int, int]:
    """``(trial frames, step-search frames)`` of :func:`choose_pca` for a sequence of this size.

    The trial chunk is about 1/32 of the sequence (4 to 64 frames, at most
    :data:`PCA_TRIAL_BUDGET_BYTES` of float32, at least 2 frames); the latent step is searched
    on its first :data:`PCA_STEP_FRAMES` frames, at most :data:`PCA_STEP_BUDGET_VALUES` values
    (the search codes them about 16 times). So the trial's coding work stays a bounded share
    of the sequence's whatever its size (docs/codec.md)."""
    frame_values = 3 * max(int(n_vertices), 1)
    n_trial = min(64, max(4, n_frames // 32), max(2, PCA_TRIAL_BUDGET_BYTES // (4 * frame_values)))
    n_trial = max(1, min(n_trial, n_frames))
    n_step = max(1, min(PCA_STEP_FRAMES, n_trial, PCA_STEP_BUDGET_VALUES // frame_values))
    return int(n_trial), int(n_step)


def choose_pca(seq: MeshSequence, bound: float, force: bool = False,
               threads: int | None = None, chunk_frames: int | None = None
               ) -> tuple[Any | None, str, float | None]:
    """The PCA model (of :data:`PCA_COMPONENTS`) whose estimated stream + model bytes are
    smallest, or None when no model beats coding without one (unless ``force``); with the note
    for the user and the latent step the trial found (the sequence is coded at it).
    ``chunk_frames``: the chunk length the sequence will be coded with (None: the automatic one).

    One trial chunk from the middle of the sequence (:func:`trial_sizes`) is coded without a
    model and with each candidate, chunk payloads only (no topology section is encoded for
    it), and the payloads are scaled to the whole length; a model counts its bytes once. The
    mesh is counted on neither side (the bundle holds the cells, the model-free stream its
    topology section), which leans towards no model by about the bundle's cells. A larger K is
    tried only while the previous one lowered the total, and only when its bundle alone does
    not already reach the best total. The fit uses up to 512 frames spread over the sequence,
    one SVD for every K (:func:`~vcm.pipeline.models.fit_pca_ladder`).
    """
    # The fit and the trial are capped in bytes as well as frames, so that the choice holds a
    # bounded amount of memory however large the mesh (512 frames of 1.2M vertices are 7 GiB).
    frame_bytes = 12 * max(seq.n_vertices, 1)
    fit_on = _sample_frames(seq, int(min(512, max(8, PCA_FIT_BUDGET_BYTES // frame_bytes))))
    n_trial, n_step = trial_sizes(seq.n_frames, seq.n_vertices)
    mid = max(0, seq.n_frames // 2 - n_trial // 2)
    trial = seq.read(mid, min(seq.n_frames, mid + n_trial))
    scale = seq.n_frames / len(trial)

    # The sequence will be cut into chunks of ``chunk`` frames, each starting with an intra
    # frame: where the trial is at least that long it is coded in such chunks and scaled; else
    # the trial and its first half are coded as one chunk each, which separates a chunk's
    # start-up cost from the cost per frame (scaling a 16-frame chunk to 64-frame ones counted
    # the no-model intra frames 4x: 27 % over on 525 frames of samba, which chose a PCA model
    # 17 % larger than no model).
    chunk = chunk_frames or auto_chunk_frames(seq.n_vertices, 0, DEFAULT_CHUNK, budget=True)
    half = len(trial) // 2

    def payload(frames: np.ndarray, latent_model: Any | None, step: float | None = None,
                chunk_frames: int | None = None) -> CompressReport:
        params = coding_params(max_error=bound, step=step, chunk_frames=chunk_frames or len(frames),
                               frame_rate=seq.frame_rate, threads=threads, has_model=latent_model is not None)
        return compress(frames, latent_model, io.BytesIO(), params, topology=seq.topology, payload_only=True)

    def estimate(latent_model: Any | None, step: float | None = None) -> float:
        if chunk <= len(trial) or half < 1:
            return payload(trial, latent_model, step, min(chunk, len(trial))).payload_bytes * scale
        whole = payload(trial, latent_model, step).payload_bytes
        head = payload(trial[:half], latent_model, step).payload_bytes
        per_frame = max(0.0, (whole - head) / (len(trial) - half))
        start_up = max(0.0, head - per_frame * half)
        return math.ceil(seq.n_frames / chunk) * start_up + seq.n_frames * per_frame

    none_total = estimate(None)
    best, best_total, best_step = None, math.inf, None
    lines = [f"none ~{none_total / 1024:.0f} KiB"]
    ks = [k for k in PCA_COMPONENTS if k < len(fit_on)]
    bundles = fit_pca_ladder(fit_on, seq.topology, ks) if ks else {}
    for k in ks:
        bundle = bundles[k]
        model_bytes = len(bundle.decoder_only_bytes())
        if model_bytes >= min(best_total, math.inf if force else none_total):
            lines.append(f"pca K={k} not tried (the model alone {model_bytes / 1024:.0f} KiB)")
            break
        model = BundleModel(bundle)
        step = payload(trial[:n_step], model).step
        total = estimate(model, step) + model_bytes
        lines.append(f"pca K={k} ~{total / 1024:.0f} KiB")
        if total >= best_total:
            break  # more components stopped paying for their basis
        best, best_total, best_step = bundle, total, step
    note = "estimated totals: " + ", ".join(lines)
    if best is not None and (force or best_total < none_total):
        return best, note, best_step
    return None, note, None
