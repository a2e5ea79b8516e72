"""Every core (issue 16.4): chunks coded and decoded in threads give the same bytes and frames
for any thread count, under a one-core affinity too; the ordered pool keeps order and errors."""

from __future__ import annotations

import hashlib
import io
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.helpers import grid_faces, wave_sequence
from vcm.codec import CallableModel, CodecParams, compress, open_stream
from vcm.codec.parallel import ordered_map
from vcm.codec.params import auto_chunk_frames, chunks_in_flight, resolve_threads, usable_cores
from vcm.codec.pca import PCAModel
from vcm.errors import InputError
from vcm.formats.topology import CellKind, Topology

NX, NY = 24, 16


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return wave_sequence(n_frames=70, nx=NX, ny=NY)


@pytest.fixture(scope="module")
def topology() -> Topology:
    return Topology(NX * NY, CellKind.TRIANGLE, grid_faces(NX, NY))


def _stream(frames, topology, model=None, **params) -> bytes:
    buf = io.BytesIO()
    compress(frames, model, buf, CodecParams(chunk_frames=12, **params), topology=topology)
    return buf.getvalue()


def _pca(frames, topology) -> CallableModel:
    pca = PCAModel.fit(frames[::3], 6)
    return CallableModel(pca.encode, pca.decode, pca.latent_shape, pca.model_hash, topology.hash_bytes(),
                         n_vertices=pca.n_vertices)


@pytest.mark.parametrize("with_model", [False, True])
def test_bytes_and_frames_do_not_depend_on_threads(frames, topology, with_model):
    model = _pca(frames, topology) if with_model else None
    streams = {t: _stream(frames, topology, model, max_error=2e-3, threads=t) for t in (1, 2, 3)}
    assert streams[1] == streams[2] == streams[3]
    reader = open_stream(streams[1])
    assert reader.header.n_chunks == 6  # 70 frames in chunks of 12: the pool has work to share
    decode = None if model is None else model.decode
    decoded = {t: reader.read(decode, threads=t) for t in (1, 2, 3)}
    assert np.array_equal(decoded[1], decoded[2]) and np.array_equal(decoded[1], decoded[3])
    assert np.abs(decoded[1] - frames).max() <= 2e-3
    # a range decoded in threads is the same slice of the whole
    part = reader.read(decode, 13, 50, threads=2)
    assert np.array_equal(part, decoded[1][13:50])


def test_frame_blocks_from_an_iterator_give_the_same_bytes_as_the_array(frames, topology):
    want = _stream(frames, topology, max_error=2e-3, threads=1)
    blocks = ((s, frames[s:s + 7]) for s in range(0, len(frames), 7))  # blocks cut across chunks
    buf = io.BytesIO()
    compress(blocks, None, buf, CodecParams(max_error=2e-3, chunk_frames=12, threads=2), topology=topology)
    assert buf.getvalue() == want


_ONE_CORE = """
import hashlib, io, os, sys
sys.path.insert(0, {root!r})
from tests.helpers import grid_faces, wave_sequence
from vcm.codec import CodecParams, compress, open_stream
from vcm.codec.params import usable_cores
from vcm.formats.topology import CellKind, Topology
x = wave_sequence(n_frames=70, nx={nx}, ny={ny})
buf = io.BytesIO()
topo = Topology({nx} * {ny}, CellKind.TRIANGLE, grid_faces({nx}, {ny}))
compress(x, None, buf, CodecParams(max_error=2e-3, chunk_frames=12), topology=topo)
out = open_stream(buf.getvalue()).read()
print(usable_cores(), hashlib.sha256(buf.getvalue()).hexdigest(), hashlib.sha256(out.tobytes()).hexdigest())
"""


@pytest.mark.skipif(shutil.which("taskset") is None, reason="needs taskset (util-linux)")
def test_one_core_affinity_gives_the_same_bytes_and_frames(frames, topology):
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    code = _ONE_CORE.format(root=root, nx=NX, ny=NY)
    proc = subprocess.run(["taskset", "-c", "0", sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=True)
    cores, stream_hash, frames_hash = proc.stdout.split()
    assert cores == "1"  # default threads follow the affinity, not the machine's core count
    want = _stream(frames, topology, max_error=2e-3, threads=2)
    assert stream_hash == hashlib.sha256(want).hexdigest()
    assert frames_hash == hashlib.sha256(open_stream(want).read(threads=2).tobytes()).hexdigest()


def test_ordered_map_keeps_order_and_bounds_what_is_in_flight():
    lock = threading.Lock()
    live, most = [0], [0]
    consumed = []

    def source():
        for i in range(40):
            consumed.append(i)
            yield i

    def work(i: int) -> int:
        with lock:
            live[0] += 1
            most[0] = max(most[0], live[0])
        time.sleep(0.002 * (i % 3))  # finish out of order
        with lock:
            live[0] -= 1
        return i * i

    got = []
    for v in ordered_map(work, source(), threads=3, in_flight=4):
        got.append(v)
        assert len(consumed) <= len(got) + 4  # never more than in_flight items read ahead
    assert got == [i * i for i in range(40)]
    assert most[0] <= 3


def test_ordered_map_raises_the_first_failure_in_order_and_yields_nothing_after():
    def work(i: int) -> int:
        if i in (5, 7):
            raise ValueError(f"item {i}")
        return i

    got = []
    with pytest.raises(ValueError, match="item 5"):
        for v in ordered_map(work, range(20), threads=2):
            got.append(v)
    assert got == [0, 1, 2, 3, 4]


def test_an_input_error_in_a_worker_reaches_the_caller(frames, topology):
    bad = frames.copy()
    bad[40, 3, 1] = np.nan
    with pytest.raises(InputError, match="frame 40"):
        _stream(bad, topology, max_error=2e-3, threads=2)


def test_threads_setting_is_checked():
    assert resolve_threads(None) == usable_cores() >= 1
    assert resolve_threads(3) == 3
    for bad in (0, -1, 2.5, True):
        with pytest.raises(InputError, match="threads"):
            resolve_threads(bad)
    with pytest.raises(InputError, match="threads"):
        CodecParams(max_error=1.0, threads=0).validate(False)


def test_lossless_settings_pass_validation_only_without_a_model():
    CodecParams(max_error=0.0).validate(has_model=False)
    assert CodecParams(max_error=0.0).lossless and not CodecParams(max_error=1e-3).lossless
    with pytest.raises(InputError, match="lossless"):
        CodecParams(max_error=0.0).validate(has_model=True)
    with pytest.raises(InputError, match="positive"):
        CodecParams(max_error=-1.0).validate(has_model=False)


def test_chunk_length_policy():
    from vcm.codec.stream import MAX_CHUNK_VALUES

    assert auto_chunk_frames(10_000, budget=True) == 64  # small meshes: the default length
    big = 677_106
    cap = MAX_CHUNK_VALUES // (3 * big)
    got = auto_chunk_frames(big, budget=True)
    assert got == 4  # 32 MiB of float32 per chunk: 4 frames at 677k (the floor), 20 at 135k
    assert auto_chunk_frames(135_000, budget=True) == 20
    assert auto_chunk_frames(big) == min(64, cap)  # an explicit length is held to the cap only
    assert got * 3 * big <= MAX_CHUNK_VALUES  # never past the decoding cap
    with pytest.raises(InputError, match="decoding cap"):
        auto_chunk_frames(MAX_CHUNK_VALUES)  # one frame already too large
    # chunks in flight: one per thread plus one, fewer for huge chunks, never none
    assert chunks_in_flight(2, 64, 10_000) == 3
    assert chunks_in_flight(4, 4, big) == 4
    assert chunks_in_flight(8, 16, big) == 1
    assert chunks_in_flight(8, 64, 1 << 22) == 1


def test_api_cli_and_codec_write_the_same_bytes_for_any_threads(frames, topology, tmp_path):
    import vcm
    from tests.helpers import run

    e = 2e-3
    npz = tmp_path / "wave.npz"
    np.savez(npz, positions=frames, faces=grid_faces(NX, NY))
    want = {t: _stream(frames, topology, max_error=e, threads=t) for t in (1, 2)}
    assert want[1] == want[2]
    codec_bytes = io.BytesIO()
    compress(frames, None, codec_bytes, CodecParams(max_error=e, threads=2), topology=topology)
    vcm.compress(frames, tmp_path / "api.vcm", cells=grid_faces(NX, NY), max_error=e, threads=1)
    code, _, err = run("compress", npz, "-o", tmp_path / "cli.vcm", "--max-error", repr(e),
                       "--model-kind", "none", "--threads", "2")
    assert code == 0, err
    assert (tmp_path / "api.vcm").read_bytes() == codec_bytes.getvalue() == (tmp_path / "cli.vcm").read_bytes()


def test_lossless_without_a_model_is_bit_exact_at_any_threads(frames, topology):
    x = frames[:30]
    streams = {}
    for t in (1, 2):
        buf = io.BytesIO()
        params = CodecParams(max_error=0.0, chunk_frames=8, threads=t)
        report = compress(x, None, buf, params, topology=topology)
        streams[t] = buf.getvalue()
        assert report.mode == "lossless" and report.max_error == 0.0
    assert streams[1] == streams[2]
    reader = open_stream(streams[1])
    assert reader.header.lossless
    for t in (1, 2):
        assert reader.read(threads=t).tobytes() == x.tobytes()



def test_explicit_threads_bound_the_kernels_cores() -> None:
    """``threads=N`` also holds the compiled kernel's axis threads to N cores while coding
    (``--threads 1`` is one core), and the kernel's setting is restored afterwards."""
    from vcm.codec import kernels
    from vcm.codec.parallel import kernel_cores

    before = kernels.axis_threads()
    with kernel_cores(1):
        assert kernels.axis_threads() == 1
    assert kernels.axis_threads() == before
    with kernel_cores(None):
        assert kernels.axis_threads() == before


def test_compress_and_decode_with_one_thread_ask_the_kernel_for_one_core(monkeypatch) -> None:
    """compress(threads=1) and frames(threads=1) set the kernel's cores to 1 while they code."""
    from helpers import grid_faces, wave_sequence

    from vcm.codec import kernels

    seen: list[int | None] = []
    real = kernels.set_axis_threads
    monkeypatch.setattr(kernels, "set_axis_threads", lambda n: (seen.append(n), real(n))[1])
    x = wave_sequence(n_frames=8)
    topo = Topology(x.shape[1], CellKind.TRIANGLE, grid_faces())
    buf = io.BytesIO()
    compress(x, None, buf, CodecParams(max_error=1e-3, threads=1), topology=topo)
    assert seen[0] == 1 and len(seen) == 2
    list(open_stream(buf.getvalue()).frames(threads=1))
    assert seen[2] == 1 and len(seen) == 4


def test_group_sizes_even_out_the_last_two_of_an_even_count():
    from vcm.codec.blocks import group_sizes

    assert group_sizes(201, 64) == [64, 64, 37, 36]  # dance: 128 / 73 frames per core -> 101 / 100
    assert group_sizes(204, 64) == [64, 64, 38, 38]
    assert group_sizes(175, 64) == [64, 64, 47]  # an odd count: the short last group is best
    assert group_sizes(256, 64) == [64] * 4  # no short group
    assert group_sizes(100, 64) == [64, 36]  # two groups: the first is the trial's, kept whole
    assert group_sizes(201, 64, even_tail=False) == [64, 64, 64, 9]
    assert group_sizes(0, 64) == [] and group_sizes(5, 64) == [5]
    for n in range(1, 400):
        sizes = group_sizes(n, 16)
        assert sum(sizes) == n and max(sizes) <= 16 and len(sizes) == -(-n // 16)


def test_the_automatic_cut_evens_out_the_tail_for_arrays_and_known_iterators(topology):
    """Model-free, automatic chunk length (here 64 frames, small mesh): 200 frames are cut
    64, 64, 36, 36 whether given as an array or as blocks with their count, at any thread count;
    blocks of unknown count keep 64, 64, 64, 8; an explicit chunk length is kept."""
    x = wave_sequence(n_frames=200, nx=NX, ny=NY)

    def cut(frames, total=None, **params):
        buf = io.BytesIO()
        compress(frames, None, buf, CodecParams(max_error=2e-3, **params), topology=topology,
                 total_frames=total)
        s = open_stream(buf.getvalue())
        return [e.n_frames for e in s.chunk_index], buf.getvalue()

    def blocks():
        return ((s, x[s:s + 10]) for s in range(0, 200, 10))

    sizes, one = cut(x, threads=1)
    assert sizes == [64, 64, 36, 36]
    assert cut(x, threads=2)[1] == one and cut(blocks(), 200, threads=2)[1] == one
    assert cut(blocks(), threads=2)[0] == [64, 64, 64, 8]
    assert cut(x, chunk_frames=64, threads=1)[0] == [64, 64, 64, 8]
    assert np.abs(open_stream(one).read() - x).max() <= 2e-3
