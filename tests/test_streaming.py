"""Memory that does not grow with the cache (issue 16.5): blocks bounded in bytes, frames read
once and chunk by chunk by compress, chunks decoded only as far ahead as the pool allows."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from helpers import grid_faces, wave_sequence

import vcm.codec.chunk as chunk_module
import vcm.codec.encoder as encoder_module
import vcm.codec.reader as reader_module
import vcm.formats.sequence as sequence_module
from vcm.codec import CodecParams, compress, open_stream
from vcm.errors import InputError
from vcm.formats.sequence import ArraySource, MeshSequence
from vcm.formats.topology import CellKind, Topology

NX, NY = 24, 16


class CountingSource(ArraySource):
    """An array source that records every (start, stop) read."""

    def __init__(self, positions: np.ndarray) -> None:
        super().__init__(positions)
        self.reads: list[tuple[int, int]] = []

    def read(self, start: int, stop: int) -> np.ndarray:
        self.reads.append((start, stop))
        return super().read(start, stop)


@pytest.fixture()
def sequence() -> MeshSequence:
    x = wave_sequence(n_frames=50, nx=NX, ny=NY)
    return MeshSequence(Topology(NX * NY, CellKind.TRIANGLE, grid_faces(NX, NY)), CountingSource(x))


def test_blocks_stay_within_the_byte_budget(sequence, monkeypatch):
    frame_bytes = 12 * sequence.n_vertices
    monkeypatch.setattr(sequence_module, "BLOCK_BUDGET_BYTES", 5 * frame_bytes + 1)
    sizes = [len(b) for _, b in sequence.chunks(64)]
    assert sizes == [5] * 10
    monkeypatch.setattr(sequence_module, "BLOCK_BUDGET_BYTES", 1)  # one frame at least
    assert [len(b) for _, b in sequence.chunks(3, 0, 4)] == [1, 1, 1, 1]
    monkeypatch.undo()
    assert [len(b) for _, b in sequence.chunks(16)] == [16, 16, 16, 2]  # small meshes: as asked


def test_compress_reads_each_frame_once_in_bounded_blocks(sequence):
    buf = io.BytesIO()
    compress(sequence.chunks(8), None, buf, CodecParams(max_error=2e-3, chunk_frames=12, threads=2),
             topology=sequence.topology)
    reads = sequence.source.reads
    assert reads == [(s, min(s + 8, 50)) for s in range(0, 50, 8)]  # one pass, no bbox or NaN pre-pass
    out = open_stream(buf.getvalue()).read()
    assert np.abs(out - sequence.source.positions).max() <= 2e-3


def test_an_array_is_validated_chunk_by_chunk(sequence, monkeypatch):
    """A NaN in the last chunk is found while coding it, not by a pass over the whole array
    first: the chunks before it were already coded."""
    x = sequence.source.positions.copy()
    x[49, 0, 0] = np.nan
    coded = []
    real = chunk_module.code_chunk

    def spy(block, *a, **kw):
        coded.append(len(block))
        return real(block, *a, **kw)

    monkeypatch.setattr(encoder_module, "code_chunk", spy)
    with pytest.raises(InputError, match="frame 49"):
        compress(x, None, io.BytesIO(), CodecParams(max_error=2e-3, chunk_frames=12, threads=1),
                 topology=sequence.topology)
    # The four whole groups before it (the first group's warp trial codes shorter windows too).
    assert [n for n in coded if n == 12] == [12, 12, 12, 12]


@pytest.mark.parametrize("threads", [1, 2])
def test_decoding_runs_only_as_far_ahead_as_the_pool(sequence, monkeypatch, threads):
    buf = io.BytesIO()
    compress(sequence.read(), None, buf, CodecParams(max_error=2e-3, chunk_frames=5),
             topology=sequence.topology)
    reader = open_stream(buf.getvalue())
    assert reader.header.n_chunks == 10
    decoded = []
    real = chunk_module.decode_chunk

    def spy(payload, layout, index, *a, **kw):
        decoded.append(index)
        return real(payload, layout, index, *a, **kw)

    monkeypatch.setattr(reader_module, "decode_chunk", spy)
    frames = reader.frames(threads=threads)
    start, block = next(frames)
    assert start == 0 and len(block) == 5
    time.sleep(0.2)  # give workers the chance to run past their bound if they could
    assert len(decoded) <= (1 if threads == 1 else threads + 1)
    assert sum(len(b) for _, b in frames) == 45
    assert sorted(decoded) == list(range(10))


def _rss_file_kib() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("RssFile:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def test_a_pass_over_a_mapped_cache_leaves_no_pages_resident(tmp_path) -> None:
    """Reading a memory-mapped NPZ copies each block and lets its mapped pages go: a pass over
    the whole cache (the bounding box) does not leave the cache in the RSS (it left all of it:
    372 MiB at 677k vertices), and the frames read are the file's."""
    from vcm.formats import read_sequence, write_sequence

    x = wave_sequence(n_frames=160, nx=80, ny=60)  # 4,800 vertices x 160 frames: 9 MiB
    write_sequence(MeshSequence.from_arrays(x, Topology(x.shape[1], CellKind.TRIANGLE,
                                                        grid_faces(80, 60))), tmp_path / "c.npz")
    seq = read_sequence(tmp_path / "c.npz")
    assert isinstance(seq.source.positions, np.memmap)
    block = seq.read(3, 9)
    assert np.array_equal(block, x[3:9]) and not np.shares_memory(block, seq.source.positions)
    before = _rss_file_kib()
    if before is None:
        pytest.skip("no /proc/self/status RssFile here")
    seq.bbox()
    assert np.array_equal(seq.read(0, 160), x)
    assert _rss_file_kib() - before < 2048  # KiB: the 9 MiB cache is not resident
