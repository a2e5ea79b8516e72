"""Batch archival of mesh-sequence caches: one model per topology, one verified stream per cache.

This is the application layer behind ``vcm archive``: it composes :mod:`vcm.formats` (reading
caches), :mod:`vcm.models` (training or loading one autoencoder per topology) and
:mod:`vcm.codec` (error-bounded streams), and keeps a manifest so that a rerun only does what
is missing. Guarantees, in order of importance:

- **nothing is lost**: sources are only read; a stream is recorded in the manifest only after
  it was decoded again and every coordinate compared with the source (within the bound);
- **bounded error**: every stream is error-bounded (``max_error``, or a share of each cache's
  bounding-box diagonal), so the archive is usable whatever the model's quality;
- **restartable**: the manifest is rewritten (atomically) after every cache, and a cache whose
  source is unchanged (same size and modification time) and whose stream is in place is skipped;
- **one bad cache does not stop the batch**: its error is recorded and the others go on.

Layout of an archive directory (``manifest.json`` is specified in docs/format.md §5)::

    ARCHIVE/manifest.json
    ARCHIVE/models/<model hash[:16]>.vcmm   one per topology (unless given with models=...)
    ARCHIVE/<name>.vcm                      one per cache
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vcm.errors import InputError, VcmError
from vcm.formats import MeshSequence, atomic_write, read_sequence

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "vcm-archive"
MANIFEST_VERSION = 1
#: Default bound: 0.1 % of each cache's bounding-box diagonal on every coordinate.
DEFAULT_MAX_ERROR_PERCENT = 0.1
#: Architecture of the models ``archive`` trains when none is given: a compact network
#: (``basis_size`` 8, at most 12 neighbours, narrow channels). The streams are error-bounded,
#: so a weaker model costs some residual bits, while the decoder is stored once per topology
#: and at the default architecture outweighs the streams of a few caches (docs/archive.md).
ARCHIVE_CONFIG = {"channels": [16, 16, 32, 32], "basis_size": 8, "max_neighbors": 12}
#: Frames per stream chunk (and per verification block).
CHUNK = 64
#: Cap on the frames a topology's model is trained on (bytes of float32 positions).
TRAIN_BYTES_CAP = 512 * 2**20


@dataclass
class ArchiveEntry:
    """One archived cache (a row of the manifest's ``entries``)."""

    source: str
    signature: list[int]
    name: str
    stream: str
    model: str
    topology_hash: str
    frames: int
    vertices: int
    source_bytes: int
    stream_bytes: int
    bpvf: float
    max_error_bound: float
    max_error: float
    mean_error: float
    bbox_diagonal: float
    seconds: float
    verified: bool = True


@dataclass
class ArchiveResult:
    """What :func:`archive` did: new and skipped entries, failures, models trained/used."""

    directory: str
    written: list[ArchiveEntry] = field(default_factory=list)
    skipped: list[ArchiveEntry] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    models: dict[str, str] = field(default_factory=dict)
    trained: list[str] = field(default_factory=list)

    @property
    def entries(self) -> list[ArchiveEntry]:
        return self.skipped + self.written

    def totals(self) -> dict[str, float]:
        """Source bytes, stream bytes, model bytes (files in this archive) and the ratio."""
        src = sum(e.source_bytes for e in self.entries)
        streams = sum(e.stream_bytes for e in self.entries)
        models = sum(os.path.getsize(os.path.join(self.directory, m))
                     for m in set(self.models.values())
                     if not os.path.isabs(m) and os.path.isfile(os.path.join(self.directory, m)))
        stored = streams + models
        return {"source_bytes": src, "stream_bytes": streams, "model_bytes": models,
                "ratio": src / stored if stored else float("nan")}


# --------------------------------------------------------------------------- helpers
def source_signature(path: str) -> list[int]:
    """``[n_files, total_bytes, newest_mtime_ns]`` of a file or directory: what says
    "unchanged" on a rerun without reading the data again."""
    p = Path(path)
    files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
    stats = [f.stat() for f in files]
    newest = max((s.st_mtime_ns for s in stats), default=0)
    return [len(files), int(sum(s.st_size for s in stats)), int(newest)]


def _stem(path: str) -> str:
    name = Path(path.rstrip("/")).name
    for ext in (".tar.xz", ".tar.gz", ".tar.bz2"):
        if name.endswith(ext):
            return name[: -len(ext)]
    return Path(name).stem or "cache"


#: File stems that say nothing about the shot (``elastic-cow/frames.tar.xz``): named by folder.
GENERIC_STEMS = {"frames", "frame", "cache", "mesh", "meshes", "seq", "sequence", "data",
                 "positions", "out", "output"}


def archive_name(path: str, taken: set[str]) -> str:
    """The stream name of a source: its file stem (``.tar.xz`` counts as one extension), its
    folder's name for generic stems (``cow/frames.tar.xz`` -> ``cow``), ``folder-stem`` or
    ``stem-2``... when that is taken."""
    stem = _stem(path)
    parent = Path(os.path.abspath(path)).parent.name
    first = parent if stem.lower() in GENERIC_STEMS and parent else stem
    for cand in (first, f"{parent}-{stem}"):
        if cand not in taken:
            return cand
    k = 2
    while f"{stem}-{k}" in taken:
        k += 1
    return f"{stem}-{k}"


def load_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The archive's manifest (an empty one when the directory has none), entries parsed into
    :class:`ArchiveEntry`; anything else is an :class:`InputError` naming the file."""
    path = os.path.join(directory, MANIFEST)
    if not os.path.exists(path):
        return {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "models": {},
                "entries": []}
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read archive manifest ({exc})", path) from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise InputError("not a vcm archive manifest", path)
    if data.get("version") != MANIFEST_VERSION:
        raise InputError(f"archive manifest version {data.get('version')} is not supported "
                         f"(this vcm reads version {MANIFEST_VERSION})", path)
    try:
        if not isinstance(data.get("models", {}), dict):
            raise TypeError("models must be an object")
        data["entries"] = [ArchiveEntry(**e) for e in data.get("entries", [])]
    except TypeError as exc:
        raise InputError(f"archive manifest is invalid ({exc})", path) from None
    return data


def _save_manifest(directory: str, models: dict[str, str], entries: list[ArchiveEntry]) -> None:
    data = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "models": models,
            "entries": [asdict(e) for e in sorted(entries, key=lambda e: e.name)]}
    with atomic_write(os.path.join(directory, MANIFEST), "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")


def _training_frames(seqs: list[MeshSequence]) -> tuple[np.ndarray | None, dict[int, str]]:
    """Frames of all caches of one topology, evenly thinned to :data:`TRAIN_BYTES_CAP`, and
    ``{index in seqs: error}`` for caches that could not be read (left out of training)."""
    total = sum(s.n_frames for s in seqs)
    cap = max(16, TRAIN_BYTES_CAP // (seqs[0].n_vertices * 12))
    stride = max(1, -(-total // cap))
    parts, bad = [], {}
    for k, s in enumerate(seqs):
        mine = []
        try:
            for start, block in s.chunks(256):
                keep = [i for i in range(len(block)) if (start + i) % stride == 0]
                mine.append(block[keep])
        except VcmError as err:
            bad[k] = str(err)
            continue
        parts.extend(mine)
    return (np.concatenate(parts) if parts else None), bad


# --------------------------------------------------------------------------- the batch
def archive(sources: Sequence[str], directory: str | os.PathLike[str], *,
            topology: str | None = None, models: Sequence[str] = (),
            max_error: float | None = None,
            max_error_percent: float = DEFAULT_MAX_ERROR_PERCENT,
            time_budget: float | None = None, config: Any = None, embed_model: bool = False,
            keep_encoders: bool = False,
            log: Callable[[str], None] = lambda msg: None) -> ArchiveResult:
    """Archive each source (a cache file, archive of frames or directory of frames) into
    ``directory``; see the module docstring. ``models`` are bundles to use for their
    topologies (others are trained, ``time_budget`` seconds each, architecture ``config``,
    default :data:`ARCHIVE_CONFIG`, float16 weights). The archive keeps what decompression
    needs, the decoder-only bundle of each trained model; ``keep_encoders`` keeps the full
    bundle so later runs can add caches of that topology without training again.
    Per-source problems land in ``result.failed``; the call raises only for problems with the
    whole batch (an unreadable manifest, a bad model file)."""
    from vcm.codec import compress, open_stream
    from vcm.models.bundle import ModelBundle

    if max_error is not None and not max_error > 0:
        raise InputError(f"max_error must be positive, got {max_error}")
    if not max_error_percent > 0:
        raise InputError(f"max_error_percent must be positive, got {max_error_percent}")
    directory = os.fspath(directory)
    os.makedirs(os.path.join(directory, "models"), exist_ok=True)
    manifest = load_manifest(directory)
    result = ArchiveResult(directory=directory)
    done = {e.source: e for e in manifest["entries"]}
    model_files: dict[str, str] = dict(manifest.get("models", {}))
    given = {}
    for m in models:
        b = ModelBundle.load(m)
        given[b.topology_hash] = (b, os.path.abspath(m))

    # Read every source lazily; group by topology.
    groups: dict[str, list[tuple[str, MeshSequence]]] = {}
    for src in sources:
        key = os.path.abspath(src)
        try:
            seq = read_sequence(src, topology=topology)
            groups.setdefault(seq.topology.hash(), []).append((key, seq))
        except VcmError as err:
            result.failed.append((src, str(err)))
    taken = {e.name for e in done.values()}

    for topo_hash, members in groups.items():
        todo = []
        for key, seq in members:
            sig = source_signature(key)
            prev = done.get(key)
            if (prev is not None and prev.signature == sig and prev.topology_hash == topo_hash
                    and os.path.isfile(os.path.join(directory, prev.stream))
                    and os.path.getsize(os.path.join(directory, prev.stream)) == prev.stream_bytes):
                result.skipped.append(prev)
                log(f"{prev.name}: unchanged, kept {prev.stream}")
            else:
                todo.append((key, seq, sig))
        if not todo:
            if topo_hash in model_files:
                result.models[topo_hash] = model_files[topo_hash]
            continue
        try:
            bundle, model_rel, unreadable = _model_for(
                topo_hash, [s for _, s, _ in todo], given, model_files, directory, time_budget,
                config, keep_encoders, log, result)
        except VcmError as err:
            for key, _, _ in todo:
                result.failed.append((key, f"no model for this topology: {err}"))
            continue
        for k in sorted(unreadable, reverse=True):
            result.failed.append((todo[k][0], unreadable[k]))
            del todo[k]
        result.models[topo_hash] = model_files[topo_hash] = model_rel
        for key, seq, sig in todo:
            prev = done.get(key)
            name = prev.name if prev is not None else archive_name(key, taken)
            taken.add(name)
            stream_rel = f"{name}.vcm"
            stream_path = os.path.join(directory, stream_rel)
            t0 = time.perf_counter()
            try:
                lo, hi = seq.bbox()
                diag = float(np.linalg.norm(hi - lo))
                bound = max_error if max_error is not None else max_error_percent / 100 * diag
                if not bound > 0:
                    raise InputError("cannot derive an error bound from a zero-size bounding box"
                                     "; give max_error", key)
                log(f"{name}: {seq.n_frames} frames x {seq.n_vertices} vertices, bound {bound:.4g}")
                report = compress(
                    seq.chunks(CHUNK), bundle.encode, bundle.decode, stream_path,
                    topology_hash=bytes.fromhex(topo_hash),
                    model_hash=bytes.fromhex(bundle.decoder_hash), n_vertices=seq.n_vertices,
                    latent_shape=bundle.latent_shape, max_error=bound, chunk_frames=CHUNK,
                    embedded_model=bundle.decoder_only_bytes() if embed_model else None,
                    frame_rate=seq.frame_rate)
                worst = _verify(open_stream(stream_path), bundle, seq)
                if not worst <= bound * (1 + 1e-6):
                    os.unlink(stream_path)
                    raise VcmError(f"verification failed: decoded error {worst:.4g} exceeds the "
                                   f"bound {bound:.4g}; stream removed", key)
            except VcmError as err:
                result.failed.append((key, str(err)))
                continue
            entry = ArchiveEntry(
                source=key, signature=sig, name=name, stream=stream_rel, model=model_rel,
                topology_hash=topo_hash, frames=seq.n_frames, vertices=seq.n_vertices,
                source_bytes=sig[1], stream_bytes=os.path.getsize(stream_path),
                bpvf=report.bpvf, max_error_bound=bound, max_error=worst,
                mean_error=report.mean_error, bbox_diagonal=diag,
                seconds=round(time.perf_counter() - t0, 2))
            done[key] = entry
            result.written.append(entry)
            _save_manifest(directory, model_files, list(done.values()))
            log(f"{name}: {entry.stream_bytes} bytes ({entry.bpvf:.3f} bpvf), verified max error "
                f"{worst:.4g}")
        model_path = os.path.join(directory, model_rel)
        streams = sum(e.stream_bytes for e in done.values() if e.topology_hash == topo_hash)
        if not os.path.isabs(model_rel) and os.path.getsize(model_path) > streams:
            log(f"note: the decoder for topology {topo_hash[:12]} ({os.path.getsize(model_path)} "
                f"bytes) is larger than its streams ({streams} bytes); it pays off as more "
                "frames of this mesh are archived (docs/archive.md)")
    _save_manifest(directory, model_files, list(done.values()))
    return result


def _model_for(topo_hash: str, seqs: list[MeshSequence], given: dict, model_files: dict[str, str],
               directory: str, time_budget: float | None, config: Any, keep_encoders: bool,
               log: Callable[[str], None], result: ArchiveResult):
    """The bundle for a topology: given, already in the archive (if it can still encode), or
    trained now."""
    from vcm.models.bundle import ModelBundle

    if topo_hash in given:
        return (*given[topo_hash], {})
    rel = model_files.get(topo_hash)
    if rel is not None and os.path.isfile(os.path.join(directory, rel)):
        bundle = ModelBundle.load(os.path.join(directory, rel))
        if bundle.topology_hash == topo_hash and not bundle.decoder_only:
            return bundle, rel, {}
        if bundle.decoder_only:
            log(f"the archived model for topology {topo_hash[:12]} has no encoder (archive "
                "with keep_encoders to add caches later); training a new one")
    from vcm.models.config import ModelConfig
    from vcm.models.training import train

    frames, unreadable = _training_frames(seqs)
    if frames is None:
        raise VcmError("none of its caches could be read")
    log(f"training a model for topology {topo_hash[:12]} ({seqs[0].n_vertices} vertices) on "
        f"{len(frames)} frames of {len(seqs) - len(unreadable)} cache(s)")
    cfg = config if config is not None else ModelConfig.from_dict(ARCHIVE_CONFIG)
    bundle = train(frames, seqs[0].topology, cfg, time_budget=time_budget, progress=False,
                   float16=True, log=log)
    rel = os.path.join("models", f"{bundle.decoder_hash[:16]}.vcmm")
    if keep_encoders:
        bundle.save(os.path.join(directory, rel))
    else:
        with atomic_write(os.path.join(directory, rel)) as f:
            f.write(bundle.decoder_only_bytes())
    result.trained.append(rel)
    # Encode with the in-memory full bundle; the file holds what decoding needs.
    return bundle, rel, unreadable


def _verify(stream: Any, bundle: Any, seq: MeshSequence) -> float:
    """Decode the whole stream again and return the largest coordinate error vs the source."""
    worst = 0.0
    # The stream was written with CHUNK-frame chunks, so its blocks line up with the source's.
    decoded = stream.frames(bundle.decode)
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
