"""The units of work of a batch: inspect a source, fit a model for a topology, compress and
verify one cache, probe a worker.

Each runs the same way in-process and on a Dask worker: plain picklable arguments in, a plain
dict out (``{"ok": True, ...}`` or ``{"ok": False, "reason": one line}``), never raising for
a problem with its input, so one bad cache (including a reader that calls ``sys.exit``) fails
alone. They write only files of their own (a stream, a model) and never the manifest.
Messages go to ``log`` when given, else into the result's ``"log"`` list for the client.
"""

from __future__ import annotations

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

#: Frames per stream chunk (and per verification block).
CHUNK = DEFAULT_CHUNK
#: Cap on the frames a topology's model is trained on (bytes of float32 positions).
TRAIN_BYTES_CAP = 512 * 2**20
#: Architecture of the models ``archive`` trains when none is given: a compact network
#: (``basis_size`` 8, at most 12 neighbours, narrow channels). The streams are error-bounded,
#: so a weaker model costs some residual bits, while the decoder is stored once per topology
#: and at the default architecture outweighs the streams of a few caches (docs/archive.md).


@dataclass(frozen=True)
class Settings:
    """What every task of one run needs to know (picklable: it travels to the workers)."""

    topology: str | None = None
    max_error: float | None = None
    max_error_percent: float = 0.1
    time_budget: float | None = None
    epochs: int | None = None
    config: dict[str, Any] | None = None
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


# --------------------------------------------------------------------------- fit
def training_frames(sources: Sequence[str], settings: Settings
                    ) -> tuple[np.ndarray | None, Any, dict[str, str]]:
    """Frames of all caches of one topology, evenly thinned to :data:`TRAIN_BYTES_CAP`, the
    topology, and ``{source: error}`` for caches that could not be read (left out)."""
    seqs, bad = [], {}
    for src in sources:
        try:
            seqs.append((src, open_source(src, settings.topology)))
        except VcmError as err:
            bad[src] = str(err)
    if not seqs:
        return None, None, bad
    total = sum(s.n_frames for _, s in seqs)
    cap = max(16, TRAIN_BYTES_CAP // (seqs[0][1].n_vertices * 12))
    stride = max(1, -(-total // cap))
    parts = []
    for src, s in seqs:
        mine = []
        try:
            for start, block in s.chunks(256):
                keep = [i for i in range(len(block)) if (start + i) % stride == 0]
                mine.append(block[keep])
        except (Exception, SystemExit) as err:
            bad[src] = failure_reason(err)
            continue
        parts.extend(mine)
    return (np.concatenate(parts) if parts else None), seqs[0][1].topology, bad


def fit_model(topology_hash: str, sources: Sequence[str], directory: str, settings: Settings,
              log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train the model for one topology on the frames of its caches and write it: first the
    full bundle to :func:`encoder_file` (what a rerun after a crash reuses), then
    ``models/<model hash[:16]>.vcmm`` (decoder only unless ``keep_encoders``)."""
    say, lines = _collector(log)
    try:
        frames, topo, unreadable = training_frames(sources, settings)
        if frames is None:
            return {"ok": False, "reason": "none of its caches could be read",
                    "unreadable": unreadable, "log": lines}
        if topo.hash() != topology_hash:
            raise VcmError("the caches changed while the batch ran (another topology now)")
        if settings.torch_threads:
            import torch

            torch.set_num_threads(settings.torch_threads)
        from vcm.models.config import ModelConfig
        from vcm.models.training import train

        say(f"training a model for topology {topology_hash[:12]} ({frames.shape[1]} vertices) "
            f"on {len(frames)} frames of {len(sources) - len(unreadable)} cache(s)")
        cfg = ModelConfig.from_dict(settings.config or {})  # the ModelConfig defaults
        t0 = time.perf_counter()
        bundle = train(frames, topo, cfg, epochs=settings.epochs, time_budget=settings.time_budget,
                       progress=False, float16=True, log=say)
        if settings.epochs is not None:  # reproducible: the same bytes on every worker and run
            bundle = bundle.without_timings()
        encoder_rel = encoder_file(topology_hash)
        bundle.save(os.path.join(directory, encoder_rel))
        rel = os.path.join("models", f"{bundle.decoder_hash[:16]}.vcmm")
        write_model_file(bundle, os.path.join(directory, rel), settings.keep_encoders)
        return {"ok": True, "model": rel, "encoder": encoder_rel, "unreadable": unreadable,
                "seconds": round(time.perf_counter() - t0, 1), "log": lines}
    except (Exception, SystemExit) as err:
        return {"ok": False, "reason": failure_reason(err), "unreadable": {}, "log": lines}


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
    from vcm.models.bundle import ModelBundle

    st = os.stat(path)
    key = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
    if key not in _BUNDLES:
        while len(_BUNDLES) >= 2:
            _BUNDLES.pop(next(iter(_BUNDLES)))
        _BUNDLES[key] = ModelBundle.load(path)
    return _BUNDLES[key]


def compress_stream(seq: MeshSequence, bundle: Any, path: str, bound: float,
                    settings: Settings) -> Any:
    """The one call into compression (through :mod:`vcm.pipeline`, like `vcm compress -m`): an
    error-bounded stream of ``seq`` at ``path``; returns the codec's report (``bpvf``,
    ``mean_error``)."""
    from vcm.pipeline import compress_sequence

    return compress_sequence(seq, path, model=bundle, max_error=float(bound), chunk_frames=CHUNK,
                             embed_model=settings.embed_model).report


def verify_stream(path: str, bundle: Any, seq: MeshSequence) -> float:
    """Decode the whole stream again and return the largest coordinate error vs the source."""
    from vcm.codec import open_stream

    worst = 0.0
    # The stream was written with CHUNK-frame chunks, so its blocks line up with the source's.
    decoded = open_stream(path).frames(bundle.decode, topology=bundle.topology)
    for start, block in seq.chunks(CHUNK):
        start2, dec = next(decoded, (None, None))
        if start != start2 or dec.shape != block.shape:
            raise VcmError("verification failed: the stream's frames do not line up with the "
                           "source", seq.name)
        worst = max(worst, float(np.abs(dec.astype(np.float64) - block).max(initial=0.0)))
    if next(decoded, None) is not None:
        raise VcmError("verification failed: the stream has more frames than the source",
                       seq.name)
    return worst


def compress_cache(source: str, name: str, topology_hash: str, encoder_path: str, model_rel: str,
                   signature: list[int], directory: str, settings: Settings,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Compress one cache into ``directory/<name>.vcm`` with the bundle at ``encoder_path``,
    decode it again and compare with the source; the result's ``entry`` is the manifest row.
    The stream is written under a temporary name and takes its place only once verified, so
    an older verified stream is never replaced by a bad one."""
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
        bundle = load_bundle(encoder_path)
        lo, hi = seq.bbox()
        diag = float(np.linalg.norm(hi - lo))
        bound = (settings.max_error if settings.max_error is not None
                 else settings.max_error_percent / 100 * diag)
        if not bound > 0:
            raise InputError("cannot derive an error bound from a zero-size bounding box; give "
                             "max_error", source)
        say(f"{name}: {seq.n_frames} frames x {seq.n_vertices} vertices, bound {bound:.4g}")
        report = compress_stream(seq, bundle, tmp, bound, settings)
        worst = verify_stream(tmp, bundle, seq)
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
                 "seconds": round(time.perf_counter() - t0, 2), "verified": True}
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
