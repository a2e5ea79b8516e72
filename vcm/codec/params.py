"""How a sequence is coded: :class:`CodecParams`, their validation, frames per chunk, threads.

Nothing here touches frames or bytes; :mod:`vcm.codec.encoder` reads these settings.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from vcm.codec.stream import MAX_CHUNK_VALUES
from vcm.errors import InputError
from vcm.formats.sequence import DEFAULT_CHUNK as DEFAULT_CHUNK_FRAMES

#: Latent prediction modes each ``temporal`` setting tries (0 intra, 1 delta, 2 order-2).
TEMPORAL_MODES: dict[str, tuple[int, ...]] = {"off": (0,), "on": (1,), "order2": (2,), "auto": (0, 1, 2)}

#: Float32 positions per chunk the automatic chunk length aims at (32 MiB). The coder's working
#: set is about 14x a chunk's float32 input (measured at 677k vertices, 2026-12-16), so a
#: chunk of this size peaks near 450 MiB while it is coded.
CHUNK_BUDGET_VALUES = 1 << 23
#: Fewest frames the automatic length gives a chunk where the decoding cap allows: every chunk
#: starts with an intra frame. At 677k vertices chunks of 4, 8 and 16 frames cost 2.60, 2.55
#: and 2.58 bpvf (their payloads; docs/codec.md), so memory, not rate, sets the length there.
MIN_AUTO_CHUNK_FRAMES = 4
#: What ``CodecParams.references`` may be.
REFERENCE_PLANS = ("auto", "off", "lag", "held", "keys", "warp")
#: Frames per chunk of a held plan (a key segment, then segments over its last frame).
HELD_SEGMENT_FRAMES = 16
#: Float32 positions of all chunks in flight together (coded in threads, or decoded ahead):
#: 128 MiB, four chunks of the budget's size.
IN_FLIGHT_BUDGET_VALUES = 1 << 25


@dataclass
class CodecParams:
    """How :func:`~vcm.codec.compress` codes a sequence (every field optional).

    Attributes:
        max_error: E > 0: every decoded coordinate within E of the input (the error-bounded
            layer). Required without a model; ``0.0`` without a model is lossless
            (bit-exact float32). None: latents only, lossy without a bound.
        step: latent quantisation step (data units of the latents).
        mean_error: target mean per-vertex Euclidean error; the step is bisected on the
            decoded error of a sample of the frames (``sample_frames``).
        rate: target bits per vertex per frame (latents only).
        temporal: latent prediction: ``"off"``, ``"on"`` (delta from the previous decoded
            frame), ``"order2"`` or ``"auto"`` (per chunk, whichever codes smallest).
        chunk_frames: frames per independently decodable chunk; None: :func:`auto_chunk_frames`.
        sample_frames: frames used for step searches.
        frame_rate: stored for players; not used by the codec.
        spatial: try the spatio-temporal predictor for the error-bounded layer (needs the
            topology); per chunk the smallest coding is kept.
        spatial_coding: ``"auto"`` (per chunk, grid-first or closed-loop by estimated size),
            ``"grid-first"`` or ``"closed-loop"`` (for measurements and tests).
        threads: chunks coded at once (None: every core this process may use). The stream's
            bytes do not depend on it.
        references: how error-bounded and lossless streams cut each group of ``chunk_frames``
            frames (docs/codec.md "References and segments"): ``"auto"`` one chunk, or
            independent chunks of ``segment_frames`` where a trial on the first frames finds
            them smaller (coarse bounds), and lag chunks over the group's earlier decoded
            frames where a period is found (stream version 5, docs/format.md 3.3.5), keeping
            the smaller; ``"off"``: one chunk per group, version 4; ``"lag"``, ``"held"``
            (segments over the frame before them), ``"keys"`` (independent segments),
            ``"warp"`` (a one-frame key chunk, then a warp chunk: stream version 7,
            docs/format.md 3.3.7, which ``"auto"`` with ``warp=True`` also tries where a gate on the
            first group finds large motion, at bounds under 0.5 % of the diagonal): that plan against one
            chunk (measurements); under both, groups skip it for a while after a group where it
            lost (docs/bench/rate.md "Warp's cost").
        segment_frames: frames per segment (None: :data:`HELD_SEGMENT_FRAMES`).
        warp: with ``references="auto"``, also try warp chunks where the gate finds large
            motion (off by default: where they are kept, streams are 5-34 % smaller at
            Draco-11's bound but encoding costs 10-15x the CPU, docs/bench/rate.md "Warp's
            cost"; ``vcm compress --warp``). ``references="warp"`` tries them regardless.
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
    threads: int | None = None
    references: str = "auto"
    segment_frames: int | None = None
    warp: bool = False

    @property
    def lossless(self) -> bool:
        """Whether these settings ask for bit-exact float32 (``max_error == 0``)."""
        return self.max_error == 0.0

    def validate(self, has_model: bool) -> None:
        """Raise :class:`InputError` for contradictory or out-of-range settings."""
        if sum(x is not None for x in (self.step, self.mean_error, self.rate)) > 1:
            raise InputError("give at most one of step, mean_error, rate")
        if self.rate is not None and self.max_error is not None:
            raise InputError("a rate target and a max_error bound cannot both be guaranteed")
        for name in ("step", "mean_error", "rate", "max_error"):
            v = getattr(self, name)
            if v is None or (name == "max_error" and v == 0.0 and not has_model):
                continue
            if not (math.isfinite(v) and v > 0):
                if name == "max_error" and v == 0.0:
                    raise InputError("lossless coding (max_error 0) is for streams without a model")
                raise InputError(f"{name} must be a positive number, got {v}")
        if self.temporal not in TEMPORAL_MODES:
            raise InputError(f"temporal must be one of {sorted(TEMPORAL_MODES)}, got {self.temporal!r}")
        if self.spatial_coding not in ("auto", "grid-first", "closed-loop"):
            raise InputError("spatial_coding must be auto, grid-first or closed-loop, "
                             f"got {self.spatial_coding!r}")
        if self.references not in REFERENCE_PLANS:
            raise InputError(f"references must be one of {', '.join(REFERENCE_PLANS)}, got {self.references!r}")
        if self.segment_frames is not None and not (isinstance(self.segment_frames, int)
                                                    and 1 <= self.segment_frames <= 65535):
            raise InputError("segment_frames must be a whole number in 1..65535")
        if self.chunk_frames is not None and not 1 <= self.chunk_frames <= 65535:
            raise InputError("chunk_frames must be in 1..65535")
        if self.threads is not None and not (isinstance(self.threads, int) and 1 <= self.threads <= 1024):
            raise InputError(f"threads must be a whole number in 1..1024, got {self.threads!r}")
        if not has_model:
            if self.max_error is None:
                raise InputError("a stream without a model needs an error bound (max_error)")
            if any(x is not None for x in (self.step, self.mean_error, self.rate)):
                raise InputError("step, mean_error and rate set the latents: they need a model")


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, e.g. under ``taskset``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity API on this platform
        return max(1, os.cpu_count() or 1)


def resolve_threads(threads: int | None) -> int:
    """Worker threads for ``threads`` (None: :func:`usable_cores`); raises for nonsense."""
    if threads is None:
        return usable_cores()
    if not isinstance(threads, int) or isinstance(threads, bool) or not 1 <= threads <= 1024:
        raise InputError(f"threads must be a whole number in 1..1024, got {threads!r}")
    return threads


def auto_chunk_frames(n_vertices: int, latent_values: int = 0, wanted: int = DEFAULT_CHUNK_FRAMES,
                      *, budget: bool = False) -> int:
    """``wanted`` frames per chunk, fewer where a chunk would pass the decoding cap.

    ``budget``: also keep a chunk near :data:`CHUNK_BUDGET_VALUES` float32 positions, but
    not under :data:`MIN_AUTO_CHUNK_FRAMES` frames while the cap allows them (the automatic
    length; an explicit ``chunk_frames`` is only held to the cap).
    """
    per_frame = max(3 * int(n_vertices), int(latent_values), 1)
    fit = MAX_CHUNK_VALUES // per_frame
    if fit < 1:
        raise InputError(
            f"meshes of {n_vertices} vertices exceed the stream's decoding cap "
            f"({MAX_CHUNK_VALUES // 3} vertices)"
        )
    frames = min(wanted, fit)
    if budget:
        frames = min(frames, max(CHUNK_BUDGET_VALUES // per_frame, MIN_AUTO_CHUNK_FRAMES))
    return int(max(1, frames))


def chunks_in_flight(threads: int, chunk_frames: int, n_vertices: int) -> int:
    """How many chunks may be coded or decoded at once: one per thread plus one queued,
    fewer when their positions would pass :data:`IN_FLIGHT_BUDGET_VALUES` (never under 1)."""
    per_chunk = max(1, chunk_frames * 3 * int(n_vertices))
    return int(max(1, min(threads + 1, IN_FLIGHT_BUDGET_VALUES // per_chunk)))
