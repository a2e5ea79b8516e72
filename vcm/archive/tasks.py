"""The units of work of a batch: inspect a source, choose (and fit) the model of a topology,
compress and verify one cache, probe a worker.

Each runs the same way in-process and on a Dask worker: plain picklable arguments in, a plain
dict out (``{"ok": True, ...}`` or ``{"ok": False, "reason": one line}``), never raising for
a problem with its input, so one bad cache (including a reader that calls ``sys.exit``) fails
alone. They write only files of their own (a stream, a model) and never the manifest.
Messages go to ``log`` when given, else into the result's ``"log"`` list for the client.
"""

from __future__ import annotations

import inspect
import os
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vcm.errors import InputError, VcmError
from vcm.formats import MeshSequence, atomic_write, read_sequence
from vcm.formats.sequence import DEFAULT_CHUNK
from vcm.model_choice import choose_model, measure_stream, verify_stream
from vcm.pipeline import compress_sequence, parse_error, resolve_model

#: The longest chunk the codec's automatic length gives (kept as the package's public name).
#: The archive passes no chunk length: streams take the codec's automatic one, as `vcm
#: compress` does (shorter at large meshes: 4 frames at 677k vertices, where an explicit 64
#: passed the decoding cap and the archive failed every such cache).
CHUNK = DEFAULT_CHUNK


@dataclass(frozen=True)
class Settings:
    """What every task of one run needs to know (picklable: it travels to the workers)."""

    topology: str | None = None
    max_error: float | None = None
    max_error_percent: float = 0.1
    time_budget: float | None = None
    epochs: int | None = None
    config: dict[str, Any] | None = None
    #: ``auto`` (by estimated total), ``none``, ``pca`` or ``ae`` (vcm.model_choice).
    model_kind: str = "auto"
    #: Threads of the codec (None: all usable cores); lossless: bit-exact float32 streams.
    threads: int | None = None
    lossless: bool = False
    embed_model: bool = False
    keep_encoders: bool = False
    #: torch threads for training on a worker (None: leave the process's setting alone).
    torch_threads: int | None = None


def encoder_file(topology_hash: str) -> str:
    """Where, relative to the archive, a run keeps the full (encoding) bundle it trained for a
    topology until it finishes: what lets a rerun after a crash reuse the model. Not a
    ``.vcmm`` name, so nothing that searches ``models/`` for decoders picks it up."""
    return os.path.join("models", f".encoder-{topology_hash[:16]}.vcmm.partial")


def failure_reason(err: BaseException) -> str:
    """One line for any failure of a reader, the codec or a worker."""
    if isinstance(err, VcmError):
        return str(err)
    if isinstance(err, SystemExit):
        # meshio prints its complaint and calls sys.exit on some malformed files.
        return f"the file's reader gave up (it called sys.exit({err.code})): not a readable file"
    if isinstance(err, MemoryError):
        return "out of memory"
    text = str(err).strip().splitlines()
    return f"unexpected {type(err).__name__}" + (f": {text[0]}" if text else "")


def _collector(log: Callable[[str], None] | None) -> tuple[Callable[[str], None], list[str]]:
    lines: list[str] = []
    return (log if log is not None else lines.append), lines


def open_source(source: str, topology: str | None) -> MeshSequence:
    """Open a source; any failure of its reader (``sys.exit`` included) as :class:`InputError`."""
    try:
        return read_sequence(source, topology=topology)
    except VcmError:
        raise
    except (Exception, SystemExit) as err:
        raise InputError(failure_reason(err), source) from None


# --------------------------------------------------------------------------- inspect
def inspect_source(source: str, settings: Settings,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Open a source: its topology hash, frame and vertex counts."""
    try:
        seq = open_source(source, settings.topology)
        return {"ok": True, "topology_hash": seq.topology.hash(), "frames": seq.n_frames,
                "vertices": seq.n_vertices}
    except (Exception, SystemExit) as err:
        return {"ok": False, "reason": failure_reason(err)}


# --------------------------------------------------------------------------- choose
def _bound(seq: MeshSequence, settings: Settings) -> tuple[float, float]:
    """The cache's error bound (0.0 when lossless) and its bounding-box diagonal."""
    lo, hi = seq.bbox()
    diag = float(np.linalg.norm(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
    if settings.lossless:
        return 0.0, diag
    if settings.max_error is not None:
        return float(settings.max_error), diag
    bound = parse_error(f"{settings.max_error_percent!r}%", lo, hi)
    if bound is None or not bound > 0:
        raise InputError("cannot derive an error bound from a zero-size bounding box; give "
                         "max_error", seq.name or None)
    return bound, diag


def choose_model_task(topology_hash: str, members: Sequence[tuple[str, str, list[int]]],
                      directory: str, settings: Settings,
                      log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Decide the model of one topology (:func:`vcm.model_choice.choose_model`) over the caches
    ``members`` (``(source, name, signature)``, the first the largest): that cache is archived
    first without a model (its stream is the measurement, and is kept when no model wins);
    a chosen model is written to ``models/`` (and its encoder to :func:`encoder_file`).

    Result: ``kind``, ``model`` / ``encoder`` (paths relative to the archive, None for none),
    ``estimates``, ``summary``, ``entry`` (the first cache's model-free manifest row) or, when
    that cache failed, ``failed_source`` and ``reason`` (the client tries the next one)."""
    say, lines = _collector(log)
    source, name, signature = members[0]
    first = compress_cache(source, name, topology_hash, None, "", signature, directory, settings,
                           log=say)
    if not first["ok"]:
        return {"ok": False, "failed_source": source, "reason": first["reason"], "log": lines}
    try:
        seq = open_source(source, settings.topology)
        sources, counts = [source], [seq.n_frames]
        for src, _, _ in members[1:]:
            try:
                sources.append(src)
                counts.append(open_source(src, settings.topology).n_frames)
            except VcmError:
                sources.pop()  # it fails alone in its own compress task

        def sample(indices: Sequence[list[int]]) -> np.ndarray:
            # One cache open at a time: memory is the frames asked for, not the caches.
            parts: list[np.ndarray] = []
            for src, idx in zip(sources, indices, strict=True):
                if not idx:
                    continue
                try:
                    s = seq if src == source else open_source(src, settings.topology)
                    parts.extend([s.read(i, i + 1) for i in idx])
                except (Exception, SystemExit) as err:
                    # A cache that cannot be read fails alone in its own compress task.
                    say(f"left out of fitting: {os.path.basename(src)}: {failure_reason(err)}")
            if not parts:
                raise VcmError("no frames of this topology could be read for fitting")
            return np.concatenate(parts)

        sizes = measure_stream(os.path.join(directory, first["entry"]["stream"]))
        trial = seq.read(sizes.trial_first, sizes.trial_first + sizes.trial_frames)
        bound = float(first["entry"]["max_error_bound"])
        choice = choose_model(seq.topology, counts, sample, sizes, trial, bound,
                              frame_rate=seq.frame_rate, model_kind=settings.model_kind,
                              config=settings.config, epochs=settings.epochs,
                              time_budget=settings.time_budget, torch_threads=settings.torch_threads,
                              threads=settings.threads, log=say)
        out: dict[str, Any] = {"ok": True, "kind": choice.kind, "model": None, "encoder": None,
                               "estimates": [e.to_dict() for e in choice.estimates],
                               "summary": choice.summary(), "entry": first["entry"],
                               "step": choice.step,
                               "seconds": choice.seconds_training, "log": lines}
        if choice.model is not None:
            bundle = choice.model
            rel = os.path.join("models", f"{bundle.decoder_hash[:16]}.vcmm")
            if choice.kind == "ae":
                # The full bundle first: what a rerun after a crash reuses.
                encoder_rel = encoder_file(topology_hash)
                bundle.save(os.path.join(directory, encoder_rel))
                write_model_file(bundle, os.path.join(directory, rel), settings.keep_encoders)
                out["encoder"] = encoder_rel
            else:  # a PCA bundle encodes as well as it decodes: one file
                bundle.save(os.path.join(directory, rel))
                out["encoder"] = rel
            out["model"] = rel
        return out
    except (Exception, SystemExit) as err:
        return {"ok": False, "reason": failure_reason(err), "log": lines}


def write_model_file(bundle: Any, path: str, keep_encoder: bool) -> None:
    """The bundle the archive keeps: decoder only, or the full one with ``keep_encoder``."""
    if keep_encoder:
        bundle.save(path)
    else:
        with atomic_write(path) as f:
            f.write(bundle.decoder_only_bytes())


# --------------------------------------------------------------------------- compress
_BUNDLES: dict[tuple[str, int, int], Any] = {}


def load_bundle(path: str) -> Any:
    """A bundle, loaded once per process (a worker compresses many caches with one model)."""
    st = os.stat(path)
    key = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
    if key not in _BUNDLES:
        while len(_BUNDLES) >= 2:
            _BUNDLES.pop(next(iter(_BUNDLES)))
        _BUNDLES[key] = resolve_model(path)
    return _BUNDLES[key]


def _optional(fn: Callable[..., Any], **kwargs: Any) -> dict[str, Any]:
    """The keyword arguments ``fn`` accepts (``threads``, ``lossless`` land in the pipeline in
    steps; until one has, it is left out)."""
    accepted = inspect.signature(fn).parameters
    return {k: v for k, v in kwargs.items() if k in accepted}


def compress_stream(seq: MeshSequence, bundle: Any | None, path: str, bound: float,
                    settings: Settings, step: float | None = None) -> Any:
    """The one call into compression (through :mod:`vcm.pipeline`, as `vcm compress` does): an
    error-bounded stream of ``seq`` at ``path`` (lossless when ``bound`` is 0), with ``bundle``
    or no model, at latent ``step`` (None: the codec searches it); returns the codec's report
    (``bpvf``, ``mean_error``)."""
    extra = _optional(compress_sequence, threads=settings.threads, lossless=settings.lossless)
    if settings.lossless and "lossless" not in extra:
        raise InputError("lossless archiving needs a codec with lossless streams (not in this vcm)")
    return compress_sequence(seq, path, model=bundle, model_kind="none",
                             max_error=None if settings.lossless else float(bound),
                             step=step if bundle is not None else None, chunk_frames=None,
                             embed_model=settings.embed_model and bundle is not None,
                             **extra).report


def compress_cache(source: str, name: str, topology_hash: str, encoder_path: str | None,
                   model_rel: str, signature: list[int], directory: str, settings: Settings,
                   step: float | None = None,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Compress one cache into ``directory/<name>.vcm`` with the bundle at ``encoder_path``
    (None: no model) at latent ``step`` (None: searched), decode it again and compare with the
    source; the result's ``entry`` is the manifest row. The stream is written under a
    temporary name and takes its place only once verified, so an older verified stream is
    never replaced by a bad one."""
    say, lines = _collector(log)
    stream_rel = f"{name}.vcm"
    final = os.path.join(directory, stream_rel)
    tmp = os.path.join(directory, f".{name}.{uuid.uuid4().hex[:8]}.vcm.partial")
    t0 = time.perf_counter()
    try:
        seq = open_source(source, settings.topology)
        if seq.topology.hash() != topology_hash:
            raise InputError("the cache changed while the batch ran (another topology now)",
                             source)
        bundle = load_bundle(encoder_path) if encoder_path else None
        bound, diag = _bound(seq, settings)
        say(f"{name}: {seq.n_frames} frames x {seq.n_vertices} vertices, "
            + ("lossless" if settings.lossless else f"bound {bound:.4g}")
            + (f", model {model_rel}" if model_rel else ", no model"))
        report = compress_stream(seq, bundle, tmp, bound, settings, step)
        t1 = time.perf_counter()
        worst = verify_stream(tmp, bundle, seq, threads=settings.threads)
        if not worst <= bound * (1 + 1e-6):
            raise VcmError(f"verification failed: decoded error {worst:.4g} exceeds the bound "
                           f"{bound:.4g}; stream removed", source)
        size = os.path.getsize(tmp)
        os.replace(tmp, final)
        entry = {"source": source, "signature": list(signature), "name": name,
                 "stream": stream_rel, "model": model_rel, "topology_hash": topology_hash,
                 "frames": seq.n_frames, "vertices": seq.n_vertices, "source_bytes": signature[1],
                 "stream_bytes": size, "bpvf": report.bpvf, "max_error_bound": bound,
                 "max_error": worst, "mean_error": report.mean_error, "bbox_diagonal": diag,
                 "seconds": round(time.perf_counter() - t0, 2),
                 "verify_seconds": round(time.perf_counter() - t1, 2), "verified": True}
        return {"ok": True, "entry": entry, "log": lines}
    except (Exception, SystemExit) as err:
        return {"ok": False, "reason": failure_reason(err), "log": lines}
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# --------------------------------------------------------------------------- probe
def probe_worker(paths: Sequence[str], directory: str, token_file: str, token: str) -> list[str]:
    """On a worker: what it cannot do of what the batch needs (read every source and given
    model, see the client's token file in the archive folder, write there)."""
    problems = []
    unreadable = [p for p in paths if not os.access(p, os.R_OK)]
    if unreadable:
        more = f" (and {len(unreadable) - 1} more)" if len(unreadable) > 1 else ""
        problems.append(f"cannot read {unreadable[0]}{more}")
    try:
        with open(os.path.join(directory, token_file)) as f:
            seen = f.read().strip()
        if seen != token:
            problems.append(f"{directory} is another folder there (the client's token file "
                            "has other contents)")
    except OSError as err:
        problems.append(f"cannot see the client's files in {directory} ({err.strerror})")
    probe = os.path.join(directory, "models", f".probe-{uuid.uuid4().hex[:8]}")
    try:
        with open(probe, "w") as f:
            f.write("ok")
        os.unlink(probe)
    except OSError as err:
        problems.append(f"cannot write to {os.path.dirname(probe)} ({err.strerror})")
    return problems
