"""Frames in: re-cutting any ``(start, block)`` source or ``[T, V, 3]`` array into chunks.

Each chunk is validated (shape, finite values) on its own as it passes, so an array that is
a memory map is read chunk by chunk and never copied whole.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

from vcm.errors import InputError, TopologyMismatchError

FrameBlocks = Iterable[tuple[int, np.ndarray]] | np.ndarray


def check_block(block: np.ndarray, start: int, n_vertices: int) -> np.ndarray:
    """``block`` as float32 ``[n, V, 3]``; raises for another shape or NaN/Inf coordinates."""
    block = np.asarray(block)
    if block.ndim != 3 or block.shape[1:] != (n_vertices, 3):
        raise TopologyMismatchError(
            f"frames {start}..: shape {block.shape[1:]} does not match {n_vertices} vertices"
        )
    # min and max propagate NaN and show an infinity: two fast passes without a bool temporary;
    # the per-frame search only runs on a bad block, to name its frame.
    if block.size and not (np.isfinite(block.min()) and np.isfinite(block.max())):
        bad = ~np.isfinite(block).all(axis=(1, 2))
        raise InputError(f"frame {start + int(np.argmax(bad))} has NaN/Inf coordinates")
    return block.astype(np.float32, copy=False)


def column_bounds(block: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (min, max) of ``block`` [n, V, 3]: one strided reduction per axis, which numpy
    runs some 20x faster than ``min(axis=(0, 1))`` over a trailing axis of 3."""
    flat = block.reshape(-1, block.shape[-1])
    lo = np.array([flat[:, c].min() for c in range(flat.shape[1])], block.dtype)
    hi = np.array([flat[:, c].max() for c in range(flat.shape[1])], block.dtype)
    return lo, hi


def group_sizes(n_frames: int, chunk_frames: int, even_tail: bool = True) -> list[int]:
    """Frames per group for a sequence of ``n_frames``: ``chunk_frames`` each and a shorter last
    one, except (``even_tail``) that an even number of groups, four or more, shares the last
    two's frames evenly between them.

    The groups are coded (and decoded) in parallel; with an even count on two cores each core
    takes every other group, so a short last group left one core idle for most of a group
    (dance's 64, 64, 64, 9: 128 frames on one core, 73 on the other; 64, 64, 37, 36 is 101 and
    100). The number of groups, hence of key frames, stays the same; it does not depend on the
    thread count (bytes never do). The first two groups keep ``chunk_frames`` frames, so a
    decision taken on the first group holds before the last two are cut."""
    if n_frames <= 0 or chunk_frames <= 0:
        return []
    n = -(-n_frames // chunk_frames)
    last = n_frames - (n - 1) * chunk_frames
    if even_tail and n >= 4 and n % 2 == 0 and last < chunk_frames:
        both = chunk_frames + last
        return [chunk_frames] * (n - 2) + [(both + 1) // 2, both // 2]
    return [chunk_frames] * (n - 1) + [last]


def iter_blocks(frames: FrameBlocks, chunk_frames: int, n_vertices: int,
                sizes: Iterable[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Re-cut any (start, block) sequence or [T,V,3] array into validated chunks: of ``sizes``
    frames each (e.g. :func:`group_sizes`, each at most ``chunk_frames``; taken one by one as
    each block is cut), then (frames beyond them, or ``sizes`` None) of ``chunk_frames``, the
    last one shorter."""
    want = iter(sizes or ())

    def size() -> int:
        return next(want, chunk_frames)

    if isinstance(frames, np.ndarray):
        if frames.ndim != 3 or frames.shape[1:] != (n_vertices, 3):
            raise TopologyMismatchError(
                f"frames 0..: shape {frames.shape[1:]} does not match {n_vertices} vertices"
            )
        s = 0
        while s < len(frames):
            k = size()
            yield s, check_block(frames[s : s + k], s, n_vertices)
            s += k
        return
    pending: list[np.ndarray] = []
    n_pending, emitted, expect = 0, 0, 0
    k = size()
    for start, block in frames:
        if start != expect:
            raise InputError(f"frame blocks are not contiguous (got start {start}, expected {expect})")
        block = check_block(block, start, n_vertices)
        expect += len(block)
        pending.append(block)
        n_pending += len(block)
        while n_pending >= k:
            buf = np.concatenate(pending) if len(pending) > 1 else pending[0]
            yield emitted, buf[:k]
            emitted += k
            rest = buf[k:]
            pending, n_pending = ([rest] if len(rest) else []), len(rest)
            k = size()
    if n_pending:
        yield emitted, np.concatenate(pending)


def sample_blocks(blocks: Iterator[tuple[int, np.ndarray]], frames: FrameBlocks,
                  n_sample: int) -> tuple[list[np.ndarray], list[tuple[int, np.ndarray]], Iterator]:
    """Blocks used for the step search, what was buffered to get them, the rest."""
    if isinstance(frames, np.ndarray):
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


def chain(first: list, rest: Iterator) -> Iterator:
    """``first``'s items, then ``rest``'s."""
    yield from first
    yield from rest
