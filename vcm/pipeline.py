"""The thin layer that composes formats, models and the codec; the CLI, ``vcm archive``,
``vcm bench`` and the Python API (:func:`vcm.compress` / :func:`vcm.decompress`) call it.

- :func:`resolve_model`: a model bundle by path, or the one in a folder whose hash a stream
  records, or the one a stream embeds;
- :func:`default_max_error` / :func:`parse_error`: the error bound a stream gets when the
  user names none (Draco's default 11-bit quantisation), and ``"0.01%"`` style bounds;
- :func:`compress_sequence`: one :class:`~vcm.formats.MeshSequence` into a ``.vcm``, with
  a model, without one, or with one fitted here (``model_kind``);
- :func:`open_decoded`: a stream as a lazy :class:`~vcm.formats.MeshSequence` whose frames
  are decoded chunk by chunk as a writer asks for them (memory: one chunk of output).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vcm.codec import CodecParams, CompressReport, StreamReader, compress, open_stream
from vcm.codec.model import digest
from vcm.errors import InputError
from vcm.formats import FrameSource, MeshSequence, Topology
from vcm.formats.sequence import DEFAULT_CHUNK

#: Draco's default position quantisation, the bound a stream gets when none is named.
DEFAULT_BITS = 11
MODEL_KINDS = ("auto", "none", "pca", "ae")
#: ``model_kind="auto"`` tries a PCA model only on sequences at least this long: below it the
#: basis costs more than it saves at Draco-11-like bounds on every sequence measured
#: (docs/codec.md, "Model-free coding").
AUTO_MODEL_MIN_FRAMES = 500
#: Components ``auto`` and ``pca`` try (the smallest estimated total wins).
PCA_COMPONENTS = (8, 16, 32)


def default_max_error(lo: np.ndarray, hi: np.ndarray, bits: int = DEFAULT_BITS) -> float:
    """Half a step of a ``bits``-bit grid over the largest extent of the bounding box:
    the per-coordinate error of Draco's default quantisation, E = extent / (2^b - 1) / 2."""
    extent = float(np.max(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
    if not extent > 0 or not math.isfinite(extent):
        extent = max(float(np.max(np.abs(hi))), 1.0)
    return extent / ((1 << bits) - 1) / 2


def parse_error(text: str | float | None, lo: np.ndarray | None = None,
                hi: np.ndarray | None = None) -> float | None:
    """A bound in data units: a number, or ``"P%"`` of the bounding-box diagonal (``lo``/``hi``:
    the box, needed only for a share)."""
    if text is None:
        return None
    bad = f"cannot read the error bound {text!r} (a number, or a share like 0.01%)"
    if isinstance(text, str) and text.strip().endswith("%"):
        try:
            share = float(text.strip()[:-1]) / 100.0
        except ValueError:
            raise InputError(bad) from None
        diag = float(np.linalg.norm(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
        value = share * diag
    else:
        try:
            value = float(text)
        except ValueError:
            raise InputError(bad) from None
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"the error bound must be positive, got {text}")
    return value


# ---------------------------------------------------------------------------- models
class BundleModel:
    """A trained autoencoder bundle as the codec's :class:`~vcm.codec.LatentModel`."""

    def __init__(self, bundle: Any) -> None:
        self.bundle = bundle
        self.latent_shape = tuple(bundle.latent_shape)
        self.model_hash = digest(bundle.decoder_hash, "model hash")
        self.topology_hash = digest(bundle.topology_hash, "topology hash")
        self.n_vertices = bundle.n_vertices

    @property
    def size_bytes(self) -> int:
        return len(self.bundle.decoder_only_bytes())

    def encode(self, positions: np.ndarray) -> np.ndarray:
        return self.bundle.encode(positions)

    def decode(self, latents: np.ndarray) -> np.ndarray:
        return self.bundle.decode(latents)


def resolve_model(model: str | os.PathLike[str] | None, stream: StreamReader | None = None) -> Any | None:
    """The bundle ``model`` names; a folder (e.g. an archive's ``models/``) is searched for
    the bundle whose hash ``stream`` records; None: the stream's embedded decoder, or None
    for a stream that needs no model."""
    from vcm.models.pca_bundle import load_model

    if model and os.path.isdir(model) and stream is not None:
        want = stream.header.model_hash.hex()
        candidates = sorted(Path(model).glob("*.vcmm"))
        # Archives name bundles by their model hash: try that one first.
        candidates.sort(key=lambda p: not want.startswith(p.stem))
        for path in candidates:
            bundle = load_model(path)
            if bundle.decoder_hash == want:
                return bundle
        raise InputError(f"no model in {model} made this stream (model hash {want[:16]}...)", stream.path)
    if model:
        return load_model(model)
    if stream is not None:
        if stream.embedded_model is not None:
            return load_model(stream.embedded_model, path=f"{stream.path} (embedded model)")
        if not stream.has_model:
            return None
        raise InputError("this stream has no embedded model: give the model bundle with -m MODEL.vcmm",
                         stream.path)
    return None


# ---------------------------------------------------------------------------- compress
@dataclass
class CompressChoice:
    """What :func:`compress_sequence` decided, for the user: model kind and why."""

    kind: str
    report: CompressReport
    note: str = ""


def compress_sequence(
    seq: MeshSequence,
    out: str | os.PathLike[str],
    *,
    model: Any | None = None,
    model_kind: str = "auto",
    max_error: str | float | None = None,
    mean_error: float | None = None,
    rate: float | None = None,
    step: float | None = None,
    lossy: bool = False,
    temporal: str = "auto",
    chunk_frames: int | None = None,
    time_budget: float | None = None,
    progress: bool = False,
    embed_model: bool = False,
) -> CompressChoice:
    """Compress ``seq`` into ``out``.

    Args:
        model: a trained bundle (``-m``); its decoder stays outside the stream.
        model_kind: without ``model``: ``"none"`` (positions predicted from earlier frames
            and decoded neighbours only), ``"pca"`` (fit a PCA basis, :func:`choose_pca`, and
            embed it), ``"ae"`` (train an autoencoder here and embed its compact decoder),
            ``"auto"`` (``"pca"`` from :data:`AUTO_MODEL_MIN_FRAMES` frames when it is
            estimated smaller, else ``"none"``).
        max_error: per-coordinate bound in data units or ``"P%"`` of the bbox diagonal;
            default: Draco's 11-bit quantisation error over the bounding box, unless a latent
            target (``mean_error``, ``rate``, ``step``) or ``lossy`` asks for latents only.
        lossy: latents only, no error bound (needs a model).
        embed_model: with ``model``, embed its decoder so the stream decodes on its own
            (``vcm archive --embed-model``).
    """
    if model_kind not in MODEL_KINDS:
        raise InputError(f"--model-kind must be one of {', '.join(MODEL_KINDS)}, got {model_kind!r}")
    latent_target = any(x is not None for x in (mean_error, rate, step)) or lossy
    # One pass over the frames for the bounding box, only where the bound depends on it.
    share = isinstance(max_error, str) and max_error.strip().endswith("%")
    lo, hi = seq.bbox() if share or (max_error is None and not latent_target) else (None, None)
    if max_error is not None:
        bound = parse_error(max_error, lo, hi)
    else:
        bound = None if latent_target else default_max_error(lo, hi)
    if lossy and bound is not None:
        raise InputError("--lossy means no error bound: drop --max-error")
    embedded = None
    latent_model = None
    kind = "none"
    note = ""
    if model is not None:
        model.check_topology(seq.topology, what=seq.name or None)
        latent_model, kind = BundleModel(model), f"{getattr(model, 'kind', 'ae')} (given)"
        if embed_model:
            embedded = model.decoder_only_bytes()
    elif model_kind in ("pca", "auto") and bound is not None and (
            model_kind == "pca" or seq.n_frames >= AUTO_MODEL_MIN_FRAMES):
        bundle, note = choose_pca(seq, bound, force=model_kind == "pca")
        if bundle is not None:
            embedded = bundle.decoder_only_bytes()
            latent_model, kind = BundleModel(bundle), f"pca K={bundle.k} (fitted, embedded)"
    elif model_kind == "auto":
        note = f"no model: a fitted one pays for its bytes from about {AUTO_MODEL_MIN_FRAMES} frames"
    elif model_kind == "ae":
        from vcm.models import train as train_model

        bundle = train_model(seq.positions, seq.topology, time_budget=time_budget, progress=progress)
        # The embedded decoder is the compact one (8-bit weights, zlib), and the stream is coded
        # with exactly it, so the error-bounded residual absorbs what quantisation adds.
        bundle = bundle.compact(8)
        embedded = bundle.decoder_only_bytes()
        latent_model, kind = BundleModel(bundle), "ae (trained, compact 8-bit, embedded)"
    if latent_model is None and latent_target:
        raise InputError("latent-only coding (--lossy, --mean-error, --rate, --step) needs a model: "
                         "give -m MODEL.vcmm or --model-kind ae")
    params = CodecParams(
        max_error=bound, step=step, mean_error=mean_error, rate=rate, temporal=temporal,
        chunk_frames=chunk_frames, frame_rate=seq.frame_rate,
    )
    report = compress(
        seq.chunks(params.chunk_frames or DEFAULT_CHUNK), latent_model, out, params, topology=seq.topology,
        embedded_model=embedded, progress=progress, total_frames=seq.n_frames,
    )
    return CompressChoice(kind, report, note)


def _sample_frames(seq: MeshSequence, n: int) -> np.ndarray:
    idx = np.unique(np.linspace(0, seq.n_frames - 1, min(n, seq.n_frames)).round().astype(int))
    return np.concatenate([seq.read(int(i), int(i) + 1) for i in idx])


def choose_pca(seq: MeshSequence, bound: float, force: bool = False) -> tuple[Any | None, str]:
    """The PCA model (of :data:`PCA_COMPONENTS`) whose estimated stream + model bytes are
    smallest, or None when no model beats coding without one (unless ``force``).

    The estimate codes one chunk from the middle of the sequence each way and scales it to
    the whole length, the model counted once; the fit uses up to 512 frames spread over it.
    """
    import io

    from vcm.models.pca_bundle import PCABundle

    fit_on = _sample_frames(seq, 512)
    mid = max(0, seq.n_frames // 2 - 32)
    trial = seq.read(mid, min(seq.n_frames, mid + 64))
    scale = seq.n_frames / len(trial)
    params = CodecParams(max_error=bound, frame_rate=seq.frame_rate)

    def stream_bytes(latent_model) -> int:
        buf = io.BytesIO()
        compress(trial, latent_model, buf, params, topology=seq.topology)
        return len(buf.getvalue())

    none_total = stream_bytes(None) * scale
    best, best_total, lines = None, math.inf, [f"none ~{none_total / 1024:.0f} KiB"]
    for k in PCA_COMPONENTS:
        if k >= len(fit_on):
            continue
        bundle = PCABundle.fit(fit_on, seq.topology, k)
        total = stream_bytes(BundleModel(bundle)) * scale + len(bundle.decoder_only_bytes())
        lines.append(f"pca K={k} ~{total / 1024:.0f} KiB")
        if total < best_total:
            best, best_total = bundle, total
    note = "estimated totals: " + ", ".join(lines)
    return (best, note) if force or best_total < none_total else (None, note)


# ---------------------------------------------------------------------------- decompress
class StreamSource(FrameSource):
    """Frames of a stream, decoded a chunk at a time as they are read (one chunk cached)."""

    def __init__(self, stream: StreamReader, decode: Any, topology: Topology, start: int, stop: int) -> None:
        self.stream, self.decode, self.topology = stream, decode, topology
        self.offset = start
        self.n_frames = stop - start
        self.n_vertices = stream.header.n_vertices
        self._cache: tuple[int, np.ndarray] | None = None

    def _chunk_of(self, frame: int) -> tuple[int, np.ndarray]:
        if self._cache is not None:
            a, block = self._cache
            if a <= frame < a + len(block):
                return self._cache
        for e in self.stream.chunk_index:
            if e.first_frame <= frame < e.first_frame + e.n_frames:
                a, b = e.first_frame, e.first_frame + e.n_frames
                break
        else:  # pragma: no cover - the range was checked against the header
            raise InputError(f"frame {frame} is not in the stream", self.stream.path)
        _, block = next(self.stream.frames(self.decode, a, b, topology=self.topology))
        self._cache = (a, block)
        return self._cache

    def read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, self.n_vertices, 3), np.float32)
        f = start
        while f < stop:
            a, block = self._chunk_of(self.offset + f)
            take = min(stop - f, a + len(block) - (self.offset + f))
            out[f - start : f - start + take] = block[self.offset + f - a : self.offset + f - a + take]
            f += take
        return out

    def frame_name(self, index: int) -> str:
        return f"frame {self.offset + index}"


def open_decoded(
    path: str | os.PathLike[str], model: str | os.PathLike[str] | None = None,
    start: int = 0, stop: int | None = None,
) -> MeshSequence:
    """The stream's frames ``start:stop`` as a lazy sequence (decoded as they are read)."""
    stream = open_stream(path)
    bundle = resolve_model(model, stream)
    topology = stream.topology()
    if bundle is not None:
        stream.check(topology_hash=bundle.topology_hash, model_hash=bundle.decoder_hash,
                     latent_shape=bundle.latent_shape)
        topology = topology or bundle.topology
    if topology is None:
        raise InputError("this stream stores no mesh: give the model bundle that made it with -m",
                         os.fspath(path))
    n = stream.header.n_frames
    stop = n if stop is None else stop
    if not 0 <= start < stop <= n:
        raise InputError(f"frames {start}:{stop} are outside 0:{n}", os.fspath(path))
    decode = None if bundle is None else bundle.decode
    source = StreamSource(stream, decode, topology, start, stop)
    return MeshSequence(topology=topology, source=source, frame_rate=stream.header.frame_rate,
                        name=os.fspath(path))
