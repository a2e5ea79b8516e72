"""The preview mode: a stream at a *mean*-error target, coded the way that is smallest whole.

:func:`compress_to_mean_error` (``vcm compress --mean-error 0.5%``) codes the sequence each
way that can meet the target and keeps the one whose **self-contained size** is smallest: the
stream plus whatever model bytes its decoder needs, counted once. The model is embedded in the
stream (the PCA basis as :func:`~vcm.pipeline.compress_sequence` stores it, the autoencoder's
``decoder_only_bytes``), so the self-contained size is the size of the one file written and
``vcm decompress`` needs nothing else. The candidates:

- **none**: the model-free error-bounded coder at the coarsest max-error bound whose measured
  mean error meets the target (a few coding passes; :func:`search_bound`);
- **pca K=k latents** / **pca K=k + residual**: a basis fitted on the sequence, latents alone at
  the mean-error target, or with the error-bounded residual at a searched bound;
- **ae latents** / **ae + residual**: the same with the autoencoder given as ``model``.

Every candidate's size and errors are measured by coding the whole sequence (none is
estimated); a candidate whose model bytes alone exceed the best total so far cannot win and
is skipped with that reason, as is a latents-only candidate whose model cannot reach the
target. The written stream is decoded once more and its mean error checked against the target.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

from vcm.errors import InputError
from vcm.formats import MeshSequence
from vcm.formats.atomic import atomic_write
from vcm.pipeline.bounds import parse_error
from vcm.pipeline.compressing import compress_sequence
from vcm.pipeline.decoding import open_decoded
from vcm.pipeline.models import fit_pca

#: PCA sizes tried (those below the frame count), smallest first: a larger basis costs more.
PREVIEW_PCA_COMPONENTS = (4, 8, 16, 32)
#: Coding passes of one bound search at most.
SEARCH_PASSES = 5
#: A searched bound is good enough once its mean error is within this share below the target.
SEARCH_TOLERANCE = 0.03
#: A bound search stops once a pass is this many times the best total of another candidate.
HOPELESS = 1.3
#: First guess of mean error / max-error bound (uniform rounding in a cube of half-side E
#: gives a mean distance of about 0.96 E; prediction makes it a little less).
FIRST_RATIO = 0.9
#: A latents-only stream that misses the target by less than this factor is coded once more,
#: aiming lower.
LATENT_RETRY = 1.2
#: Frames decoded at a time when the written stream is checked.
CHECK_FRAMES = 64


@dataclass
class Candidate:
    """One way of coding the sequence, as measured (or why it was not tried)."""

    name: str
    kind: str  #: "none", "pca" or "ae"
    total_bytes: int = 0  #: self-contained: the stream, its embedded model included
    model_bytes: int = 0  #: of which the embedded model (PCA basis / decoder)
    mean_error: float = math.nan
    max_error: float = math.nan
    mean_error_pct: float = math.nan
    max_error_pct: float = math.nan
    bound: float | None = None  #: the max-error bound (None: latents only, no bound)
    met: bool = False
    note: str = ""
    data: bytes | None = field(default=None, repr=False)

    def bpvf(self, frames: int, vertices: int) -> float:
        """Self-contained bits per vertex per frame over ``frames`` frames."""
        return 8.0 * self.total_bytes / max(frames * vertices, 1)


@dataclass
class PreviewResult:
    """What :func:`compress_to_mean_error` tried, chose, wrote and checked."""

    target: float  #: mean-error target in data units
    target_pct: float  #: the same in % of the bounding-box diagonal
    candidates: list[Candidate]
    chosen: Candidate
    checked_mean_error: float  #: mean error of the written stream, decoded again
    frames: int
    vertices: int

    @property
    def checked_mean_error_pct(self) -> float:
        """:attr:`checked_mean_error` in % of the bounding-box diagonal."""
        return self.target_pct * self.checked_mean_error / self.target

    def table(self) -> str:
        """The candidates as aligned text lines, the chosen one marked."""
        lines = []
        for c in self.candidates:
            mark = "*" if c is self.chosen else " "
            if not c.total_bytes:
                lines.append(f"{mark} {c.name:<22} skipped: {c.note}")
                continue
            bound = "no bound" if c.bound is None else f"bound {c.bound:.4g}"
            met = "meets" if c.met else "MISSES"
            lines.append(
                f"{mark} {c.name:<22} {c.total_bytes:>11,d} B  {c.bpvf(self.frames, self.vertices):8.4f} bpvf  "
                f"mean {c.mean_error_pct:.4f} %  max {c.max_error_pct:.4f} %  ({bound}, model "
                f"{c.model_bytes:,d} B; {met} the target){'; ' + c.note if c.note else ''}")
        return "\n".join(lines)


def _measure(seq: MeshSequence, name: str, kind: str, bundle: Any | None, target: float,
             threads: int | None, **target_or_bound: Any) -> Candidate:
    """Code the whole sequence one way (into memory) and record size and errors."""
    buf = io.BytesIO()
    if bundle is None:
        choice = compress_sequence(seq, buf, model_kind="none", threads=threads, **target_or_bound)
        model_bytes = 0
    else:
        choice = compress_sequence(seq, buf, model=bundle, embed_model=True, threads=threads,
                                   **target_or_bound)
        model_bytes = len(bundle.decoder_only_bytes())
    r = choice.report
    data = buf.getvalue()
    return Candidate(name, kind, len(data), model_bytes, r.mean_error, r.max_error, r.mean_error_pct,
                     r.max_error_pct, target_or_bound.get("max_error"),
                     met=r.mean_error <= target, data=data)


def search_bound(seq: MeshSequence, target: float, *, name: str = "none", kind: str = "none",
                 bundle: Any | None = None, ratio: float = FIRST_RATIO, threads: int | None = None,
                 passes: int = SEARCH_PASSES, beat: int | None = None,
                 progress: Callable[[str], None] | None = None) -> Candidate:
    """The coarsest max-error bound (within :data:`SEARCH_TOLERANCE`) whose measured mean
    error over the whole sequence is at most ``target``, with ``bundle`` as the model (None:
    model-free). ``ratio``: the guess of mean error / bound to start from. Each pass codes
    the sequence; the step to the next bound is the secant through the measured ratio, kept
    inside the bracket of bounds already found too tight and too loose.

    ``beat``: the smallest total found by another candidate; the search stops as soon as a
    pass is :data:`HOPELESS` times larger than it (the bound moves a few % per pass near the
    target and the size with it, so such a stream cannot come down to it).

    Returns the smallest stream that met the target, or the last one tried (``met`` False)
    when none did. Raises the codec's :class:`InputError` where the bound would be finer than
    float32 coordinates resolve.
    """
    bound = target / ratio
    ok_bound, bad_bound = 0.0, math.inf
    best: Candidate | None = None
    last: Candidate | None = None
    for _ in range(passes):
        cand = _measure(seq, name, kind, bundle, target, threads, max_error=bound)
        last = cand
        if progress:
            progress(f"{name}: bound {bound:.4g} -> mean {cand.mean_error:.4g} (target {target:.4g}), "
                     f"{cand.total_bytes:,d} B")
        if cand.met:
            if best is None or cand.total_bytes < best.total_bytes:
                best = cand
            ok_bound = max(ok_bound, bound)
            if cand.mean_error >= (1 - SEARCH_TOLERANCE) * target:
                break
        else:
            bad_bound = min(bad_bound, bound)
        if beat is not None and cand.total_bytes > HOPELESS * beat:
            cand.note = f"stopped: {cand.total_bytes / beat:.2f}x the best so far ({beat:,d} B)"
            break
        # The mean error grows about linearly with the bound: aim just below the target.
        step = target * (1 - SEARCH_TOLERANCE / 2) / max(cand.mean_error, 1e-30)
        nxt = bound * min(max(step, 0.25), 4.0)
        if not ok_bound < nxt < bad_bound:
            nxt = math.sqrt(ok_bound * bad_bound) if ok_bound > 0 and math.isfinite(bad_bound) else (
                bound * 0.7 if nxt >= bad_bound else bound * 1.5)
        if abs(nxt - bound) <= 1e-4 * bound:
            break
        bound = nxt
    assert last is not None
    return best if best is not None else last


def _skipped(name: str, kind: str, note: str) -> Candidate:
    return Candidate(name, kind, note=note)


def _model_candidates(seq: MeshSequence, target: float, bundle: Any, label: str, kind: str,
                      cands_so_far: list[Candidate], ratio: float, threads: int | None,
                      progress: Callable[[str], None] | None) -> list[Candidate]:
    """A model's two candidates: latents alone at the target, and with the residual layer."""
    best = _best(cands_so_far)
    model_bytes = len(bundle.decoder_only_bytes())
    if best is not None and model_bytes >= best.total_bytes:
        note = f"its model alone is {model_bytes:,d} B, more than the best so far ({best.total_bytes:,d} B)"
        return [_skipped(f"{label} latents", kind, note), _skipped(f"{label} + residual", kind, note)]
    out = []
    try:
        cand = _measure(seq, f"{label} latents", kind, bundle, target, threads, mean_error=target)
        if not cand.met and cand.mean_error < LATENT_RETRY * target:
            # The codec's step search lands near the target, not always under it: aim lower once.
            aim = target * target / cand.mean_error * (1 - SEARCH_TOLERANCE / 2)
            cand = _measure(seq, cand.name, kind, bundle, target, threads, mean_error=aim)
        if progress:
            progress(f"{cand.name}: mean {cand.mean_error:.4g}, {cand.total_bytes:,d} B")
        out.append(cand)
    except InputError as err:  # the model's own error is above the target
        out.append(_skipped(f"{label} latents", kind, str(err)))
    try:
        beat = _best(cands_so_far + out)
        out.append(search_bound(seq, target, name=f"{label} + residual", kind=kind, bundle=bundle,
                                ratio=ratio, threads=threads, progress=progress,
                                beat=None if beat is None else beat.total_bytes))
    except InputError as err:  # a bound finer than float32 resolves
        out.append(_skipped(f"{label} + residual", kind, str(err)))
    return out


def _best(cands: list[Candidate]) -> Candidate | None:
    met = [c for c in cands if c.met and c.data is not None]
    return min(met, key=lambda c: c.total_bytes) if met else None


def _keep_best(cands: list[Candidate]) -> None:
    """Drop the bytes of every stream but the best so far (memory: two streams at most)."""
    best = _best(cands)
    for c in cands:
        if c is not best:
            c.data = None


def check_mean_error(data: bytes, seq: MeshSequence, threads: int | None = None) -> float:
    """Mean per-vertex distance between the stream ``data`` decoded and ``seq`` (chunk by chunk)."""
    decoded = open_decoded(data, threads=threads)
    total = 0.0
    for start in range(0, seq.n_frames, CHECK_FRAMES):
        stop = min(seq.n_frames, start + CHECK_FRAMES)
        diff = decoded.read(start, stop).astype(np.float64) - seq.read(start, stop)
        total += float(np.linalg.norm(diff, axis=-1).sum())
    return total / (seq.n_frames * seq.n_vertices)


def compress_to_mean_error(
    seq: MeshSequence,
    out: str | os.PathLike[str] | IO[bytes],
    mean_error: str | float,
    *,
    model: Any | None = None,
    kinds: tuple[str, ...] = ("none", "pca", "ae"),
    pca_components: tuple[int, ...] = PREVIEW_PCA_COMPONENTS,
    threads: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> PreviewResult:
    """Write to ``out`` the smallest self-contained stream of ``seq`` whose mean per-vertex
    error meets ``mean_error`` (data units, or ``"P%"`` of the bounding-box diagonal).

    Args:
        model: an autoencoder (or PCA) bundle for this topology, tried as the ``ae`` candidates
            (its decoder embedded in the stream and counted).
        kinds: which of ``"none"``, ``"pca"``, ``"ae"`` to try.
        pca_components: the PCA sizes tried (those below the frame count).
    Raises:
        InputError: a target that is not positive, one finer than float32 coordinates resolve,
            or one no candidate meets (each candidate's reason in the message).
    """
    lo, hi = seq.bbox()
    target = parse_error(mean_error, lo, hi)
    assert target is not None
    diag = float(np.linalg.norm(np.asarray(hi, np.float64) - lo)) or 1.0
    unknown = set(kinds) - {"none", "pca", "ae"}
    if unknown or not kinds:
        raise InputError(f"candidate kinds must be among none, pca, ae; got {', '.join(kinds) or 'none'}")
    if "ae" in kinds and model is not None:
        model.check_topology(seq.topology, what=seq.name or None)
    cands: list[Candidate] = []
    ratio = FIRST_RATIO
    if "none" in kinds:
        try:
            none = search_bound(seq, target, threads=threads, progress=progress)
        except InputError as err:
            raise InputError(f"a mean error of {target:.4g} ({100 * target / diag:.3g} % of the bbox "
                             f"diagonal) is finer than a bounded stream resolves ({err}); use --lossless "
                             "for bit-exact frames") from None
        cands.append(none)
        _keep_best(cands)
        if none.met and none.bound:
            ratio = none.mean_error / none.bound
    if "pca" in kinds:
        smallest_basis = 0
        sizes = [k for k in pca_components if k < seq.n_frames]
        for i, k in enumerate(sizes):
            best = _best(cands)
            if best is not None and smallest_basis >= best.total_bytes:  # a larger K cannot win either
                note = (f"a basis is at least {smallest_basis:,d} B, more than the best so far "
                        f"({best.total_bytes:,d} B)")
                cands.append(_skipped("pca K=" + "/".join(map(str, sizes[i:])), "pca", note))
                break
            bundle = fit_pca(seq, k=k)
            smallest_basis = smallest_basis or len(bundle.decoder_only_bytes())
            cands += _model_candidates(seq, target, bundle, f"pca K={k}", "pca", cands, ratio, threads,
                                       progress)
            _keep_best(cands)
    if "ae" in kinds and model is not None:
        label = "ae" if getattr(model, "kind", "ae") != "pca" else f"given pca K={model.k}"
        cands += _model_candidates(seq, target, model, label, "ae", cands, ratio, threads, progress)
    chosen = _best(cands)
    if chosen is None:
        reasons = "; ".join(f"{c.name}: {c.note or f'mean {c.mean_error:.4g}'}" for c in cands)
        raise InputError(f"no coding met a mean error of {target:.4g} ({100 * target / diag:.3g} % of the bbox "
                         f"diagonal): {reasons}")
    assert chosen.data is not None
    checked = check_mean_error(chosen.data, seq, threads)
    if checked > target * (1 + 1e-6):  # the encoder's figure is the decoder's: a bug if not
        raise RuntimeError(f"decoded mean error {checked:.6g} exceeds the target {target:.6g}")
    if hasattr(out, "write"):
        out.write(chosen.data)  # type: ignore[union-attr]
    else:
        with atomic_write(out) as f:
            f.write(chosen.data)
    _keep_best(cands)
    return PreviewResult(target, 100 * target / diag, cands, chosen, checked, seq.n_frames, seq.n_vertices)
