"""One chunk's payload, both ways: the kind byte, the per-chunk choice of coding, decoding.

A chunk (docs/format.md section 3) is a kind byte (bit 0: latents present; bits 1-3:
residual coding + 1), then the latent block (prediction mode, granularity, CRC32 of the
decoder's reconstruction, indices) and/or the error-bounded residual of
:mod:`vcm.codec.residual`. The encoder keeps the smallest of: latents (+ residual), or the
residual alone. Everything here is per chunk and shares no state, so chunks can be coded and
decoded in threads.
"""

from __future__ import annotations

import struct
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vcm.codec import residual as res
from vcm.codec import spatial, warp
from vcm.codec.entropy import ByteReader
from vcm.codec.latent_blocks import decode_latent_indices, encode_latent_indices
from vcm.codec.quantize import PRED_NAMES, dequantize, quantize
from vcm.errors import InputError, StreamError, TopologyMismatchError

Encode = Callable[[np.ndarray], np.ndarray]
Decode = Callable[[np.ndarray], np.ndarray]

#: Chunk kind byte (version 2): bit 0 latents present, bits 1-3 residual coding + 1.
KIND_LATENTS = 1
RES_SHIFT = 1
#: Version 5: the chunk's base reconstruction is made of frames decoded earlier in its key
#: group (docs/format.md 3.3.5); a reference field follows the kind byte.
KIND_REFERENCE = 1 << 4
#: First stream version whose chunks may carry a reference.
REFERENCE_VERSION = 5
#: Reference kinds: every frame's base is the frame before the chunk (held), or frame t - L.
REF_HELD = 1
REF_LAG = 2
#: A model chunk's residual also tries the per-block temporal modes (beside the kernel) only
#: up to this many float32 values (about 87k vertices x 4 frames, 5.5k x 64): there they cost
#: well under a second.
LEGACY_RESIDUAL_MAX_VALUES = 1 << 20


@dataclass(frozen=True)
class Reference:
    """Where a reference chunk's base reconstruction comes from (docs/format.md 3.3.5)."""

    kind: int
    lag: int = 0

    def pack(self) -> bytes:
        """The reference field's bytes (after the kind byte)."""
        if self.kind == REF_HELD:
            return bytes([REF_HELD])
        return struct.pack("<BH", REF_LAG, self.lag)

    def base_frames(self, first: int, n: int) -> np.ndarray:
        """Absolute indices of the decoded frames that make the base of frames ``first..+n``."""
        if self.kind == REF_HELD:
            return np.full(n, first - 1, np.int64)
        return np.arange(first - self.lag, first - self.lag + n, dtype=np.int64)

    def reach(self, first: int, n: int) -> int:
        """The earliest frame the reference reads."""
        return first - 1 if self.kind == REF_HELD else first - self.lag

    @property
    def name(self) -> str:
        return "held" if self.kind == REF_HELD else f"lag{self.lag}"


def read_reference(r: ByteReader, index: int, n_frames: int, path: str | None) -> Reference:
    """The reference field after a kind byte with :data:`KIND_REFERENCE`; checks its own rules
    (a known kind, a lag of at least the chunk's frame count: it reads only earlier frames)."""
    (rk,) = r.unpack("B")
    if rk == REF_HELD:
        return Reference(REF_HELD)
    if rk != REF_LAG:
        raise StreamError(f"chunk {index} has an unknown reference kind {rk} (corrupt)", path)
    (lag,) = r.unpack("H")
    if lag < n_frames:
        raise StreamError(f"chunk {index} references frames at or after its own start "
                          f"(lag {lag} < {n_frames} frames; corrupt)", path)
    return Reference(REF_LAG, lag)


def residual_code(kind: int) -> int:
    """The residual coding a kind byte announces (``-1``: none)."""
    return ((kind >> RES_SHIFT) & 7) - 1


def needs_traversal(mode: int) -> bool:
    """Whether residual ``mode`` is decoded along the mesh traversal (needs the topology)."""
    check = getattr(res, "needs_traversal", None)
    if check is not None:
        return bool(check(mode))
    return mode in (res.RES_SPATIAL, res.RES_LOOP)  # the residual layer without the helper


def chunk_kind_name(kind: int) -> str:
    """Readable name of a chunk kind byte, e.g. ``"latents+spatial"``, ``"spatial"``."""
    parts = ["latents"] if kind & KIND_LATENTS else []
    if kind & KIND_REFERENCE:
        parts.append("warp" if kind & warp.KIND_WARP else "ref")
    rc = (kind >> RES_SHIFT) & 7
    if rc:
        parts.append(res.RES_NAMES.get(rc - 1, "?"))
    return "+".join(parts) or "empty"


def check_latents(lat: np.ndarray, n: int, latent_shape: tuple[int, int]) -> np.ndarray:
    """The encoder's latents as float32 ``[n, L, C]``; raises for a wrong shape or NaN/Inf."""
    lat = np.asarray(lat)
    if lat.shape != (n, *latent_shape):
        raise TopologyMismatchError(
            f"encoder returned latents of shape {lat.shape}, expected {(n, *latent_shape)}"
        )
    if not np.all(np.isfinite(lat)):
        raise InputError("encoder returned NaN/Inf latents")
    return lat.astype(np.float32, copy=False)


def check_recon(rec: np.ndarray, n: int, n_vertices: int) -> np.ndarray:
    """The decoder's output as contiguous float32 ``[n, V, 3]``; raises for a wrong shape."""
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


@dataclass
class Chunk:
    """One coded chunk: its payload and what the decoder will reconstruct from it."""

    payload: bytes
    latents: np.ndarray | None
    positions: np.ndarray
    name: str
    latent_bytes: int
    residual_bytes: int


def code_chunk(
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
    trial: dict | None = None,
) -> Chunk:
    """The smallest coding of one chunk: latents (+ residual), or the residual alone.

    ``search``: a quick size for step searches (latents + grid-first residual only; the
    residual alone does not depend on the step). ``trial``: gets what the residual alone's
    choice between grid-first and closed loop compared (``res.encode_residual``'s ``trial``).
    """
    n = len(block)
    options: list[Chunk] = []
    if lat is not None:
        k = quantize(lat, step)
        mode, gran, lblob = encode_latent_indices(k, modes)
        lat_hat = dequantize(k, step)
        rec = check_recon(decode(lat_hat), n, block.shape[1])
        head = struct.pack("<BBI", mode, gran, recon_crc(rec))
        lname = "latents" if mode == 0 else f"latents({PRED_NAMES[mode]})"
        if max_error is None:
            kind = KIND_LATENTS
            return Chunk(bytes([kind]) + head + lblob, lat_hat, rec, lname, len(lblob), 0)
        # With a traversal, chunks of more than LEGACY_RESIDUAL_MAX_VALUES values code the
        # residual with the compiled kernel alone: the per-block temporal modes (numpy, entropy
        # coded block by block) were most of a model chunk's time at 1.2M vertices and smaller
        # on no such chunk of the shared sets; on small physics caches that a basis reconstructs
        # almost exactly they still win by 1-3 % (docs/archive.md, "At scale"). ``modes`` are
        # the latents' temporal modes; without a mesh they are the residual's only codings.
        rmodes = () if traversal is not None and block.size > LEGACY_RESIDUAL_MAX_VALUES else modes
        rmode, rblob, out = res.encode_residual(block, rec, max_error, rmodes, res_families, traversal,
                                                spatial_coding="grid-first" if search else spatial_coding)
        kind = KIND_LATENTS | ((rmode + 1) << RES_SHIFT)
        options.append(Chunk(bytes([kind]) + head + lblob + rblob, lat_hat, out,
                             f"{lname}+{res.RES_NAMES[rmode]}", len(lblob), len(rblob)))
    if max_error is not None and (traversal is not None or lat is None) and not (search and options):
        # A zero-stride zero: residual.py recognises it and skips the zero array's passes.
        zero = np.broadcast_to(np.float32(0), block.shape)
        if options and traversal is not None and n > 1 and alone_loses(block[:1], options[0], max_error,
                                                                       traversal, spatial_coding):
            return options[0]
        rmode, rblob, out = res.encode_residual(block, zero, max_error, () if traversal else (0, 1),
                                                res_families, traversal, spatial_coding=spatial_coding,
                                                trial=trial)
        kind = (rmode + 1) << RES_SHIFT
        options.append(Chunk(bytes([kind]) + rblob, None, out, res.RES_NAMES[rmode], 0, len(rblob)))
    return min(options, key=lambda c: len(c.payload))


def alone_loses(head: np.ndarray, best: Chunk, max_error: float, traversal: spatial.Traversal,
                spatial_coding: str = "auto") -> bool:
    """Whether the residual alone of a chunk starting with frames ``head`` cannot be smaller
    than ``best`` (its latents + residual option): the residual alone of the head frames is
    already at least as large.

    The kernel codes a chunk's frames in order from an intra frame, so the residual alone of
    a whole chunk costs at least that of its first frame (measured: by 84 bytes or more on 4-
    to 64-frame chunks of four shared sets, the first frame 0.6-78 % of the chunk's bytes). A
    model chunk at 1.2M vertices spent as long on the residual alone as on its own coding, a
    first frame costs a sixth of that (docs/archive.md, "At scale")."""
    zero = np.broadcast_to(np.float32(0), head.shape)
    _, blob, _ = res.encode_residual(head, zero, max_error, (), None, traversal, spatial_coding=spatial_coding)
    return len(best.payload) <= 1 + len(blob)


def code_reference_chunk(block: np.ndarray, base: np.ndarray, ref: Reference, max_error: float,
                         traversal: spatial.Traversal | None, spatial_coding: str = "auto") -> Chunk:
    """A version-5 reference chunk: ``block``'s residual over ``base`` (the decoded frames
    ``ref`` names, ``[n, V, 3]`` float32), coded by the residual layer as over a model's
    reconstruction; lossless when ``max_error`` is 0."""
    base = np.ascontiguousarray(base, np.float32)
    rmode, rblob, out = res.encode_residual(block, base, max_error, () if traversal is not None else (0, 1),
                                            None, traversal, spatial_coding=spatial_coding,
                                            stream_version=REFERENCE_VERSION)
    kind = KIND_REFERENCE | ((rmode + 1) << RES_SHIFT)
    return Chunk(bytes([kind]) + ref.pack() + rblob, None, out, f"{ref.name}+{res.RES_NAMES[rmode]}",
                 0, len(rblob))


def code_warp_chunk(block: np.ndarray, prev: np.ndarray, max_error: float, traversal: spatial.Traversal,
                    spatial_coding: str = "auto", params: warp.WarpParams | None = None) -> Chunk:
    """A version-7 warp chunk (docs/format.md 3.3.7): ``block`` [n, V, 3] coded frame by frame
    over the decoded frame before it (``prev`` [V, 3], then the chunk's own frames) moved by
    blended per-segment affine maps."""
    body, mode, out = warp.encode_warp(block, np.ascontiguousarray(prev, np.float32), max_error, traversal,
                                       warp.adjacency(traversal), params or warp.WarpParams(),
                                       spatial_coding=spatial_coding)
    kind = KIND_REFERENCE | warp.KIND_WARP | ((mode + 1) << RES_SHIFT)
    ref = Reference(REF_HELD)
    return Chunk(bytes([kind]) + ref.pack() + body, None, out, f"warp+{res.RES_NAMES[mode]}", 0, len(body))


@dataclass
class ChunkLayout:
    """What the reader knows about the stream when it decodes a chunk's payload."""

    version: int
    n_vertices: int
    latent_shape: tuple[int, int]
    step: np.ndarray
    bounded: bool
    max_error: float | None
    path: str | None

    @property
    def has_model(self) -> bool:
        return self.latent_shape != (0, 0)


def parse_chunk(payload: bytes, layout: ChunkLayout, index: int,
                n_frames: int) -> tuple[ByteReader, int, np.ndarray | None, int, Reference | None]:
    """Chunk ``index``: (reader at its residual, kind byte, latents or None, recon CRC, reference
    or None)."""
    L, C = layout.latent_shape
    r = ByteReader(payload, what=f"{layout.path or 'stream'}: chunk {index}")
    ref = None
    if layout.version == 1:
        kind = KIND_LATENTS
    else:
        kind = r.u8()
        high = kind >> (RES_SHIFT + 3)
        # Bit 4 (a reference) from version 5 on, never with latents: the base is earlier frames;
        # bit 5 with it (a warp chunk) from version 7 on.
        shift = RES_SHIFT + 3
        ref_ok = (high == KIND_REFERENCE >> shift and layout.version >= REFERENCE_VERSION) or (
            high == (KIND_REFERENCE | warp.KIND_WARP) >> shift and layout.version >= warp.WARP_VERSION)
        if (high and not ref_ok) or (kind & KIND_LATENTS and (not layout.has_model or high)):
            raise StreamError(f"chunk {index} has an unknown coding (corrupt)", layout.path)
        if not layout.bounded and not kind & KIND_LATENTS:
            raise StreamError(f"chunk {index} has no data (corrupt)", layout.path)
        if kind & KIND_REFERENCE:
            ref = read_reference(r, index, n_frames, layout.path)
            if kind & warp.KIND_WARP and ref.kind != REF_HELD:
                raise StreamError(f"chunk {index}: a warp chunk's reference must be the frame before it "
                                  "(corrupt)", layout.path)
    if not kind & KIND_LATENTS:
        return r, kind, None, 0, ref
    mode, gran, crc = r.unpack("BBI")
    k = decode_latent_indices(r, n_frames, L, C, mode, gran)
    return r, kind, dequantize(k, layout.step), crc, ref


def decode_chunk(
    payload: bytes,
    layout: ChunkLayout,
    index: int,
    n_frames: int,
    decode: Decode | None,
    traversal: spatial.Traversal | None,
    on_mismatch: str = "raise",
    *,
    first: int = 0,
    history: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Decoded positions ``[n_frames, V, 3]`` of one chunk's payload (see ``StreamReader.frames``).

    ``first``: the chunk's first frame; ``history``: for a reference chunk (version 5), returns
    the decoded frames of given absolute indices of its key group (it refuses others).
    """
    r, kind, lat, crc, ref = parse_chunk(payload, layout, index, n_frames)
    if kind & warp.KIND_WARP:
        return _decode_warp_chunk(r, kind, layout, index, n_frames, traversal, first, history)
    if ref is not None:
        if history is None:
            raise StreamError(f"chunk {index} references earlier frames: decode it with its key "
                              "group", layout.path)
        rec = np.ascontiguousarray(history(ref.base_frames(first, n_frames)), np.float32)
        if rec.shape != (n_frames, layout.n_vertices, 3):
            raise StreamError(f"chunk {index}: its reference frames are not all decoded (corrupt)",
                              layout.path)
    elif lat is not None:
        if decode is None:
            raise InputError("this stream needs its model to decode: give -m MODEL.vcmm", layout.path)
        rec = check_recon(decode(lat), n_frames, layout.n_vertices)
        if layout.bounded and recon_crc(rec) != crc:
            msg = (
                "decoder reconstruction differs from the encoder's: the max-error "
                f"bound cannot be guaranteed on this machine (chunk {index})"
            )
            if on_mismatch == "raise":
                raise StreamError(msg, layout.path)
            warnings.warn(msg, stacklevel=3)
    else:
        shape = (n_frames, layout.n_vertices, 3)
        # Zero-stride zeros where the residual layer reads them (res.is_zero_reconstruction).
        rec = np.broadcast_to(np.float32(0), shape) if layout.bounded else np.zeros(shape, np.float32)
    if layout.bounded:
        code = residual_code(kind)
        if layout.version >= 2 and code < 0:
            raise StreamError(f"chunk {index} lacks its error-bounded layer (corrupt)", layout.path)
        if layout.version <= 2 and code in res.KERNEL_MODES:
            # decode_residual cannot see the version: residual modes 4-6 exist from version 3 on.
            raise StreamError(f"chunk {index}: residual mode {code} in a version {layout.version} "
                              "stream (corrupt)", layout.path)
        if code >= 0 and needs_traversal(code) and traversal is None:
            raise InputError("this stream's chunks need the mesh: give the model (-m) "
                             "that made it", layout.path)
        expect = code if layout.version >= 2 else None
        out = res.decode_residual(r, rec, layout.max_error, traversal, expect, stream_version=layout.version)
    else:
        out = rec
    if r.remaining():
        raise StreamError(f"chunk {index} has trailing bytes (corrupt)", layout.path)
    return out


def _decode_warp_chunk(r: ByteReader, kind: int, layout: ChunkLayout, index: int, n_frames: int,
                       traversal: spatial.Traversal | None, first: int,
                       history: Callable[[np.ndarray], np.ndarray] | None) -> np.ndarray:
    """A warp chunk's frames (docs/format.md 3.3.7), after its reference field."""
    if residual_code(kind) not in (res.RES_KGRID, res.RES_KLOOP) or not layout.bounded or not layout.max_error:
        raise StreamError(f"chunk {index} has an unknown coding (corrupt)", layout.path)
    if history is None:
        raise StreamError(f"chunk {index} references earlier frames: decode it with its key group", layout.path)
    if traversal is None:
        raise InputError("this stream's chunks need the mesh: give the model (-m) that made it", layout.path)
    prev = np.ascontiguousarray(history(np.array([first - 1], np.int64)), np.float32)
    if prev.shape != (1, layout.n_vertices, 3):
        raise StreamError(f"chunk {index}: its reference frame is not decoded (corrupt)", layout.path)
    out = warp.decode_warp(r, prev[0], n_frames, layout.max_error, traversal, warp.adjacency(traversal),
                           layout.version, residual_code(kind))
    if r.remaining():
        raise StreamError(f"chunk {index} has trailing bytes (corrupt)", layout.path)
    return out
