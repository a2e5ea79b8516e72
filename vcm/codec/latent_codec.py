"""Compress mesh sequences through an autoencoder's latents; read them back.

The codec never sees a network: it receives ``encode(positions[n,V,3]) -> latents[n,L,C]``
and ``decode(latents) -> positions`` callables on float32 numpy arrays (a trained
``ModelBundle``, or :class:`vcm.codec.pca.PCAModel` in tests).

Per chunk (``chunk_frames`` frames, each chunk decodable on its own):

1. latents are quantised per channel on a uniform grid (``step``, or a step found by
   bisection for a ``mean_error`` or ``rate`` target on a sample of the frames);
2. the integer indices are optionally predicted from the previous decoded frame (closed
   loop, exact in the integer domain) and entropy coded (:mod:`vcm.codec.entropy`);
3. with ``max_error=E`` the decoder's own reconstruction of the *quantised* latents is
   corrected by a residual on a grid of step just under 2E, so every decoded coordinate is
   within E of the input (see :mod:`vcm.codec.residual`).
"""

from __future__ import annotations

import math
import os
import struct
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO

import numpy as np

from vcm.codec import residual as res
from vcm.codec import spatial
from vcm.codec.entropy import ByteReader, decode_ints, encode_ints
from vcm.codec.model import NO_MODEL_HASH, LatentModel, digest
from vcm.codec.quantize import PRED_NAMES, dequantize, predict, quantize, unpredict
from vcm.codec.stream import (
    CHUNK_HEAD_SIZE,
    ENTROPY_CONSTRICTION_ANS,
    FIXED_BYTES,
    FLAG_BOUNDED,
    FLAG_NAMES,
    FLAG_TEMPORAL,
    INDEX_ENTRY_SIZE,
    MAX_CHUNK_VALUES,
    SECTION_OVERHEAD,
    TEMPORAL_CODES,
    VERSION,
    Container,
    StreamHeader,
    StreamWriter,
)
from vcm.codec.topology_section import decode_topology, encode_topology
from vcm.errors import InputError, StreamError, TopologyMismatchError
from vcm.formats.atomic import atomic_write
from vcm.formats.sequence import DEFAULT_CHUNK as DEFAULT_CHUNK_FRAMES
from vcm.formats.topology import Topology

Encode = Callable[[np.ndarray], np.ndarray]
Decode = Callable[[np.ndarray], np.ndarray]

_TEMPORAL_MODES = {"off": (0,), "on": (1,), "order2": (2,), "auto": (0, 1, 2)}
_GRAN_CHANNEL, _GRAN_ELEMENT = 0, 1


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
    latents: np.ndarray | None = field(default=None, repr=False)
    positions: np.ndarray | None = field(default=None, repr=False)


# ---------------------------------------------------------------------------- latent blocks
def _latent_ctx(n: int, L: int, C: int, mode: int, gran: int) -> tuple[np.ndarray, int]:
    """Context per latent symbol: channel (or element) x (intra frame | predicted frame)."""
    chan = np.broadcast_to(np.arange(C), (L, C))
    base = chan if gran == _GRAN_CHANNEL else np.arange(L * C).reshape(L, C)
    g = C if gran == _GRAN_CHANNEL else L * C
    ctx = np.empty((n, L, C), np.int64)
    if mode == 0:
        ctx[:] = base
        return ctx, g
    # Unpredicted first frame gets per-channel contexts of its own: its statistics are the
    # latents' absolute values, unlike the small prediction residuals of later frames.
    ctx[0] = chan
    ctx[1:] = C + base
    return ctx, C + g


def encode_latent_indices(k: np.ndarray, modes: Iterable[int]) -> tuple[int, int, bytes]:
    """Best (prediction mode, context granularity, block) for indices ``k`` [n, L, C]."""
    n, L, C = k.shape
    best: tuple[int, int, bytes] | None = None
    grans = (_GRAN_CHANNEL,) if L == 1 else (_GRAN_CHANNEL, _GRAN_ELEMENT)
    for mode in modes:
        s = predict(k, mode)
        if mode and s.size and np.abs(s).max() >= 1 << 31:
            continue  # order-2 residuals of huge indices can leave int32; intra always fits
        for gran in grans:
            ctx, n_ctx = _latent_ctx(n, L, C, mode, gran)
            blob = encode_ints(s, ctx, n_ctx)
            if best is None or len(blob) < len(best[2]):
                best = (mode, gran, blob)
    if best is None:  # every requested predictor overflowed: fall back to intra
        return encode_latent_indices(k, (0,))
    return best


def decode_latent_indices(r: ByteReader, n: int, L: int, C: int, mode: int, gran: int) -> np.ndarray:
    if mode not in PRED_NAMES or gran not in (_GRAN_CHANNEL, _GRAN_ELEMENT):
        raise StreamError(f"{r.what}: unknown latent coding mode")
    ctx, n_ctx = _latent_ctx(n, L, C, mode, gran)
    s = decode_ints(r, n * L * C, ctx, n_ctx).reshape(n, L, C)
    return unpredict(s, mode)


# ---------------------------------------------------------------------------- helpers
def _check_latents(lat: np.ndarray, n: int, latent_shape: tuple[int, int]) -> np.ndarray:
    lat = np.asarray(lat)
    if lat.shape != (n, *latent_shape):
        raise TopologyMismatchError(
            f"encoder returned latents of shape {lat.shape}, expected {(n, *latent_shape)}"
        )
    if not np.all(np.isfinite(lat)):
        raise InputError("encoder returned NaN/Inf latents")
    return lat.astype(np.float32, copy=False)


def _check_recon(rec: np.ndarray, n: int, n_vertices: int) -> np.ndarray:
    rec = np.asarray(rec)
    if rec.shape != (n, n_vertices, 3):
        raise TopologyMismatchError(
            f"decoder returned shape {rec.shape}, expected {(n, n_vertices, 3)} "
            "(model and stream are for different meshes?)"
        )
    return np.ascontiguousarray(rec, np.float32)


def recon_crc(rec: np.ndarray) -> int:
    """CRC32 of the float32 little-endian bytes of a decoder reconstruction."""
    return zlib.crc32(np.ascontiguousarray(rec, "<f4").tobytes())


def _iter_blocks(
    frames: Iterable[tuple[int, np.ndarray]] | np.ndarray, chunk_frames: int, n_vertices: int
) -> Iterator[tuple[int, np.ndarray]]:
    """Re-cut any (start, block) sequence or [T,V,3] array into validated chunks."""

    def check(block: np.ndarray, start: int) -> np.ndarray:
        block = np.asarray(block)
        if block.ndim != 3 or block.shape[1:] != (n_vertices, 3):
            raise TopologyMismatchError(
                f"frames {start}..: shape {block.shape[1:]} does not match {n_vertices} vertices"
            )
        bad = ~np.isfinite(block).all(axis=(1, 2))
        if bad.any():
            raise InputError(f"frame {start + int(np.argmax(bad))} has NaN/Inf coordinates")
        return block.astype(np.float32, copy=False)

    if isinstance(frames, np.ndarray):
        arr = check(frames, 0)
        for s in range(0, len(arr), chunk_frames):
            yield s, arr[s : s + chunk_frames]
        return
    pending: list[np.ndarray] = []
    n_pending, emitted, expect = 0, 0, 0
    for start, block in frames:
        if start != expect:
            raise InputError(f"frame blocks are not contiguous (got start {start}, expected {expect})")
        block = check(block, start)
        expect += len(block)
        pending.append(block)
        n_pending += len(block)
        while n_pending >= chunk_frames:
            buf = np.concatenate(pending) if len(pending) > 1 else pending[0]
            yield emitted, buf[:chunk_frames]
            emitted += chunk_frames
            rest = buf[chunk_frames:]
            pending, n_pending = ([rest] if len(rest) else []), len(rest)
    if n_pending:
        yield emitted, np.concatenate(pending)


# ---------------------------------------------------------------------------- chunk coding
#: Chunk kind byte (version 2): bit 0 latents present, bits 1-3 residual coding + 1.
KIND_LATENTS = 1
_RES_SHIFT = 1


def chunk_kind_name(kind: int) -> str:
    """Readable name of a chunk kind byte, e.g. ``"latents+spatial"``, ``"spatial"``."""
    parts = ["latents"] if kind & KIND_LATENTS else []
    rc = (kind >> _RES_SHIFT) & 7
    if rc:
        parts.append(res.RES_NAMES.get(rc - 1, "?"))
    return "+".join(parts) or "empty"


@dataclass
class _Chunk:
    payload: bytes
    latents: np.ndarray | None
    positions: np.ndarray
    name: str
    latent_bytes: int
    residual_bytes: int


def _code_chunk(
    block: np.ndarray,
    lat: np.ndarray | None,
    decode: Decode | None,
    step: np.ndarray,
    modes: tuple[int, ...],
    max_error: float | None,
    res_families: tuple[int, ...] | None = None,
    traversal: spatial.Traversal | None = None,
    search: bool = False,
    spatial_coding: str = "auto",
) -> _Chunk:
    """The smallest coding of one chunk: latents (+ residual), or the residual alone.

    ``search``: a quick size for step searches (latents + grid-first residual only; the
    residual alone does not depend on the step).
    """
    n = len(block)
    options: list[_Chunk] = []
    if lat is not None:
        k = quantize(lat, step)
        mode, gran, lblob = encode_latent_indices(k, modes)
        lat_hat = dequantize(k, step)
        rec = _check_recon(decode(lat_hat), n, block.shape[1])
        head = struct.pack("<BBI", mode, gran, recon_crc(rec))
        lname = "latents" if mode == 0 else f"latents({PRED_NAMES[mode]})"
        if max_error is None:
            kind = KIND_LATENTS
            return _Chunk(bytes([kind]) + head + lblob, lat_hat, rec, lname, len(lblob), 0)
        rmode, rblob, out = res.encode_residual(block, rec, max_error, modes, res_families, traversal,
                                                spatial_coding="grid-first" if search else spatial_coding)
        kind = KIND_LATENTS | ((rmode + 1) << _RES_SHIFT)
        options.append(_Chunk(bytes([kind]) + head + lblob + rblob, lat_hat, out,
                              f"{lname}+{res.RES_NAMES[rmode]}", len(lblob), len(rblob)))
    if max_error is not None and (traversal is not None or lat is None) and not (search and options):
        zero = np.zeros_like(block)
        rmode, rblob, out = res.encode_residual(block, zero, max_error, () if traversal else (0, 1),
                                                res_families, traversal, spatial_coding=spatial_coding)
        kind = (rmode + 1) << _RES_SHIFT
        options.append(_Chunk(bytes([kind]) + rblob, None, out, res.RES_NAMES[rmode], 0, len(rblob)))
    return min(options, key=lambda c: len(c.payload))


# ---------------------------------------------------------------------------- step search
class _Sample:
    """Frames used to choose the step: their latents, computed once."""

    def __init__(self, blocks: list[np.ndarray], encode: Encode, latent_shape: tuple[int, int],
                 traversal: spatial.Traversal | None = None):
        self.blocks = blocks
        self.latents = [_check_latents(encode(b), len(b), latent_shape) for b in blocks]
        self.frames = sum(len(b) for b in blocks)
        self.vertices = blocks[0].shape[1]
        self.traversal = traversal

    def reference_step(self) -> float:
        """A step of the order of the latents' spread (start of every search)."""
        z = np.concatenate([x.reshape(-1, x.shape[-1]) for x in self.latents])
        s = float(np.median(z.std(axis=0)))
        return s if s > 0 and math.isfinite(s) else 1.0

    def mean_error(self, step: np.ndarray | None, decode: Decode) -> float:
        """Mean decoded error at ``step`` (None: unquantised latents, the model's floor)."""
        tot = 0.0
        for b, z in zip(self.blocks, self.latents, strict=True):
            zq = z if step is None else dequantize(quantize(z, step), step)
            rec = _check_recon(decode(zq), len(b), self.vertices)
            tot += float(np.linalg.norm(rec.astype(np.float64) - b, axis=-1).sum())
        return tot / (self.frames * self.vertices)

    def bytes(self, step, decode, modes, max_error, families=None) -> int:
        tot = 0
        for b, z in zip(self.blocks, self.latents, strict=True):
            if max_error is None:
                tot += len(encode_latent_indices(quantize(z, step), modes)[2])
            else:
                tot += len(_code_chunk(b, z, decode, step, modes, max_error, families, self.traversal,
                                       search=True).payload)
            tot += CHUNK_HEAD_SIZE + INDEX_ENTRY_SIZE
        return tot

    def bpvf(self, nbytes: int) -> float:
        return 8.0 * nbytes / (self.frames * self.vertices)


def _bisect_log(
    f: Callable[[float], float], target: float, s0: float, increasing: bool, iters: int = 14, rtol: float = 0.01
) -> float:
    """Largest (increasing f) / smallest (decreasing f) step with f(step) <= target."""
    ok, bad = None, None
    s = s0
    for _ in range(40):  # bracket by factors of 4, within 1e-6..1e6 of the reference
        try:
            v = f(s)
        except InputError:  # step so small that indices overflow: treat as infeasible
            v = math.inf if increasing else -math.inf
            if not increasing:
                break
        if v <= target:
            ok = s
            if bad is not None:
                break
            s = s * 4 if increasing else s / 4
        else:
            bad = s
            if ok is not None:
                break
            s = s / 4 if increasing else s * 4
        if s > 1e6 * s0 or s < 1e-6 * s0:
            break
    if ok is None:
        return math.nan
    if bad is None:
        return ok
    for _ in range(iters):
        mid = math.sqrt(ok * bad)
        v = f(mid)
        if v <= target:
            ok = mid
            if v >= target * (1 - rtol):
                break
        else:
            bad = mid
    return ok


#: Without a target, the latent step adds this factor to the model's reconstruction error.
DEFAULT_ERROR_MARGIN = 1.05


def _choose_step(
    sample: _Sample, decode: Decode, modes, *, mean_error, rate, max_error, fixed_bits_per_vf: float = 0.0
) -> float:
    s0 = sample.reference_step()
    C = sample.latents[0].shape[-1]

    def vec(s: float) -> np.ndarray:
        return np.full(C, s, np.float32)

    if mean_error is None and rate is None and max_error is None:
        # No target: quantise so finely that it adds 5 % to the model's own error, the knee
        # of the rate-distortion curve (coarser steps save little rate, finer ones none).
        mean_error = DEFAULT_ERROR_MARGIN * sample.mean_error(None, decode)
    if mean_error is not None:
        floor = sample.mean_error(None, decode)
        if mean_error <= floor * 1.001:
            raise InputError(
                f"mean_error target {mean_error:.4g} is below the model's own reconstruction "
                f"error {floor:.4g} on these frames; use max_error for tighter bounds"
            )
        s = _bisect_log(lambda s: sample.mean_error(vec(s), decode), mean_error, s0 / 16, True)
    elif rate is not None:
        s = _bisect_log(
            lambda s: sample.bpvf(sample.bytes(vec(s), decode, modes, None)) + fixed_bits_per_vf,
            rate,
            s0 / 16,
            False,
        )
        if math.isnan(s):
            raise InputError(f"rate target {rate:g} bpvf is below what the coder can reach")
    else:
        # Error-bounded without a step: coarse-to-fine search for the step that minimises the
        # total (latent + residual) size on the sample; Laplace only to keep it quick.
        def total(s: float) -> int:
            return sample.bytes(vec(s), decode, modes, max_error, (1,))

        grid = [s0 * 2.0**j for j in range(2, -12, -1)]
        sizes: list[int] = []
        for s in grid:
            sizes.append(total(s))
            if len(sizes) >= 3 and sizes[-1] > sizes[-2] > sizes[-3]:
                break
        i = int(np.argmin(sizes))
        best, best_size = grid[i], sizes[i]
        for s in (best * 2**0.5, best / 2**0.5):
            v = total(s)
            if v < best_size:
                best, best_size = s, v
        s = best
    if math.isnan(s):
        raise InputError("could not find a quantisation step for the target")
    return float(np.float32(s))


# ---------------------------------------------------------------------------- compress
@dataclass
class CodecParams:
    """How :func:`compress` codes a sequence (every field optional).

    Attributes:
        max_error: E > 0: every decoded coordinate within E of the input (the error-bounded
            layer). Required without a model. None: latents only, lossy without a bound.
        step: latent quantisation step (data units of the latents).
        mean_error: target mean per-vertex Euclidean error; the step is bisected on the
            decoded error of a sample of the frames (``sample_frames``).
        rate: target bits per vertex per frame (latents only).
        temporal: latent prediction: ``"off"``, ``"on"`` (delta from the previous decoded
            frame), ``"order2"`` or ``"auto"`` (per chunk, whichever codes smallest).
        chunk_frames: frames per independently decodable chunk; None picks 64, fewer for
            meshes too large for the decoding cap (``stream.MAX_CHUNK_VALUES``).
        sample_frames: frames used for step searches.
        frame_rate: stored for players; not used by the codec.
        spatial: try the spatio-temporal predictor for the error-bounded layer (needs the
            topology); per chunk the smallest coding is kept.
        spatial_coding: ``"auto"`` (per chunk, grid-first or closed-loop by estimated size),
            ``"grid-first"`` or ``"closed-loop"`` (for measurements and tests).
    """

    max_error: float | None = None
    step: float | None = None
    mean_error: float | None = None
    rate: float | None = None
    temporal: str = "auto"
    chunk_frames: int | None = None
    sample_frames: int = 128
    frame_rate: float | None = None
    spatial: bool = True
    spatial_coding: str = "auto"

    def validate(self, has_model: bool) -> None:
        """Raise :class:`InputError` for contradictory or out-of-range settings."""
        if sum(x is not None for x in (self.step, self.mean_error, self.rate)) > 1:
            raise InputError("give at most one of step, mean_error, rate")
        if self.rate is not None and self.max_error is not None:
            raise InputError("a rate target and a max_error bound cannot both be guaranteed")
        for name in ("step", "mean_error", "rate", "max_error"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive number, got {v}")
        if self.temporal not in _TEMPORAL_MODES:
            raise InputError(f"temporal must be one of {sorted(_TEMPORAL_MODES)}, got {self.temporal!r}")
        if self.spatial_coding not in ("auto", "grid-first", "closed-loop"):
            raise InputError("spatial_coding must be auto, grid-first or closed-loop, "
                             f"got {self.spatial_coding!r}")
        if self.chunk_frames is not None and not 1 <= self.chunk_frames <= 65535:
            raise InputError("chunk_frames must be in 1..65535")
        if not has_model:
            if self.max_error is None:
                raise InputError("a stream without a model needs an error bound (max_error)")
            if any(x is not None for x in (self.step, self.mean_error, self.rate)):
                raise InputError("step, mean_error and rate set the latents: they need a model")


def auto_chunk_frames(n_vertices: int, latent_values: int = 0, wanted: int = DEFAULT_CHUNK_FRAMES) -> int:
    """``wanted`` frames per chunk, fewer where a chunk would pass the decoding cap."""
    per_frame = max(3 * int(n_vertices), int(latent_values), 1)
    fit = MAX_CHUNK_VALUES // per_frame
    if fit < 1:
        raise InputError(
            f"meshes of {n_vertices} vertices exceed the stream's decoding cap "
            f"({MAX_CHUNK_VALUES // 3} vertices)"
        )
    return int(min(wanted, fit))


def _sample_blocks(blocks: Iterator, chunks, n_sample: int) -> tuple[list, list, Iterator]:
    """Blocks used for the step search, what was buffered to get them, the rest."""
    if isinstance(chunks, np.ndarray):
        all_blocks = list(blocks)  # views, no copy
        idx = np.unique(np.linspace(0, len(all_blocks) - 1, n_sample).round().astype(int))
        sample = [all_blocks[i][1] for i in idx] if all_blocks else []
        return sample, [], iter(all_blocks)
    buffered = []
    for item in blocks:
        buffered.append(item)
        if len(buffered) >= n_sample:
            break
    return [b for _, b in buffered], buffered, blocks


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
) -> CompressReport:
    """Compress frames into a ``.vcm`` stream at ``out_path`` (written atomically).

    Args:
        frames: ``(start, block[n,V,3])`` pairs in frame order (e.g.
            ``MeshSequence.chunks()``), or a whole ``[T,V,3]`` array.
        model: a :class:`~vcm.codec.model.LatentModel`, or None for no model (positions
            predicted from earlier frames and decoded neighbours only; needs ``max_error``
            and ``topology``).
        out_path: output path, or a seekable binary file object (used as is).
        params: :class:`CodecParams` (default: latents only, no bound).
        topology: the mesh; needed without a model, and for the spatio-temporal predictor.
            It is stored in the stream when no external model is needed to decode it
            (no model, or ``embedded_model``), so such a stream decodes on its own.
        embedded_model: decoder-only model bundle bytes to embed (self-contained stream).
        progress: show a tqdm progress bar (of chunks; ``total_frames`` gives it an end when
            ``frames`` is an iterator).
        keep_reconstruction: also return the encoder-side decoded latents and positions.

    Raises:
        InputError: bad parameters or frames; TopologyMismatchError: shapes disagree.
    """
    t0 = time.perf_counter()
    p = params or CodecParams()
    p.validate(model is not None)
    if topology is None and model is None:
        raise InputError("a stream without a model needs the topology")
    if model is not None:
        L, C = (int(x) for x in model.latent_shape)
        topology_hash = digest(model.topology_hash, "topology_hash")
        model_hash = digest(model.model_hash, "model_hash")
        if topology is not None and topology.hash_bytes() != topology_hash:
            raise TopologyMismatchError("model was trained for another mesh topology")
        n_vertices = topology.n_vertices if topology is not None else getattr(model, "n_vertices", None)
    else:
        L = C = 0
        topology_hash, model_hash = topology.hash_bytes(), NO_MODEL_HASH
        n_vertices = topology.n_vertices
    if n_vertices is None:
        first = frames if isinstance(frames, np.ndarray) else None
        if first is None:
            frames = iter(frames)
            head = next(frames, None)
            if head is None:
                raise InputError("no frames to compress")
            frames = _chain([head], frames)
            n_vertices = int(np.asarray(head[1]).shape[1])
        else:
            n_vertices = int(first.shape[1])
    chunk_frames = auto_chunk_frames(n_vertices, L * C, p.chunk_frames or DEFAULT_CHUNK_FRAMES)
    if p.chunk_frames and chunk_frames < p.chunk_frames:  # an explicit chunk must fit the cap too
        raise InputError(f"chunk of {p.chunk_frames} frames exceeds the decoding cap "
                         f"({MAX_CHUNK_VALUES} values)")
    modes = _TEMPORAL_MODES[p.temporal]
    bounded = p.max_error is not None
    trav = spatial.traversal_for(topology) if (bounded and p.spatial and topology is not None) else None
    store_topology = topology is not None and (model is None or embedded_model is not None)
    topo_section = encode_topology(topology) if store_topology else None

    blocks = _iter_blocks(frames, chunk_frames, n_vertices)
    buffered: list[tuple[int, np.ndarray]] = []
    step = p.step
    if model is not None and step is None:
        n_sample = max(1, math.ceil(p.sample_frames / chunk_frames))
        sample_blocks, buffered, blocks = _sample_blocks(blocks, frames, n_sample)
        if not sample_blocks:
            raise InputError("no frames to compress")
        sample = _Sample(sample_blocks, model.encode, (L, C), trav)
        # Header, sections and trailer do not depend on the step: spread them over the whole
        # sequence when its length is known, else (conservatively) over the sample.
        n_total = len(frames) if isinstance(frames, np.ndarray) else sample.frames
        fixed = FIXED_BYTES + 4 * C + sum(
            SECTION_OVERHEAD + len(b) for b in (embedded_model, topo_section) if b is not None
        )
        step = _choose_step(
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
    stats = {"err_sum": 0.0, "max": 0.0, "lo": None, "hi": None}
    used: dict[str, int] = {}
    kept_lat: list[np.ndarray] = []
    kept_pos: list[np.ndarray] = []
    nbytes = {"latent": 0, "residual": 0}

    def run(f: IO[bytes]) -> int:
        w = StreamWriter(f, header, embedded_model, topo_section)
        source: Iterable = _chain(buffered, blocks)
        if progress:
            from tqdm import tqdm

            n_all = len(frames) if isinstance(frames, np.ndarray) else total_frames
            source = tqdm(source, unit="chunk", desc="compress",
                          total=None if n_all is None else -(-n_all // chunk_frames))
        for start, block in source:
            lat = None if model is None else _check_latents(model.encode(block), len(block), (L, C))
            ch = _code_chunk(block, lat, None if model is None else model.decode, step_vec, modes,
                             p.max_error, traversal=trav, spatial_coding=p.spatial_coding)
            w.write_chunk(start, len(block), ch.payload)
            used[ch.name] = used.get(ch.name, 0) + 1
            nbytes["latent"] += ch.latent_bytes
            nbytes["residual"] += ch.residual_bytes
            d = ch.positions.astype(np.float64) - block
            stats["err_sum"] += float(np.linalg.norm(d, axis=-1).sum())
            stats["max"] = max(stats["max"], float(np.abs(d).max()))
            lo, hi = block.min(axis=(0, 1)), block.max(axis=(0, 1))
            stats["lo"] = lo if stats["lo"] is None else np.minimum(stats["lo"], lo)
            stats["hi"] = hi if stats["hi"] is None else np.maximum(stats["hi"], hi)
            if keep_reconstruction:
                if ch.latents is not None:
                    kept_lat.append(ch.latents)
                kept_pos.append(ch.positions)
        if w.n_frames == 0:
            raise InputError("no frames to compress")
        temporal_used = any(("delta" in k or "order2" in k or "spatial" in k) for k in used)
        return w.finish(FLAG_TEMPORAL if temporal_used else 0)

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
    if model is None:
        mode = "max_error (no model)"
    else:
        mode = "step" if p.mean_error is None and p.rate is None else ("mean_error" if p.mean_error else "rate")
        if bounded:
            mode = f"max_error+{mode}" if p.step is not None else "max_error"
    return CompressReport(
        path=path,
        frames=n_frames,
        vertices=int(n_vertices),
        bytes=total,
        bpvf=8.0 * total / (n_frames * n_vertices),
        mode=mode,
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
        latents=np.concatenate(kept_lat) if keep_reconstruction and kept_lat else None,
        positions=np.concatenate(kept_pos) if keep_reconstruction else None,
    )


def _chain(first: list, rest: Iterator) -> Iterator:
    yield from first
    yield from rest


# ---------------------------------------------------------------------------- reading
class StreamReader(Container):
    """An opened ``.vcm`` stream: validated header and index; decodes chunks on demand."""

    @property
    def has_model(self) -> bool:
        """Whether chunks may carry latents (False: decodes without any model)."""
        return self.header.latent_shape != (0, 0)

    def topology(self) -> Topology | None:
        """The mesh stored in the stream's topology section (None when it has none)."""
        if self.topology_section is None:
            return None
        if not hasattr(self, "_topology"):
            self._topology = decode_topology(
                self.topology_section, self.header.n_vertices, self.header.topology_hash, self.path or "stream"
            )
        return self._topology

    def check(
        self,
        topology_hash: bytes | str | None = None,
        model_hash: bytes | str | None = None,
        latent_shape: tuple[int, int] | None = None,
    ) -> None:
        """Raise :class:`TopologyMismatchError` if the stream is for another mesh or model
        (``latent_shape``: the model's, which the header must repeat)."""
        h = self.header
        if topology_hash is not None and digest(topology_hash, "topology_hash") != h.topology_hash:
            raise TopologyMismatchError("stream was made for a different mesh topology", self.path)
        if model_hash is not None and self.has_model and digest(model_hash, "model_hash") != h.model_hash:
            raise TopologyMismatchError("stream was made with a different model", self.path)
        if latent_shape is not None and self.has_model and tuple(latent_shape) != h.latent_shape:
            raise StreamError(f"stream header declares latents {h.latent_shape}, its model has "
                              f"{tuple(latent_shape)} (corrupt)", self.path)

    def _chunks_for(self, start: int, stop: int) -> list[int]:
        if start >= stop:
            return []
        return [
            i
            for i, e in enumerate(self.chunk_index)
            if e.first_frame < stop and e.first_frame + e.n_frames > start
        ]

    def _range(self, start: int, stop: int | None) -> tuple[int, int]:
        n = self.header.n_frames
        stop = n if stop is None else stop
        if not 0 <= start <= stop <= n:
            raise InputError(f"frame range {start}:{stop} outside 0:{n}", self.path)
        return start, stop

    def _parse(self, i: int) -> tuple[ByteReader, int, np.ndarray | None, int]:
        """Chunk ``i``: (reader at its residual, kind byte, latents or None, recon CRC)."""
        e = self.chunk_index[i]
        L, C = self.header.latent_shape
        r = ByteReader(self.read_chunk(i), what=f"{self.path or 'stream'}: chunk {i}")
        if self.header.version == 1:
            kind = KIND_LATENTS
        else:
            kind = r.u8()
            if kind >> (_RES_SHIFT + 3) or (kind & KIND_LATENTS and not self.has_model):
                raise StreamError(f"chunk {i} has an unknown coding (corrupt)", self.path)
            if not self.header.bounded and not kind & KIND_LATENTS:
                raise StreamError(f"chunk {i} has no data (corrupt)", self.path)
        if not kind & KIND_LATENTS:
            return r, kind, None, 0
        mode, gran, crc = r.unpack("BBI")
        k = decode_latent_indices(r, e.n_frames, L, C, mode, gran)
        return r, kind, dequantize(k, self.header.step), crc

    def latents(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Decoded (dequantised) latents per chunk; needs no decoder (NaN where a chunk has none)."""
        start, stop = self._range(start, stop)
        L, C = self.header.latent_shape
        for i in self._chunks_for(start, stop):
            e = self.chunk_index[i]
            _, _, lat, _ = self._parse(i)
            if lat is None:
                lat = np.full((e.n_frames, L, C), np.nan, np.float32)
            a, b = max(start, e.first_frame), min(stop, e.first_frame + e.n_frames)
            yield a, lat[a - e.first_frame : b - e.first_frame]

    def frames(
        self,
        decode: Decode | None = None,
        start: int = 0,
        stop: int | None = None,
        *,
        topology: Topology | None = None,
        on_mismatch: str = "raise",
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Decoded positions, one block per chunk, for frames ``start:stop``.

        Only the chunks overlapping the range are read. The decoder always sees whole chunks
        (exactly the batches the encoder decoded), so its output is reproducible.

        Args:
            decode: the model's decoder (must match the stream's model); not needed for a
                stream made without a model.
            topology: the mesh, for streams without a topology section (the model's).
            on_mismatch: in error-bounded streams, what to do when the decoder's
                reconstruction differs from the encoder's (other machine or runtime):
                ``"raise"`` (default) a :class:`StreamError`; ``"warn"`` decode anyway, the
                bound then holds up to the reconstruction difference (error <= E + |delta|).
        """
        start, stop = self._range(start, stop)
        h = self.header
        trav = None
        if h.bounded and h.version >= 2:
            topo = self.topology() or topology
            if topo is not None:
                if topo.hash_bytes() != h.topology_hash:
                    raise TopologyMismatchError("stream was made for a different mesh topology", self.path)
                trav = spatial.traversal_for(topo)
        for i in self._chunks_for(start, stop):
            e = self.chunk_index[i]
            r, kind, lat, crc = self._parse(i)
            if lat is not None:
                if decode is None:
                    raise InputError("this stream needs its model to decode: give -m MODEL.vcmm", self.path)
                rec = _check_recon(decode(lat), e.n_frames, h.n_vertices)
                if h.bounded and recon_crc(rec) != crc:
                    msg = (
                        "decoder reconstruction differs from the encoder's: the max-error "
                        f"bound cannot be guaranteed on this machine (chunk {i})"
                    )
                    if on_mismatch == "raise":
                        raise StreamError(msg, self.path)
                    import warnings

                    warnings.warn(msg, stacklevel=2)
            else:
                rec = np.zeros((e.n_frames, h.n_vertices, 3), np.float32)
            if h.bounded:
                if h.version >= 2 and ((kind >> _RES_SHIFT) & 7) == 0:
                    raise StreamError(f"chunk {i} lacks its error-bounded layer (corrupt)", self.path)
                if ((kind >> _RES_SHIFT) & 7) in (res.RES_SPATIAL + 1, res.RES_LOOP + 1) and trav is None:
                    raise InputError("this stream's chunks need the mesh: give the model (-m) "
                                     "that made it", self.path)
                expect = ((kind >> _RES_SHIFT) & 7) - 1 if h.version >= 2 else None
                out = res.decode_residual(r, rec, h.max_error, trav, expect)
            else:
                out = rec
            if r.remaining():
                raise StreamError(f"chunk {i} has trailing bytes (corrupt)", self.path)
            a, b = max(start, e.first_frame), min(stop, e.first_frame + e.n_frames)
            yield a, out[a - e.first_frame : b - e.first_frame]

    def read(self, decode: Decode | None = None, start: int = 0, stop: int | None = None, **kw) -> np.ndarray:
        """All frames ``start:stop`` as one ``[n, V, 3]`` float32 array."""
        parts = [b for _, b in self.frames(decode, start, stop, **kw)]
        if not parts:
            return np.zeros((0, self.header.n_vertices, 3), np.float32)
        return np.concatenate(parts)

    def chunk_codings(self) -> list[str]:
        """What each chunk used, e.g. ``"latents(delta)+spatial"`` or ``"spatial"``."""
        out = []
        for e in self.chunk_index:
            if self.header.version == 1:
                b = self._read(e.offset + CHUNK_HEAD_SIZE, 1)
                name = f"latents({PRED_NAMES.get(b[0], '?')})" if b else "?"
                out.append(name + ("+residual" if self.header.bounded else ""))
                continue
            b = self._read(e.offset + CHUNK_HEAD_SIZE, 2)
            if not b:
                out.append("?")
                continue
            kind = b[0]
            name = chunk_kind_name(kind)
            if kind & KIND_LATENTS and len(b) > 1:
                name = name.replace("latents", f"latents({PRED_NAMES.get(b[1], '?')})", 1)
            out.append(name)
        return out

    def info(self) -> dict:
        """Summary for ``vcm info``: header fields, sizes, rate and per-chunk coding."""
        h = self.header
        codings: dict[str, int] = {}
        for name in self.chunk_codings():
            codings[name] = codings.get(name, 0) + 1
        nv = max(h.n_frames * h.n_vertices, 1)
        step = None
        if h.step.size:
            step = float(h.step[0]) if np.all(h.step == h.step[0]) else h.step.tolist()
        return {
            "path": self.path,
            "format": f"vcm stream v{h.version}",
            "flags": [n for bit, n in FLAG_NAMES if h.flags & bit],
            "topology_hash": h.topology_hash.hex(),
            "model_hash": h.model_hash.hex() if self.has_model else None,
            "frames": h.n_frames,
            "vertices": h.n_vertices,
            "latent_shape": list(h.latent_shape),
            "chunk_frames": h.chunk_frames,
            "chunks": h.n_chunks,
            "bytes": self.size,
            "bpvf": 8.0 * self.size / nv,
            "frame_rate": h.frame_rate,
            "step": step,
            "temporal_requested": h.temporal,
            "chunk_coding": codings,
            "max_error": h.max_error,
            "embedded_model_bytes": len(self.embedded_model) if self.embedded_model else 0,
            "topology_bytes": len(self.topology_section) if self.topology_section else 0,
        }


def open_stream(path: str | os.PathLike[str] | bytes) -> StreamReader:
    """Open and validate a ``.vcm`` stream (path or bytes); raises :class:`StreamError`."""
    return StreamReader(path)


__all__ = ["CodecParams", "CompressReport", "StreamReader", "compress", "open_stream", "TEMPORAL_CODES"]
