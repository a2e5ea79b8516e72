"""``compress``: frames in, a ``.vcm`` stream out, chunk by chunk on every core.

The encoder composes the stages: frames are re-cut into chunks (:mod:`vcm.codec.blocks`),
a latent step is chosen on a sample when a model is given (:mod:`vcm.codec.step_search`),
each chunk is coded on its own (:mod:`vcm.codec.chunk`) in a thread pool with a bounded
number of chunks in flight (:mod:`vcm.codec.parallel`), and the container writes them in
order (:mod:`vcm.codec.stream`). The bytes do not depend on the number of threads.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import IO

import numpy as np

from vcm.codec import spatial
from vcm.codec.blocks import FrameBlocks, chain, column_bounds, iter_blocks, sample_blocks
from vcm.codec.chunk import Chunk, check_latents, code_chunk
from vcm.codec.model import NO_MODEL_HASH, LatentModel, digest
from vcm.codec.parallel import in_background, kernel_cores, ordered_map
from vcm.codec.params import (
    DEFAULT_CHUNK_FRAMES,
    TEMPORAL_MODES,
    CodecParams,
    auto_chunk_frames,
    chunks_in_flight,
    resolve_threads,
)
from vcm.codec.step_search import StepSample, choose_step
from vcm.codec.stream import (
    ENTROPY_CONSTRICTION_ANS,
    FIXED_BYTES,
    FLAG_BOUNDED,
    FLAG_TEMPORAL,
    MAX_CHUNK_VALUES,
    SECTION_OVERHEAD,
    VERSION,
    StreamHeader,
    StreamWriter,
)
from vcm.codec.topology_section import encode_topology
from vcm.errors import InputError, TopologyMismatchError
from vcm.formats.atomic import atomic_write
from vcm.formats.topology import Topology


@dataclass
class CompressReport:
    """What :func:`compress` wrote and measured (errors over *all* frames, encoder side).

    ``mean_error`` is the mean per-vertex Euclidean distance, ``max_error`` the largest
    absolute coordinate difference (the quantity ``max_error=E`` bounds), both in data units;
    ``*_pct`` divide by the sequence's bounding-box diagonal.
    """

    path: str | None
    frames: int
    vertices: int
    bytes: int
    bpvf: float
    mode: str
    step: float
    mean_error: float
    max_error: float
    mean_error_pct: float
    max_error_pct: float
    seconds: float
    temporal: dict[str, int]
    latent_bytes: int
    residual_bytes: int
    max_error_bound: float | None = None
    #: Bytes of the chunk payloads alone (no header, sections, index or trailer).
    payload_bytes: int = 0
    latents: np.ndarray | None = field(default=None, repr=False)
    positions: np.ndarray | None = field(default=None, repr=False)


@dataclass
class _Coded:
    """A coded chunk and its error statistics, computed in the worker thread."""

    start: int
    n_frames: int
    chunk: Chunk
    err_sum: float
    err_max: float
    lo: np.ndarray
    hi: np.ndarray


#: Largest mesh whose topology section is encoded beside the chunks (see ``compress``).
OVERLAP_TOPOLOGY_MAX_VERTICES = 131_072
#: Float32 values the latent step search's sample holds at most (64 MiB): the search codes its
#: sample about 16 times, so at large V ``sample_frames`` whole frames would cost more than the
#: sequence itself (128 frames of 1.2M vertices, coded 16 times, are 2x a 1,000-frame cache).
STEP_SAMPLE_BUDGET_VALUES = 1 << 24


def _error_stats(out: np.ndarray, block: np.ndarray) -> tuple[float, float]:
    """(sum of per-vertex Euclidean errors, largest coordinate error) of a decoded chunk, a
    few frames at a time so the float64 differences stay near 16 MiB whatever the chunk."""
    err_sum, err_max = 0.0, 0.0
    step = max(1, (1 << 21) // max(1, 3 * block.shape[1]))
    for t in range(0, len(block), step):
        d = out[t : t + step].astype(np.float64) - block[t : t + step]
        err_max = max(err_max, float(np.abs(d).max(initial=0.0)))
        # Euclidean norms summed as norm(axis=-1) would, without its slow reduction over 3.
        np.multiply(d, d, out=d)
        d3 = d.reshape(-1, 3)
        err_sum += float(np.sqrt(d3[:, 0] + d3[:, 1] + d3[:, 2]).sum())
    return err_sum, err_max


def _n_vertices(frames: FrameBlocks, model: LatentModel | None,
                topology: Topology | None) -> tuple[int, FrameBlocks]:
    """Vertices per frame (from the topology, the model, or the first block) and the frames."""
    if topology is not None:
        return topology.n_vertices, frames
    n = getattr(model, "n_vertices", None)
    if n is not None:
        return int(n), frames
    if isinstance(frames, np.ndarray):
        return int(frames.shape[1]), frames
    it = iter(frames)
    head = next(it, None)
    if head is None:
        raise InputError("no frames to compress")
    return int(np.asarray(head[1]).shape[1]), chain([head], it)


def compress(
    frames: Iterable[tuple[int, np.ndarray]] | np.ndarray,
    model: LatentModel | None,
    out_path: str | os.PathLike[str] | IO[bytes],
    params: CodecParams | None = None,
    *,
    topology: Topology | None = None,
    embedded_model: bytes | None = None,
    progress: bool = False,
    keep_reconstruction: bool = False,
    total_frames: int | None = None,
    payload_only: bool = False,
) -> CompressReport:
    """Compress frames into a ``.vcm`` stream at ``out_path`` (written atomically).

    Args:
        frames: ``(start, block[n,V,3])`` pairs in frame order (e.g.
            ``MeshSequence.chunks()``), or a whole ``[T,V,3]`` array (a memory map is read
            chunk by chunk).
        model: a :class:`~vcm.codec.model.LatentModel`, or None for no model (positions
            predicted from earlier frames and decoded neighbours only; needs ``max_error``
            and ``topology``).
        out_path: output path, or a seekable binary file object (used as is).
        params: :class:`CodecParams` (default: latents only, no bound; ``threads`` chunks
            coded at once, the same bytes for any number).
        topology: the mesh; needed without a model, and for the spatio-temporal predictor.
            It is stored in the stream when no external model is needed to decode it
            (no model, or ``embedded_model``), so such a stream decodes on its own.
        embedded_model: decoder-only model bundle bytes to embed (self-contained stream).
        progress: show a tqdm progress bar (of chunks; ``total_frames`` gives it an end when
            ``frames`` is an iterator).
        keep_reconstruction: also return the encoder-side decoded latents and positions.
        payload_only: a measurement (model trials): neither the topology nor the model
            section is encoded or written, so the output does not decode on its own; the
            report's ``payload_bytes`` and ``step`` are what it is for.

    Raises:
        InputError: bad parameters or frames; TopologyMismatchError: shapes disagree.
    """
    t0 = time.perf_counter()
    p = params or CodecParams()
    p.validate(model is not None)
    threads = resolve_threads(p.threads)
    if topology is None and model is None:
        raise InputError("a stream without a model needs the topology")
    if model is not None:
        L, C = (int(x) for x in model.latent_shape)
        topology_hash = digest(model.topology_hash, "topology_hash")
        model_hash = digest(model.model_hash, "model_hash")
        if topology is not None and topology.hash_bytes() != topology_hash:
            raise TopologyMismatchError("model was trained for another mesh topology")
    else:
        L = C = 0
        topology_hash, model_hash = topology.hash_bytes(), NO_MODEL_HASH
    n_vertices, frames = _n_vertices(frames, model, topology)
    chunk_frames = auto_chunk_frames(n_vertices, L * C, p.chunk_frames or DEFAULT_CHUNK_FRAMES,
                                     budget=p.chunk_frames is None)
    if p.chunk_frames and chunk_frames < p.chunk_frames:  # an explicit chunk must fit the cap too
        raise InputError(f"chunk of {p.chunk_frames} frames exceeds the decoding cap "
                         f"({MAX_CHUNK_VALUES} values)")
    modes = TEMPORAL_MODES[p.temporal]
    bounded = p.max_error is not None
    trav = spatial.traversal_for(topology) if (bounded and p.spatial and topology is not None) else None
    store_topology = (topology is not None and (model is None or embedded_model is not None)
                      and not payload_only)
    if payload_only:
        embedded_model = None
    # With several threads and a mesh of modest size the topology section is encoded beside the
    # first chunks (it is serial Python/numpy: 15-25 % of a one-thread encode on the shared
    # sets); at large V its encoder's peak (about 1.5 KiB per vertex) would add to the chunks'.
    # The step search needs its size first, so it is encoded up front there.
    topo_later = (store_topology and threads > 1 and n_vertices <= OVERLAP_TOPOLOGY_MAX_VERTICES
                  and not (model is not None and p.step is None))
    topo_future = in_background(encode_topology, topology) if topo_later else None
    topo_section = encode_topology(topology) if store_topology and not topo_later else None

    blocks = iter_blocks(frames, chunk_frames, n_vertices)
    buffered: list[tuple[int, np.ndarray]] = []
    step = p.step
    if model is not None and step is None:
        n_sample = max(1, min(math.ceil(p.sample_frames / chunk_frames),
                              STEP_SAMPLE_BUDGET_VALUES // (chunk_frames * 3 * n_vertices)))
        sample_list, buffered, blocks = sample_blocks(blocks, frames, n_sample)
        if not sample_list:
            raise InputError("no frames to compress")
        sample = StepSample(sample_list, model.encode, (L, C), trav)
        # Header, sections and trailer do not depend on the step: spread them over the whole
        # sequence when its length is known, else (conservatively) over the sample.
        n_total = len(frames) if isinstance(frames, np.ndarray) else sample.frames
        fixed = FIXED_BYTES + 4 * C + sum(
            SECTION_OVERHEAD + len(b) for b in (embedded_model, topo_section) if b is not None
        )
        step = choose_step(
            sample, model.decode, modes, mean_error=p.mean_error, rate=p.rate, max_error=p.max_error,
            fixed_bits_per_vf=8.0 * fixed / (n_total * n_vertices),
        )
    step_vec = np.full(C, step if step is not None else 1.0, np.float32)

    header = StreamHeader(
        version=VERSION,
        flags=FLAG_BOUNDED if bounded else 0,
        topology_hash=topology_hash,
        model_hash=model_hash,
        n_frames=0,
        n_vertices=int(n_vertices),
        latent_shape=(L, C),
        chunk_frames=chunk_frames,
        n_chunks=0,
        temporal=p.temporal,
        entropy_coder=ENTROPY_CONSTRICTION_ANS,
        max_error=p.max_error,
        frame_rate=p.frame_rate,
        step=step_vec,
    )

    def code(item: tuple[int, np.ndarray]) -> _Coded:
        start, block = item
        lat = None if model is None else check_latents(model.encode(block), len(block), (L, C))
        ch = code_chunk(block, lat, None if model is None else model.decode, step_vec, modes,
                        p.max_error, traversal=trav, spatial_coding=p.spatial_coding)
        err_sum, err_max = _error_stats(ch.positions, block)
        coded = _Coded(start, len(block), ch, err_sum, err_max, *column_bounds(block))
        if not keep_reconstruction:  # only the payload travels back: memory stays per chunk
            ch.positions, ch.latents = np.empty((0, n_vertices, 3), np.float32), None
        return coded

    stats: dict = {"err_sum": 0.0, "max": 0.0, "lo": None, "hi": None}
    used: dict[str, int] = {}
    kept_lat: list[np.ndarray] = []
    kept_pos: list[np.ndarray] = []
    nbytes = {"latent": 0, "residual": 0, "payload": 0}

    def run(f: IO[bytes]) -> int:
        source: Iterable = chain(buffered, blocks)
        coded_chunks: Iterable[_Coded] = ordered_map(
            code, source, threads, chunks_in_flight(threads, chunk_frames, n_vertices))
        if topo_future is not None:  # start the chunks, then wait for the section the header needs
            coded_chunks = iter(coded_chunks)
            head = next(coded_chunks, None)
            coded_chunks = chain([head], coded_chunks) if head is not None else coded_chunks
        w = StreamWriter(f, header, embedded_model,
                         topo_future.result() if topo_future is not None else topo_section)
        if progress:
            from tqdm import tqdm

            n_all = len(frames) if isinstance(frames, np.ndarray) else total_frames
            coded_chunks = tqdm(coded_chunks, unit="chunk", desc="compress",
                                total=None if n_all is None else -(-n_all // chunk_frames))
        for c in coded_chunks:
            ch = c.chunk
            w.write_chunk(c.start, c.n_frames, ch.payload)
            used[ch.name] = used.get(ch.name, 0) + 1
            nbytes["latent"] += ch.latent_bytes
            nbytes["residual"] += ch.residual_bytes
            nbytes["payload"] += len(ch.payload)
            stats["err_sum"] += c.err_sum
            stats["max"] = max(stats["max"], c.err_max)
            stats["lo"] = c.lo if stats["lo"] is None else np.minimum(stats["lo"], c.lo)
            stats["hi"] = c.hi if stats["hi"] is None else np.maximum(stats["hi"], c.hi)
            if keep_reconstruction:
                if ch.latents is not None:
                    kept_lat.append(ch.latents)
                kept_pos.append(ch.positions)
        if w.n_frames == 0:
            raise InputError("no frames to compress")
        temporal_used = any(("delta" in k or "order2" in k or "spatial" in k) for k in used)
        return w.finish(FLAG_TEMPORAL if temporal_used else 0)

    with kernel_cores(p.threads):
        if hasattr(out_path, "write"):
            total = run(out_path)  # type: ignore[arg-type]
            path = None
        else:
            with atomic_write(out_path) as f:
                total = run(f)
            path = os.fspath(out_path)
    n_frames = header.n_frames
    diag = float(np.linalg.norm(np.asarray(stats["hi"], np.float64) - stats["lo"])) or 1.0
    mean_err = stats["err_sum"] / (n_frames * n_vertices)
    return CompressReport(
        path=path,
        frames=n_frames,
        vertices=int(n_vertices),
        bytes=total,
        bpvf=8.0 * total / (n_frames * n_vertices),
        mode=_mode_name(p, model is not None),
        step=float(step) if step is not None else float("nan"),
        mean_error=mean_err,
        max_error=stats["max"],
        mean_error_pct=100 * mean_err / diag,
        max_error_pct=100 * stats["max"] / diag,
        seconds=time.perf_counter() - t0,
        temporal=used,
        latent_bytes=nbytes["latent"],
        residual_bytes=nbytes["residual"],
        max_error_bound=p.max_error,
        payload_bytes=nbytes["payload"],
        latents=np.concatenate(kept_lat) if keep_reconstruction and kept_lat else None,
        positions=np.concatenate(kept_pos) if keep_reconstruction else None,
    )


def _mode_name(p: CodecParams, has_model: bool) -> str:
    """The report's ``mode``: what set the rate (``"lossless"``, ``"max_error"``, ``"step"``...)."""
    if not has_model:
        return "lossless" if p.lossless else "max_error (no model)"
    mode = "step" if p.mean_error is None and p.rate is None else ("mean_error" if p.mean_error else "rate")
    if p.max_error is not None:
        mode = f"max_error+{mode}" if p.step is not None else "max_error"
    return mode
