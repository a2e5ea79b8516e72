"""The batch behind :func:`vcm.archive.archive`: plan what is missing, run the tasks
(:mod:`vcm.archive.tasks`) in-process or on Dask, and record every result in the manifest."""

from __future__ import annotations

import contextlib
import inspect
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vcm.archive import tasks
from vcm.archive.manifest import (
    ArchiveEntry,
    FailedEntry,
    archive_lock,
    load_manifest,
    save_manifest,
    source_signature,
)
from vcm.archive.pools import InProcessPool
from vcm.errors import InputError, VcmError
from vcm.model_choice import MODEL_KINDS, load_config
from vcm.pipeline import compress_sequence, resolve_model

#: Default bound: 0.1 % of each cache's bounding-box diagonal on every coordinate.
DEFAULT_MAX_ERROR_PERCENT = 0.1


@dataclass
class ArchiveResult:
    """What :func:`archive` did: new and skipped entries, failures, models trained/used and the
    model choice per topology."""

    directory: str
    written: list[ArchiveEntry] = field(default_factory=list)
    skipped: list[ArchiveEntry] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    models: dict[str, str] = field(default_factory=dict)
    trained: list[str] = field(default_factory=list)
    #: The model choice of every topology this run decided (the manifest's ``topologies`` rows).
    choices: dict[str, dict[str, Any]] = field(default_factory=dict)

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


# --------------------------------------------------------------------------- the batch
def archive(sources: Sequence[str], directory: str | os.PathLike[str], *,
            topology: str | None = None, models: Sequence[str] = (),
            max_error: float | None = None,
            max_error_percent: float = DEFAULT_MAX_ERROR_PERCENT,
            model_kind: str = "auto", threads: int | None = None, lossless: bool = False,
            time_budget: float | None = None, epochs: int | None = None, config: Any = None,
            embed_model: bool = False, keep_encoders: bool = False,
            scheduler: str | None = None, workers: int | None = None, wait: bool = True,
            log: Callable[[str], None] = lambda msg: None) -> ArchiveResult:
    """Archive each source (a cache file, archive of frames or directory of frames) into
    ``directory``; see :mod:`vcm.archive`. ``models`` are bundles to use for their topologies.
    Every other topology gets the model kind ``model_kind`` picks (:mod:`vcm.model_choice`):
    ``"auto"`` codes its largest cache without a model, estimates the self-contained total of
    all its caches with no model, with PCA and with the autoencoder (trained only where its
    decoder could pay, ``time_budget`` seconds at most, scaled to its frames, or exactly
    ``epochs`` epochs; architecture ``config``, a ``ModelConfig``, its dict or a JSON path), and
    keeps the smallest; ``"none"``, ``"pca"``, ``"ae"`` force one. The archive keeps what
    decompression needs, the decoder-only bundle of each autoencoder; ``keep_encoders`` keeps
    the full bundle so later runs can add caches of that topology without training.
    ``threads``: codec threads (None: all usable cores); ``lossless``: bit-exact streams.

    ``scheduler`` (``tcp://host:port``) runs the tasks on that dask.distributed cluster,
    ``workers`` on a local cluster of that many processes; neither: in this process.
    The folder is locked for the run: another run on it waits (``wait``) or is refused.
    Per-source problems land in ``result.failed`` (and the manifest's ``failed``); the call
    raises only for problems with the whole batch (an unreadable manifest, a bad model file,
    workers that cannot see the files)."""
    if max_error is not None and not max_error > 0:
        raise InputError(f"max_error must be positive, got {max_error}")
    if not max_error_percent > 0:
        raise InputError(f"max_error_percent must be positive, got {max_error_percent}")
    if scheduler is not None and workers is not None:
        raise InputError("give a scheduler address or a number of workers, not both")
    if workers is not None and workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    if epochs is not None and epochs < 1:
        raise InputError(f"epochs must be at least 1, got {epochs}")
    if model_kind not in MODEL_KINDS:
        raise InputError(f"model kind must be one of {', '.join(MODEL_KINDS)}, got {model_kind!r}")
    if threads is not None and threads < 1:
        raise InputError(f"threads must be at least 1, got {threads}")
    if lossless and max_error is not None:
        raise InputError("lossless means no error bound: give max_error or lossless, not both")
    if lossless and (models or model_kind in ("pca", "ae")):
        raise InputError("lossless streams are coded without a model: drop -m / --model-kind")
    if lossless:
        model_kind = "none"
    if lossless and not lossless_supported():
        raise InputError("lossless archiving needs lossless streams, which this vcm's codec does "
                         "not write yet")
    directory = os.path.abspath(os.fspath(directory))
    if isinstance(config, (str, os.PathLike)):
        config = load_config(config)
    elif config is not None and not isinstance(config, dict):
        config = config.to_dict()
    # What can fail for the whole batch is checked before the archive folder is created: the
    # given models, the cluster.
    given = _load_given(models)
    pool: Any = None
    try:
        if scheduler is None and workers is None:
            pool = InProcessPool(log)
        else:
            from vcm.archive.dask_pool import DaskPool

            pool = DaskPool(scheduler, workers, log)
        settings = tasks.Settings(
            topology=topology, max_error=max_error, max_error_percent=max_error_percent,
            time_budget=time_budget, epochs=epochs, config=config, model_kind=model_kind,
            threads=threads, lossless=lossless, embed_model=embed_model,
            keep_encoders=keep_encoders, torch_threads=getattr(pool, "torch_threads", None))
        os.makedirs(os.path.join(directory, "models"), exist_ok=True)
        with archive_lock(directory, log, wait=wait):
            batch = _Batch(directory, log)
            if hasattr(pool, "probe"):
                # A source missing here too fails alone later; the probe is for what the
                # client sees and the workers do not.
                needed = [p for p in map(os.path.abspath, sources) if os.path.exists(p)]
                needed += [p for _, p in given.values()]
                pool.probe(needed, directory)
            batch.run(pool, sources, given, settings)
    finally:
        if pool is not None:
            pool.close()
    return batch.result


def lossless_supported() -> bool:
    """Whether the pipeline writes lossless streams yet (``compress_sequence(lossless=)``)."""
    return "lossless" in inspect.signature(compress_sequence).parameters


def _load_given(models: Sequence[str]) -> dict[str, tuple[Any, str]]:
    """``{topology hash: (bundle, absolute path)}`` of the models given for their topologies."""
    given = {}
    for m in models:
        b = resolve_model(m)
        given[b.topology_hash] = (b, os.path.abspath(m))
    return given


class _Batch:
    """One run's state: the manifest as this run sees it, and the client side of the tasks."""

    def __init__(self, directory: str, log: Callable[[str], None]) -> None:
        self.directory = directory
        self.log = log
        manifest = load_manifest(directory)
        self.done: dict[str, ArchiveEntry] = {e.source: e for e in manifest["entries"]}
        self.model_files: dict[str, str] = dict(manifest["models"])
        self.known_topologies: dict[str, dict[str, Any]] = dict(manifest["topologies"])
        #: This run's model choice per topology (merged into the manifest's ``topologies``).
        self.topologies: dict[str, dict[str, Any]] = {}
        self.result = ArchiveResult(directory=directory, choices=self.topologies)
        self.new_failed: list[FailedEntry] = []
        self.signatures: dict[str, list[int]] = {}
        #: Encoder files of models trained or resumed now (removed when the run completes).
        self.encoder_files: set[str] = set()
        self.total = 0
        self.bytes_in = self.bytes_out = 0

    # ------------------------------------------------------------ bookkeeping
    def save(self) -> None:
        save_manifest(self.directory, self.model_files, self.result.written, self.new_failed,
                      self.topologies)

    def fail(self, source: str, reason: str) -> None:
        self.result.failed.append((source, reason))
        self.new_failed.append(FailedEntry(source, self.signatures.get(source, [0, 0, 0]),
                                           reason))
        named = os.path.basename(source.rstrip("/")) in reason
        self.log(f"failed: {reason if named else f'{source}: {reason}'}")
        self.save()
        self.progress()

    def record(self, res_entry: dict[str, Any]) -> None:
        entry = ArchiveEntry(**res_entry)
        self.done[entry.source] = entry
        self.result.written = [e for e in self.result.written if e.source != entry.source]
        self.result.written.append(entry)
        self.bytes_in += entry.source_bytes
        self.bytes_out += entry.stream_bytes
        self.save()
        self.log(f"{entry.name}: {entry.stream_bytes} bytes ({entry.bpvf:.3f} bpvf), verified "
                 f"max error {entry.max_error:.4g}" + (f", model {entry.model}" if entry.model
                                                        else ", no model"))
        self.progress()

    def progress(self) -> None:
        done, bad = len(self.result.written), len(self.new_failed)
        kinds = sorted({row["kind"] for row in self.topologies.values()})
        self.log(f"[{done} done, {bad} failed, {self.total - done - bad} left; "
                 f"{self.bytes_in / 2**20:.1f} MiB -> {self.bytes_out / 2**20:.2f} MiB"
                 + (f"; models: {', '.join(kinds)}" if kinds else "") + "]")

    def _echo(self, res: dict) -> None:
        for line in res.get("log", ()):
            self.log(line)

    # ------------------------------------------------------------ models
    def _existing_model(self, topo: str, given: dict, settings: tasks.Settings
                        ) -> tuple[str, str] | None:
        """``(bundle to encode with, model path for the manifest)`` when no choice is needed:
        a given model, the archive's model if it can still encode, or the full bundle a run
        that died left behind (its decoder file written now when missing)."""
        if topo in given:
            return given[topo][1], given[topo][1]
        if settings.model_kind == "none":
            return None
        rel = self.model_files.get(topo)
        if rel is not None and os.path.isfile(os.path.join(self.directory, rel)):
            path = os.path.join(self.directory, rel)
            bundle = resolve_model(path)
            if bundle.topology_hash == topo and not bundle.decoder_only:
                return path, rel
        enc_rel = tasks.encoder_file(topo)
        enc = os.path.join(self.directory, enc_rel)
        if os.path.isfile(enc):
            try:
                bundle = resolve_model(enc)
                usable = bundle.topology_hash == topo and not bundle.decoder_only
            except VcmError:
                usable = False  # cannot happen for a complete file (written atomically)
            if usable:
                rel = os.path.join("models", f"{bundle.decoder_hash[:16]}.vcmm")
                if not os.path.isfile(os.path.join(self.directory, rel)):
                    tasks.write_model_file(bundle, os.path.join(self.directory, rel),
                                           settings.keep_encoders)
                self.log(f"reusing the model an interrupted run trained for topology {topo[:12]} "
                         f"({rel})")
                self.encoder_files.add(enc_rel)
                return enc, rel
        if rel is not None and os.path.isfile(os.path.join(self.directory, rel)):
            self.log(f"the archived model for topology {topo[:12]} has no encoder (archive "
                     "with keep_encoders to add caches later); choosing again")
        return None

    # ------------------------------------------------------------ the run
    def _skip(self, prev: ArchiveEntry) -> None:
        self.result.skipped.append(prev)
        self.log(f"{prev.name}: unchanged, kept {prev.stream}")
        if prev.model and prev.topology_hash in self.model_files:
            self.result.models[prev.topology_hash] = self.model_files[prev.topology_hash]

    def _plan(self, pool: Any, sources: Sequence[str], settings: tasks.Settings
              ) -> tuple[dict[str, list[str]], dict[str, int], dict[str, str]]:
        """Open every source that needs work: ``({topology: sources}, frames, names)``."""
        todo: list[str] = []
        # Unchanged sources are skipped unopened, unless their cells come from a topology
        # file (-t), which may have changed: then only once their topology hash is known.
        maybe: dict[str, ArchiveEntry] = {}
        for src in dict.fromkeys(os.path.abspath(s) for s in sources):
            sig = self.signatures[src] = source_signature(src)
            prev = self.done.get(src)
            stream = os.path.join(self.directory, prev.stream) if prev is not None else ""
            if (prev is not None and prev.signature == sig and os.path.isfile(stream)
                    and os.path.getsize(stream) == prev.stream_bytes):
                if settings.topology is None:
                    self._skip(prev)
                    continue
                maybe[src] = prev
            todo.append(src)
        self.total = len(todo)
        for src in todo:
            pool.submit("inspect", ("inspect", src), tasks.inspect_source, src, settings)
        groups: dict[str, list[str]] = {}
        frames: dict[str, int] = {}
        for (_, src), res in pool.results():
            if res["ok"] and src in maybe and maybe[src].topology_hash == res["topology_hash"]:
                self._skip(maybe[src])
                self.total -= 1
            elif res["ok"]:
                groups.setdefault(res["topology_hash"], []).append(src)
                frames[src] = res["frames"] * res["vertices"]
            else:
                self.fail(src, res["reason"])
        order = {s: i for i, s in enumerate(todo)}
        taken = {e.name for e in self.done.values()}
        names: dict[str, str] = {}
        for topo in groups:
            groups[topo].sort(key=order.__getitem__)  # results come back in any order
        for src in sorted((s for g in groups.values() for s in g), key=order.__getitem__):
            prev = self.done.get(src)
            names[src] = prev.name if prev is not None else archive_name(src, taken)
            taken.add(names[src])
        return groups, frames, names

    def run(self, pool: Any, sources: Sequence[str], given: dict,
            settings: tasks.Settings) -> None:
        groups, sizes, names = self._plan(pool, sources, settings)
        if not groups:
            self.save()
            self._finish({})
            return

        def submit_caches(topo: str, encoder: str | None, model_rel: str,
                          members: list[str], step: float | None = None) -> None:
            if model_rel:
                self.model_files[topo] = self.result.models[topo] = model_rel
            for src in members:
                pool.submit("compress", ("compress", src), tasks.compress_cache, src, names[src],
                            topo, encoder, model_rel, self.signatures[src], self.directory,
                            settings, step)

        def submit_choice(topo: str, members: list[str]) -> None:
            # The largest cache first: it is coded without a model, as the measurement.
            ranked = sorted(members, key=lambda s: -sizes[s])
            rows = [(s, names[s], self.signatures[s]) for s in ranked]
            pool.submit("choose", ("choose", topo), tasks.choose_model_task, topo, rows,
                        self.directory, settings)

        remaining = {topo: list(members) for topo, members in groups.items()}
        for topo, members in groups.items():
            have = self._existing_model(topo, given, settings)
            if have is not None:
                self.topologies[topo] = {"kind": "given", "model": have[1], "estimates": [],
                                         "caches": len(members)}
                submit_caches(topo, *have, members)
            elif settings.model_kind == "none":
                self.topologies[topo] = {"kind": "none", "model": None, "estimates": [],
                                         "caches": len(members), "summary": "forced (none)"}
                submit_caches(topo, None, "", members)
            else:
                submit_choice(topo, members)
        for (kind, key), res in pool.results():
            self._echo(res)
            if kind != "choose":
                if res["ok"]:
                    self.record(res["entry"])
                else:
                    self.fail(key, res["reason"])
                continue
            members = remaining[key]
            if not res["ok"] and "failed_source" in res:
                # Its largest cache could not be archived: it fails alone, the next one measures.
                self.fail(res["failed_source"], res["reason"])
                members.remove(res["failed_source"])
                if members:
                    submit_choice(key, members)
                continue
            if not res["ok"]:
                for src in members:
                    self.fail(src, f"no model choice for this topology: {res['reason']}")
                continue
            first = res["entry"]["source"]
            self.topologies[key] = {
                "kind": res["kind"], "model": res["model"], "estimates": res["estimates"],
                "caches": len(members), "summary": res["summary"],
                "training_seconds": res.get("seconds")}
            self.log(f"topology {key[:12]} ({len(members)} cache(s)): {res['summary']}")
            if res["kind"] == "none":
                self.record(res["entry"])
                submit_caches(key, None, "", [s for s in members if s != first])
                continue
            if res["kind"] == "ae":
                self.encoder_files.add(res["encoder"])
                self.result.trained.append(res["model"])
            self.model_files[key] = res["model"]
            self.save()  # the model is recorded before any of its streams
            # The largest cache's model-free stream is replaced once its new one is verified.
            submit_caches(key, os.path.join(self.directory, res["encoder"]), res["model"], members,
                          res.get("step"))
        self.save()
        self._finish(groups)

    def _finish(self, groups: dict[str, list[str]]) -> None:
        # The run completed: the encoders kept for a crash are no longer needed, and temporary
        # files are left only by runs that died (a worker of one that is still going would
        # fail to rename its file: harmless).
        # A topology this run did not cover keeps its encoder for the run that will.
        covered = set(groups) | {e.topology_hash for e in self.result.skipped}
        leftovers = [os.path.join(self.directory, rel) for rel in self.encoder_files]
        leftovers += [os.path.join(self.directory, tasks.encoder_file(t)) for t in covered]
        leftovers += [str(p) for p in Path(self.directory).glob(".*.vcm.partial")]
        leftovers += [str(p) for p in Path(self.directory).glob(".vcm-*.part")]
        for path in leftovers:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
        for topo, row in self.topologies.items():
            rel = row.get("model")
            none_est = next((e["total_bytes"] for e in row.get("estimates", ())
                             if e["kind"] == "none"), None)
            if not rel or os.path.isabs(rel) or none_est is None:
                continue
            model = os.path.getsize(os.path.join(self.directory, rel))
            streams = sum(e.stream_bytes for e in self.done.values()
                          if e.topology_hash == topo and e.model == rel)
            saved = 1 - (model + streams) / none_est if none_est else 0.0
            self.log(f"topology {topo[:12]}: {row['kind']} model {model} + streams {streams} bytes "
                     f"against ~{none_est} estimated without a model ({saved:+.1%} saved)")
