"""encoder.CODING_OUTCOME_LAG: a model-free bounded sequence's group i codes its one chunk with the
spatial coding group i - 2 kept instead of trying both, except groups 0, 1, every
CODING_RETRY_EVERY-th pair and those after a near tie, which try both; the bytes do not depend
on the thread count."""

from __future__ import annotations

import io

import numpy as np
import pytest

from tests.helpers import grid_faces, wave_sequence
from vcm.codec import CodecParams, compress, encoder, open_stream
from vcm.formats.topology import CellKind, Topology

NX, NY = 12, 10


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return wave_sequence(n_frames=44, nx=NX, ny=NY)


@pytest.fixture(scope="module")
def topology() -> Topology:
    return Topology(NX * NY, CellKind.TRIANGLE, grid_faces(NX, NY))


def _spy(monkeypatch) -> list[tuple[int, str]]:
    calls: list[tuple[int, str]] = []
    real = encoder.code_chunk

    def spy(block, *args, spatial_coding="auto", trial=None, **kw):
        ch = real(block, *args, spatial_coding=spatial_coding, trial=trial, **kw)
        calls.append((spatial_coding, ch.name, None if trial is None else trial.get("sizes")))
        return ch

    monkeypatch.setattr(encoder, "code_chunk", spy)
    return calls


def _stream(frames, topology, **params) -> bytes:
    buf = io.BytesIO()
    compress(frames, None, buf, CodecParams(max_error=2e-3, references="off", **params), topology=topology)
    return buf.getvalue()


@pytest.mark.parametrize("chunk", [2, 4])  # chunks coded twice (<= 6 frames) and the 4-frame case
def test_groups_follow_the_coding_kept_two_groups_before(frames, topology, monkeypatch, chunk):
    calls = _spy(monkeypatch)
    _stream(frames, topology, chunk_frames=chunk, threads=1)
    n = -(-len(frames) // chunk)
    assert len(calls) == n
    kept = {"kernel-loop": "closed-loop", "kernel-grid": "grid-first"}
    followed = ties = 0
    for i, (asked, name, _) in enumerate(calls):
        if i % encoder.CODING_RETRY_EVERY < encoder.CODING_OUTCOME_LAG:
            assert asked == "auto", i
            continue
        before, before_name, sizes = calls[i - encoder.CODING_OUTCOME_LAG]
        tie = (before == "auto" and sizes is not None and sizes[0] is not None
               and abs(sizes[0] - sizes[1]) < encoder.CODING_TIE_MARGIN * min(sizes))
        if tie:  # a near tie passes nothing on: this group tries both again
            assert asked == "auto", i
            ties += 1
            continue
        followed += 1
        assert asked == kept[before_name], i
        assert name == "kernel-grid" or asked == "closed-loop"  # a closed loop may fall back (the bound)
    assert followed > 0


def test_carried_codings_give_the_same_bytes_on_any_thread_count(frames, topology):
    streams = {t: _stream(frames, topology, chunk_frames=3, threads=t) for t in (1, 2, 3)}
    assert streams[1] == streams[2] == streams[3]
    out = open_stream(streams[1]).read()
    assert np.abs(out - frames).max() <= 2e-3


def test_no_carry_where_the_coding_is_forced_or_lossless(frames, topology, monkeypatch):
    calls = _spy(monkeypatch)
    _stream(frames, topology, chunk_frames=4, threads=1, spatial_coding="grid-first")
    assert {c[0] for c in calls} == {"grid-first"}
    calls.clear()
    buf = io.BytesIO()
    compress(frames, None, buf, CodecParams(max_error=0.0, chunk_frames=4, threads=1), topology=topology)
    assert {c[0] for c in calls} == {"auto"}


def test_a_failed_group_does_not_leave_later_groups_waiting(frames, topology, monkeypatch):
    real = encoder.code_chunk
    seen = []

    def fail_third(block, *args, **kw):
        seen.append(len(block))
        if len(seen) == 3:
            raise RuntimeError("boom")
        return real(block, *args, **kw)

    monkeypatch.setattr(encoder, "code_chunk", fail_third)
    with pytest.raises(RuntimeError, match="boom"):
        _stream(frames, topology, chunk_frames=2, threads=2)
