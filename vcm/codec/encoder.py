"""``compress``: frames in, a ``.vcm`` stream out, chunk by chunk on every core.

The encoder composes the stages: frames are re-cut into chunks (:mod:`vcm.codec.blocks`),
a latent step is chosen on a sample when a model is given (:mod:`vcm.codec.step_search`),
each chunk is coded on its own (:mod:`vcm.codec.chunk`) in a thread pool with a bounded
number of chunks in flight (:mod:`vcm.codec.parallel`), and the container writes them in
order (:mod:`vcm.codec.stream`). The bytes do not depend on the number of threads.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO

import numpy as np

from vcm.codec import kernels, lossless, spatial, warp
from vcm.codec.blocks import FrameBlocks, chain, column_bounds, group_sizes, iter_blocks, sample_blocks
from vcm.codec.chunk import (
    KIND_REFERENCE,
    REF_HELD,
    REF_LAG,
    REFERENCE_VERSION,
    Chunk,
    Reference,
    check_latents,
    code_chunk,
    code_reference_chunk,
    code_warp_chunk,
)
from vcm.codec.memo import BoundedMemo
from vcm.codec.model import NO_MODEL_HASH, LatentModel, digest
from vcm.codec.parallel import in_background, kernel_cores, ordered_map
from vcm.codec.params import (
    DEFAULT_CHUNK_FRAMES,
    HELD_SEGMENT_FRAMES,
    TEMPORAL_MODES,
    CodecParams,
    auto_chunk_frames,
    chunks_in_flight,
    resolve_threads,
)
from vcm.codec.step_search import StepSample, choose_step
from vcm.codec.stream import (
    CHUNK_HEAD_SIZE,
    ENTROPY_CONSTRICTION_ANS,
    FIXED_BYTES,
    FLAG_BOUNDED,
    FLAG_TEMPORAL,
    INDEX_ENTRY_SIZE,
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


#: Topology sections kept per topology hash (the last few meshes coded in this process), as the
#: traversal is (spatial.traversal_for): a section depends on the mesh alone, and encoding it is
#: serial Python/numpy, 5-63 ms CPU on the shared sets (2-30 % of a one-thread encode; the
#: softbody's tetrahedra 63 ms). Only sections of at most this many bytes are kept, 16 MiB in all.
TOPOLOGY_MEMO_MAX_BYTES = 1 << 22
_TOPOLOGY_MEMO: BoundedMemo[bytes] = BoundedMemo(8, 1 << 24, TOPOLOGY_MEMO_MAX_BYTES, len)


def topology_section(topology: Topology) -> bytes:
    """``encode_topology(topology)``, from the memo when this mesh was coded before."""
    key = topology.hash_bytes()
    section = _TOPOLOGY_MEMO.get(key)
    if section is None:
        section = encode_topology(topology)
        _TOPOLOGY_MEMO.put(key, section)
    return section


def _chunk_stats(out: np.ndarray, block: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """:func:`_error_stats` and ``column_bounds(block)`` of a decoded chunk: on the compiled
    path one pass per slice of frames (the same numbers: each slice's norms summed by numpy as
    before, a maximum and minima do not depend on the order), else the numpy passes."""
    step = max(1, (1 << 21) // max(1, 3 * block.shape[1]))
    norms = np.empty(min(step, len(block)) * block.shape[1], np.float64)
    err_sum, err_max, lo, hi = 0.0, 0.0, None, None
    for t in range(0, len(block), step):
        o, b = out[t : t + step], block[t : t + step]
        part = norms[: len(b) * block.shape[1]]
        got = kernels.error_stats(o, b, part)
        if got is None:
            return (*_error_stats(out, block), *column_bounds(block))
        err_max = max(err_max, got[0])
        err_sum += float(part.sum())
        lo = got[1] if lo is None else np.minimum(lo, got[1])
        hi = got[2] if hi is None else np.maximum(hi, got[2])
    if lo is None:
        return (*_error_stats(out, block), *column_bounds(block))
    return err_sum, err_max, lo, hi


def _error_stats(out: np.ndarray, block: np.ndarray) -> tuple[float, float]:
    """(sum of per-vertex Euclidean errors, largest coordinate error) of a decoded chunk, a
    few frames at a time so the float64 differences stay near 16 MiB whatever the chunk."""
    err_sum, err_max = 0.0, 0.0
    step = max(1, (1 << 21) // max(1, 3 * block.shape[1]))
    for t in range(0, len(block), step):
        # One pass to the float64 difference, no |d| temporary (max and -min), the norms' sums in
        # place: the same values as before in 40 % less CPU (dance: 7.0 -> 3.8 ms per chunk).
        d = np.subtract(out[t : t + step], block[t : t + step], dtype=np.float64)
        err_max = max(err_max, float(d.max(initial=0.0)), -float(d.min(initial=0.0)))
        # Euclidean norms summed as norm(axis=-1) would, without its slow reduction over 3.
        np.multiply(d, d, out=d)
        d3 = d.reshape(-1, 3)
        sq = d3[:, 0] + d3[:, 1]
        sq += d3[:, 2]
        err_sum += float(np.sqrt(sq, out=sq).sum())
    return err_sum, err_max


#: Vertices the period test looks at (evenly spaced): enough for a mean, cheap at any V (1 ms
#: per 64-frame group; 512 took 7 ms, 9 % of the encoding of dance at Draco-11's bound).
LAG_SAMPLE_VERTICES = 128
#: A lag plan is tried where the sample's mean |x_t - x_(t-L)| is under this fraction of its
#: mean frame-to-frame motion |x_t - x_(t-1)|. Measured on the 13 shared sets' 64-frame groups
#: (2026-12-25): horse-gallop 0.000 (lag 24), the pose sets 0.33-0.75 (lag plans won under
#: 0.5 % there, for twice the encoding), every animation and cache 1.85-2.02.
LAG_TRY_RATIO = 0.25


#: A plan entry for a warp chunk (frames over the decoded frame before them, moved by fitted
#: per-segment transforms; stream version 7, docs/format.md 3.3.7).
WARP = object()
#: Frames of the window on which a long first group decides whether warp plans are tried.
WARP_WINDOW = 6
#: Largest mesh on which ``references="auto"`` tries warp plans: the segmentation holds a few
#: float64 arrays of K = 24 values per vertex (about 1.5 KiB per vertex at its peak).
WARP_MAX_VERTICES = 1 << 17
#: Warp plans are tried only at bounds under this fraction of the first group's bounding-box
#: diagonal: at 1 % a warp chunk's maps and labels cost more than the residual it saves (kept
#: on none of the 13 shared sets, though the gate passed on the 4 animal pose sets and their
#: one group coded a warp chunk for 15-25x the encoding CPU); at 0.1 % it won on those 4.
WARP_MAX_BOUND = 0.005
#: The gate's saving (the size proxy's bytes per frame, unmoved less warped) must reach this
#: many bytes per map parameter (K x 12 per frame) for warp plans to be tried. Measured at
#: Draco-11's bound and 0.1 % on the 13 shared sets (2026-12-25, K = 24, so 922 bytes): the
#: sets where warp chunks were kept saved 1,042-6,967 bytes per frame by the gate, those where
#: they were not 0-778 (a warp chunk's maps cost 250-440 bytes per frame there).
WARP_SAVED_PER_PARAM = 3.2
#: After a group whose warp plan lost, the groups that read its outcome skip the plan, and
#: try it again every this many groups (motion may change along a sequence).
WARP_RETRY_EVERY = 4
#: Group i decides from group i - WARP_OUTCOME_LAG's outcome (a fixed lag: the bytes do not
#: depend on the thread count, and on two cores no group waits for the one just before it).
WARP_OUTCOME_LAG = 2


#: Group i of a model-free bounded sequence codes its plain one-chunk coding with the spatial
#: coding (grid-first or closed loop) that group i - CODING_OUTCOME_LAG's kept, instead of trying
#: both (a chunk of at most 6 frames codes itself twice, a longer one a 4-frame window twice);
#: a fixed lag, as warp's, so the bytes do not depend on the thread count and on two cores no
#: group waits for the one just before it.
CODING_OUTCOME_LAG = 2
#: Groups whose index modulo this is under CODING_OUTCOME_LAG try both codings again (motion
#: may change along a sequence): at 677k vertices, 4-frame chunks, 2 groups in 16 code twice.
CODING_RETRY_EVERY = 16
#: A group whose two codings came within this fraction of each other passes no choice on: the
#: group reading it tries both again.
CODING_TIE_MARGIN = 0.02


#: Under this ratio (frames repeat their phase one period earlier almost exactly: horse-gallop
#: 0.000) the lag plan is coded alone, without the one-chunk coding to compare it with.
LAG_SURE_RATIO = 0.05
#: How much smaller two independent segments must code than one chunk of both, on the trial
#: window, for ``references="auto"`` to cut every group into independent segments.
SPLIT_MARGIN = 0.03
#: The split trial runs only at bounds of at least this fraction of the first group's bounding-box
#: diagonal: on the 13 shared sets independent 16-frame segments won at 1 % (animations) and
#: nowhere at 0.1 % or Draco-11's bound (docs/bench/rate.md), so finer bounds skip its cost.
SPLIT_TRIAL_MIN_BOUND = 0.005


def lag_ratio(block: np.ndarray) -> tuple[int, float]:
    """(L, ratio): the lag L in 2 .. n-1 frames of smallest mean |x_t - x_(t-L)| on a vertex
    sample of ``block`` [n, V, 3], and that mean over the mean motion |x_t - x_(t-1)|
    ((0, inf) for blocks under 4 frames or without motion)."""
    n, V = len(block), block.shape[1]
    if n < 4 or V == 0:
        return 0, float("inf")
    idx = np.unique(np.linspace(0, V - 1, min(V, LAG_SAMPLE_VERTICES)).round().astype(np.int64))
    x = block[:, idx].astype(np.float64)
    motion = float(np.abs(x[1:] - x[:-1]).mean())
    if motion == 0.0:  # a still block: one chunk codes it best
        return 0, float("inf")
    dist = [float(np.abs(x[L:] - x[:-L]).mean()) for L in range(2, n)]
    best = int(np.argmin(dist))
    return best + 2, dist[best] / motion


def find_lag(block: np.ndarray) -> int | None:
    """The period L (2 .. n-1 frames) of ``block`` [n, V, 3] worth a lag plan, or None: the
    L of :func:`lag_ratio`, kept when its distance is well under the mean motion between
    consecutive frames (cyclic motion: a walk or run cycle, a loop)."""
    lag, ratio = lag_ratio(block)
    return lag if ratio < LAG_TRY_RATIO else None


def reference_plans(block: np.ndarray, how: str, segment: int,
                    lag: int | None | bool = False) -> list[list[tuple[int, int, Reference | None]]]:
    """Cuts of a group [n, V, 3] into chunks (start, stop, reference or None for its key chunk)
    to try besides one chunk: lag chunks where :func:`find_lag` finds a period (``how``
    ``"auto"`` or ``"lag"``; ``lag``: its result when the caller has it), held segments of
    ``segment`` frames (``"held"``), independent segments (``"keys"``)."""
    n = len(block)
    plans = []
    if how in ("auto", "lag"):
        lag = find_lag(block) if lag is False else lag
        if lag is not None:
            plans.append([(0, lag, None)] + [(a, min(a + lag, n), Reference(REF_LAG, lag))
                                             for a in range(lag, n, lag)])
    if how in ("held", "keys") and n > segment:
        ref = Reference(REF_HELD) if how == "held" else None
        plans.append([(0, segment, None)] + [(a, min(a + segment, n), ref) for a in range(segment, n, segment)])
    return plans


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
        total_frames: the frame count of an iterator ``frames`` where known; besides the
            progress bar, it lets the automatic cut even out the last two groups
            (:func:`~vcm.codec.blocks.group_sizes`).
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
    topo_future = in_background(topology_section, topology) if topo_later else None
    topo_section = topology_section(topology) if store_topology and not topo_later else None

    # The automatic cut of a model-free bounded stream evens out its last two groups when their
    # count is even (group_sizes: the two cores finish together), where the length is known;
    # not where the split trial cuts groups into segments (uneven groups would leave short key
    # segments): the sizes are taken as the blocks are cut, after that trial's decision.
    n_known = len(frames) if isinstance(frames, np.ndarray) else total_frames
    even_tail = (model is None and bounded and not p.lossless and p.chunk_frames is None and bool(n_known)
                 and p.references in ("auto", "off", "lag"))

    def cut_sizes() -> Iterator[int]:
        plain = group_sizes(n_known, chunk_frames, even_tail=False)
        even = group_sizes(n_known, chunk_frames)
        for i, k in enumerate(plain):
            yield even[i] if not split and i >= len(plain) - 2 else k

    blocks = iter_blocks(frames, chunk_frames, n_vertices, cut_sizes() if even_tail else None)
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

    def code_one(start: int, block: np.ndarray, coding: str | None = None, trial: dict | None = None) -> _Coded:
        lat = None if model is None else check_latents(model.encode(block), len(block), (L, C))
        ch = code_chunk(block, lat, None if model is None else model.decode, step_vec, modes,
                        p.max_error, traversal=trav, spatial_coding=coding or p.spatial_coding, trial=trial)
        return _Coded(start, len(block), ch, *_chunk_stats(ch.positions, block))

    def code_plan(start: int, block: np.ndarray, plan: list, follow: bool = False,
                  lead: _Coded | None = None, quick: bool = False,
                  beat: int | None = None) -> list[_Coded] | None:
        """``plan``'s chunks in order; ``follow``: key chunks take the spatial coding of the
        group's first segment (``lead``, else the plan's first chunk) instead of trying both
        (:func:`follow_coding`); ``quick``: warp chunks segment the mesh as the trials do;
        ``beat``: the stream bytes of the plan to beat, so a warp chunk stops (and the plan
        returns None) once the plan cannot come in under it."""
        out: list[_Coded] = []
        for a, b, ref in plan:
            if ref is WARP:  # frames a..b-1 over the decoded frame a - 1, moved (version 7)
                prev = out[-1].chunk.positions[-1]
                params = warp.QUICK if quick else warp.WarpParams()
                if beat is not None:  # the body's bytes at which the plan is no longer smaller
                    params = dataclasses.replace(params, budget=beat - size(out) - WARP_CHUNK_OVERHEAD)
                try:
                    ch = code_warp_chunk(block[a:b], prev, p.max_error, trav, p.spatial_coding, params)
                except warp.OverBudget:
                    return None
                out.append(_Coded(start + a, b - a, ch, *_chunk_stats(ch.positions, block[a:b])))
                continue
            if ref is None:
                first = lead or (out[0] if out else None)
                coding = follow_coding(first) if follow and first is not None else None
                out.append(code_one(start + a, block[a:b], coding))
                continue
            frames = ref.base_frames(a, b - a)
            decoded = np.concatenate([c.chunk.positions for c in out])
            ch = code_reference_chunk(block[a:b], decoded[frames], ref, p.max_error, trav, p.spatial_coding)
            out.append(_Coded(start + a, b - a, ch, *_chunk_stats(ch.positions, block[a:b])))
        return out

    def size(coded: list[_Coded]) -> int:  # the stream bytes a cut costs: payloads, records, index rows
        return sum(len(c.chunk.payload) + CHUNK_HEAD_SIZE + INDEX_ENTRY_SIZE for c in coded)

    # A warp chunk's stream bytes besides its body: the kind byte, the reference field, the
    # chunk record and index row.
    WARP_CHUNK_OVERHEAD = 1 + len(Reference(REF_HELD).pack()) + CHUNK_HEAD_SIZE + INDEX_ENTRY_SIZE

    segment = p.segment_frames or HELD_SEGMENT_FRAMES

    def follow_coding(first: _Coded) -> str | None:
        """The spatial coding (grid-first or closed-loop) that ``first``, the group's first
        segment, chose under ``"auto"``, for the group's later segments: each short chunk
        otherwise codes a trial window both ways, a third of a 16-frame chunk's cost
        (docs/codec.md "References and segments"). None: the caller's own setting."""
        if p.spatial_coding != "auto":
            return None
        name = first.chunk.name.rsplit("+", 1)[-1]
        return {"kernel-loop": "closed-loop", "kernel-grid": "grid-first"}.get(name)

    def split_trial(block: np.ndarray) -> list[_Coded] | None:
        """The first group's first two segments coded as independent chunks, where they beat
        one chunk of both by :data:`SPLIT_MARGIN` (then every group is cut so, and these two
        are the first group's first chunks), else None. Measured: at 1 % of the diagonal on
        animations, not at finer bounds nor on physics caches (docs/bench/rate.md)."""
        lo, hi = column_bounds(block)
        diag = float(np.linalg.norm(hi.astype(np.float64) - lo))
        if len(block) < 2 * segment or not p.max_error or p.max_error < SPLIT_TRIAL_MIN_BOUND * diag:
            return None
        if lag_ratio(block)[1] < LAG_SURE_RATIO:  # a replayed period: lag chunks code it
            return None
        w = block[: 2 * segment]
        # Every coding after the first segment's takes its spatial coding (grid-first or closed
        # loop): the kept second segment as the group's later ones will, and the one-chunk
        # coding it is compared with, which is thrown away either way.
        first = code_one(0, w[:segment])
        coding = follow_coding(first)
        two = [first, code_one(segment, w[segment:], coding)]
        one = size([code_one(0, w, coding)])
        return two if size(two) < (1.0 - SPLIT_MARGIN) * one else None

    def warp_worth_trying(block: np.ndarray) -> bool:
        """Whether ``references="auto"`` tries warp plans (decided on the first group): a
        mesh of at most :data:`WARP_MAX_VERTICES` at a lossy bound under
        :data:`WARP_MAX_BOUND` of the diagonal, no replayed period, the gate's size proxy
        under :data:`vcm.codec.warp.TRY_RATIO` of the unmoved frame's and its saving at least
        :data:`WARP_SAVED_PER_PARAM` bytes per map parameter, and on a long group a window of
        :data:`WARP_WINDOW` frames mid-group coded smaller as a key frame and a warp chunk
        than as one chunk (docs/bench/rate.md "Warp chunks", "Warp's cost")."""
        if trav is None or not p.max_error or len(block) < 2 or n_vertices > WARP_MAX_VERTICES:
            return False
        lo, hi = column_bounds(block)
        if p.max_error >= WARP_MAX_BOUND * float(np.linalg.norm(hi.astype(np.float64) - lo)):
            return False
        if lag_ratio(block)[1] < LAG_SURE_RATIO:
            return False
        k = warp.segments_for(n_vertices, warp.WarpParams().segments)
        need = 8 * WARP_SAVED_PER_PARAM * k * warp.N_PARAMS  # bits
        held, moved = warp.gate_costs(block, p.max_error, trav, min_saving=need)
        if moved is None or moved >= warp.TRY_RATIO * held or held - moved < need:
            return False
        if len(block) < 2 * WARP_WINDOW:
            return True
        a = (len(block) - WARP_WINDOW) // 2
        w = block[a : a + WARP_WINDOW]
        moved = code_plan(0, w, [(0, 1, None), (1, WARP_WINDOW, WARP)], quick=True)
        return size(moved) < size([code_one(0, w)])

    split = False  # "auto": independent segments instead of one chunk per group (set below)
    warp_on = p.references == "warp"  # "auto": whether groups try a warp plan (set below)
    trial: list[_Coded] = []  # the split trial's chunks, the first group's first two
    # Per group index, once its warp decision is made: how many of the groups reading its
    # outcome (WARP_OUTCOME_LAG later, and so on) skip the warp plan; and the events they wait on.
    warp_skips: dict[int, int] = {}
    warp_decided: dict[int, threading.Event] = {}
    warp_lock = threading.Lock()

    def warp_event(i: int) -> threading.Event:
        with warp_lock:
            return warp_decided.setdefault(i, threading.Event())

    def warp_skips_left(i: int) -> int:
        """Groups still to skip at group ``i``, from group i - WARP_OUTCOME_LAG's outcome
        (waited for: it was submitted earlier, so it runs before this one)."""
        j = i - WARP_OUTCOME_LAG
        if j < 0:
            return 0
        warp_event(j).wait()
        with warp_lock:
            warp_decided.pop(j, None)
            return warp_skips.pop(j, 0)

    def warp_done(i: int, skips: int) -> None:
        with warp_lock:
            warp_skips[i] = skips
        warp_event(i).set()

    # The spatial coding each group's plain one-chunk coding kept (CODING_OUTCOME_LAG): None
    # where it had none (a lag plan, segments) or the group is still coding; read once.
    carry_coding = (model is None and bounded and not p.lossless and p.spatial_coding == "auto"
                    and trav is not None)
    coding_kept: dict[int, str | None] = {}
    coding_decided: dict[int, threading.Event] = {}

    def coding_event(i: int) -> threading.Event:
        with warp_lock:
            return coding_decided.setdefault(i, threading.Event())

    def carried_coding(i: int) -> str | None:
        """The spatial coding group ``i`` codes its plain chunk with (None: try both), from group
        i - CODING_OUTCOME_LAG's outcome (waited for: it was submitted earlier, so it runs first)."""
        if not carry_coding or i % CODING_RETRY_EVERY < CODING_OUTCOME_LAG:
            return None
        j = i - CODING_OUTCOME_LAG
        coding_event(j).wait()
        with warp_lock:
            coding_decided.pop(j, None)
            return coding_kept.pop(j, None)

    def coding_decisive(compared: dict) -> bool:
        """Whether a group's choice between the two codings is worth following: not a near tie
        (within CODING_TIE_MARGIN; at 1 % of the 677k elephant's diagonal a 4-frame chunk chose
        grid-first by 0.3 % where its neighbours' closed loops were 4-8 % smaller)."""
        sizes = compared.get("sizes")
        if sizes is None or sizes[0] is None:  # not compared, or the closed loop broke the bound
            return True
        loop_size, grid_size = sizes
        return abs(loop_size - grid_size) >= CODING_TIE_MARGIN * min(loop_size, grid_size)

    def coding_done(i: int, coding: str | None) -> None:
        if not carry_coding:
            return
        with warp_lock:
            coding_kept[i] = coding
        coding_event(i).set()

    def code(item: tuple[int, tuple[int, np.ndarray]]) -> list[_Coded]:
        """One group of at most ``chunk_frames`` frames: one chunk (or independent segments
        where the trial chose them), or a cut into a key chunk and reference chunks where that
        is smaller (docs/codec.md "References and segments"). ``item``: the group's index,
        its first frame and its frames."""
        index, (start, block) = item
        outcome: list[str | None] = [None]  # the plain chunk's spatial coding, for group index + lag
        try:
            if not warp_on:
                return code_group(start, block, True, carried_coding(index), outcome)[0]
            skips, tried, won = 0, False, False
            try:
                coding = carried_coding(index)
                left = warp_skips_left(index)
                best, tried, won = code_group(start, block, left == 0, coding, outcome)
                skips = 0 if won else (WARP_RETRY_EVERY - 1 if tried else max(left - 1, 0))
                return best
            finally:  # set even when coding failed: later groups never wait forever
                warp_done(index, skips)
        finally:
            coding_done(index, outcome[0])

    def code_group(start: int, block: np.ndarray, may_warp: bool, coding: str | None = None,
                   outcome: list | None = None) -> tuple[list[_Coded], bool, bool]:
        """:func:`code` of one group: (its chunks, whether a warp plan was coded, whether it
        was kept); ``may_warp``: False skips the warp plan; ``coding``: the plain one-chunk
        coding's spatial coding (None: the caller's setting), whose result goes in ``outcome[0]``."""
        n = len(block)
        lag, ratio = lag_ratio(block) if bounded and p.references in ("auto", "lag") else (0, float("inf"))
        plans = reference_plans(block, p.references, segment, lag if ratio < LAG_TRY_RATIO else None) \
            if bounded and p.references != "off" else []
        if plans and p.references == "auto" and ratio < LAG_SURE_RATIO:
            best = code_plan(start, block, plans.pop(0))  # a replayed period: no need to compare
        elif split and n > segment:
            done = trial if start == 0 and trial else []
            rest = [(a, min(a + segment, n), None) for a in range(len(done) * segment, n, segment)]
            best = done + code_plan(start, block, rest, follow=True, lead=done[0] if done else None)
        else:
            compared: dict = {}
            best = [code_one(start, block, coding, compared)]
            if outcome is not None and coding_decisive(compared):
                outcome[0] = follow_coding(best[0])
        tried = (warp_on and n >= 2 and trav is not None and bool(p.max_error) and ratio >= LAG_SURE_RATIO
                 and may_warp)
        for plan in plans:
            coded = code_plan(start, block, plan)
            if size(coded) < size(best):
                best = coded
        won = False
        if tried:  # last: it stops once it cannot beat the best of the others
            coded = code_plan(start, block, [(0, 1, None), (1, n, WARP)], beat=size(best))
            if coded is not None and size(coded) < size(best):
                best, won = coded, True
        if not keep_reconstruction:  # only the payload travels back: memory stays per chunk
            for c in best:
                c.chunk.positions, c.chunk.latents = np.empty((0, n_vertices, 3), np.float32), None
        return best, tried, won

    stats: dict = {"err_sum": 0.0, "max": 0.0, "lo": None, "hi": None}
    used: dict[str, int] = {}
    kept_lat: list[np.ndarray] = []
    kept_pos: list[np.ndarray] = []
    nbytes = {"latent": 0, "residual": 0, "payload": 0}

    def run(f: IO[bytes]) -> int:
        nonlocal split, warp_on
        source: Iterable = chain(buffered, blocks)
        if bounded and p.references == "auto":
            source = iter(source)
            head = next(source, None)
            if head is not None:
                trial[:] = split_trial(head[1]) or []
                split = bool(trial)
                warp_on = p.warp and not split and warp_worth_trying(head[1])
                source = chain([head], source)
        in_flight = chunks_in_flight(threads, chunk_frames, n_vertices)
        groups = ordered_map(code, enumerate(source), threads, in_flight)
        coded_chunks: Iterable[_Coded] = (c for group in groups for c in group)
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
            if ch.payload[0] & warp.KIND_WARP:
                header.version = max(header.version, warp.WARP_VERSION)  # finish() rewrites the header
            elif ch.payload[0] & KIND_REFERENCE:
                header.version = max(header.version, REFERENCE_VERSION)
            elif ch.residual_bytes:  # the residual block ends the payload; a mapped lossless one needs
                # version 6 (a warp chunk's body is its field and frame blocks, never lossless)
                header.version = max(header.version,
                                     lossless.block_version(ch.payload[len(ch.payload) - ch.residual_bytes:]))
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
