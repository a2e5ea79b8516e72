"""docs/format.md is exact: a reader written from the spec alone (tests/spec_reader.py, no
``vcm.codec`` imports) decodes vcm's model-free streams bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from spec_reader import read_stream

from vcm.codec import CodecParams, compress, open_stream
from vcm.formats import CellKind, Topology


def _mesh(kind: str) -> Topology:
    nx, ny = 7, 6
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    quads = np.stack([a, b, c, d], -1).reshape(-1, 4)
    if kind == "triangle":
        return Topology(nx * ny, CellKind.TRIANGLE, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))
    if kind == "polygon":
        flat = np.concatenate([quads[:12].reshape(-1), quads[12:, [0, 1, 2]].reshape(-1)])
        sizes = np.r_[np.full(12, 4), np.full(len(quads) - 12, 3)]
        return Topology(nx * ny, CellKind.POLYGON, flat, sizes)
    if kind == "tetra":
        return Topology(nx * ny, CellKind.TETRA, quads)
    return Topology(nx * ny + 1, CellKind.QUAD, np.r_[quads[:8], quads[-8:]])  # parts + a loose vertex


MODES_SEEN: set[int] = set()


# Both spatial codings (versions 3-4: grid-first mode 4, closed-loop mode 5) meet the spec reader, on fast
# noisy and on slow smooth motion.
@pytest.mark.parametrize("coding", ["grid-first", "closed-loop"])
@pytest.mark.parametrize("speed,noise", [(0.15, 2e-3), (0.003, 0.0)])
@pytest.mark.parametrize("kind", ["triangle", "polygon", "tetra", "parts"])
def test_spec_reader_decodes_vcm_streams_bit_for_bit(kind, speed, noise, coding, tmp_path):
    t = _mesh(kind)
    rng = np.random.default_rng(5)
    u = np.linspace(0, 1, t.n_vertices)
    frames = [np.stack([u, np.sin(4 * u + speed * k), np.cos(2 * u) * k * speed / 3], -1) for k in range(30)]
    x = np.stack(frames)
    x = (x + rng.normal(0, noise, x.shape)).astype(np.float32)
    p = tmp_path / "s.vcm"
    compress(x, None, p, CodecParams(max_error=1e-3, chunk_frames=12, spatial_coding=coding), topology=t)
    data = p.read_bytes()
    ours = open_stream(p).read()
    theirs, kind_code, flat, sizes = read_stream(data)
    assert theirs.tobytes() == ours.tobytes()
    MODES_SEEN.update(read_stream.modes)
    assert kind_code == t.kind.code and np.array_equal(flat, t.cells.reshape(-1))
    if t.sizes is not None:
        assert np.array_equal(sizes, t.sizes)


def test_both_spatial_codings_were_checked():
    # Runs after the cases above (file order): both residual codings met the spec reader.
    assert MODES_SEEN == {4, 5}


# Version 5 (§3.3.5): lag chunks from the encoder (a looped motion), held chunks cut by hand,
# bounded (both codings) and lossless, on every mesh kind: the spec reader builds each base
# from its own decoded frames and must match vcm bit for bit.
@pytest.mark.parametrize("setting", [(1e-3, "grid-first"), (1e-3, "closed-loop"), (0.0, "auto")])
@pytest.mark.parametrize("kind", ["triangle", "polygon", "tetra", "parts"])
def test_spec_reader_decodes_reference_chunks(kind, setting, tmp_path):
    from test_codec_references import handmade

    from vcm.codec.chunk import REF_HELD, Reference

    max_error, coding = setting
    t = _mesh(kind)
    u = np.linspace(0, 1, t.n_vertices)
    loop = np.stack([np.stack([u, np.sin(4 * u + 0.2 * k), np.cos(2 * u) * k / 30], -1) for k in range(10)])
    x = np.concatenate([loop] * 3).astype(np.float32)
    p = tmp_path / "s.vcm"
    compress(x, None, p, CodecParams(max_error=max_error, spatial_coding=coding), topology=t)
    data = p.read_bytes()
    # 6 where a lossless key chunk's values sit on a decimal grid (lossless v2, §3.3.6)
    assert open_stream(data).header.version in ((5,) if max_error else (5, 6))
    theirs, *_ = read_stream(data)
    assert theirs.tobytes() == open_stream(data).read().tobytes()
    assert read_stream.references == [("lag", 10), ("lag", 10)]
    if max_error == 0:
        assert theirs.tobytes() == x.tobytes()
    held = Reference(REF_HELD)
    data = handmade(x + np.float32(0.01) * np.arange(30, dtype=np.float32)[:, None, None], t,
                    [(0, 7, None), (7, 15, held), (15, 22, None), (22, 30, held)], max_error, chunk_frames=15)
    theirs, *_ = read_stream(data)
    assert theirs.tobytes() == open_stream(data).read().tobytes()
    assert read_stream.references == [("held", 0), ("held", 0)]
