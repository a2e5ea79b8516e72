"""Lossless v2 (stream version 6, docs/format.md §3.3.6): decimal or binary grids per axis, exceptions,
the same bits from both kernels and any thread count, the spec reader, and hostile blocks."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from spec_reader import read_stream
from test_security_streams import _grid, _rewrite_header

from vcm.codec import CodecParams, compress, lossless, open_stream, spatial
from vcm.codec import residual as res
from vcm.codec.entropy import ByteReader
from vcm.errors import InputError, StreamError

TOPO = _grid(12, 10)


def _motion(T: int = 20, seed: int = 0) -> np.ndarray:
    """Smooth float64 trajectories [T, V, 3], magnitudes up to about 1.5, both signs."""
    rng = np.random.default_rng(seed)
    V = TOPO.n_vertices
    u = np.linspace(-1, 1, V)
    t = np.arange(T)[:, None]
    x = np.stack([u + 0.01 * np.sin(0.3 * t + u), np.cos(2 * u + 0.1 * t), 0.5 * u * np.cos(0.2 * t)], -1)
    return x + rng.normal(0, 1e-3, (1, V, 3))


def _obj(x: np.ndarray, fmt: str) -> np.ndarray:
    """float32 values as an exporter writes and a reader parses them (``"%.6f"``, ``"%g"``)."""
    return np.array([float(fmt % v) for v in x.reshape(-1)], np.float32).reshape(x.shape)


def _code(x: np.ndarray, **kw) -> bytes:
    import io

    f = io.BytesIO()
    compress(x, None, f, CodecParams(max_error=0.0, **kw), topology=TOPO)
    return f.getvalue()


def _maps(data: bytes) -> list[tuple]:
    """The mapping records of every chunk of a stream (None for a chunk without them)."""
    r = open_stream(data)
    out = []
    for e in r.chunk_index:
        p = e.offset + 20
        assert data[p] >> 1 == res.RES_LOSSLESS + 1 and data[p + 1] == res.RES_LOSSLESS
        sigma = data[p + 5]
        out.append([struct.unpack_from("<BBb", data, p + 6 + 3 * i) for i in range(3)] if sigma & 2 else None)
    return out


def _noise(T: int = 20) -> np.ndarray:
    """Full-precision float32 values of one binade with no motion to predict: no grid, binary
    grid or float prediction pays."""
    return np.random.default_rng(1).uniform(1, 2, size=(T, TOPO.n_vertices, 3)).astype(np.float32)


def _sigma(data: bytes) -> list[int]:
    r = open_stream(data)
    return [data[e.offset + 25] for e in r.chunk_index]


def test_full_precision_noise_keeps_version_4():
    x = _noise()
    data = _code(x)
    r = open_stream(data)
    assert r.header.version == 4 and _maps(data) == [None] and _sigma(data) == [1]
    assert r.read().tobytes() == x.tobytes()


def test_float_prediction_of_smooth_motion(monkeypatch):
    x = _motion(T=40).astype(np.float32)
    x[5, 7] = [np.finfo(np.float32).max, -np.finfo(np.float32).max, -0.0]  # predictions overflow
    x[6, 7] = [-np.finfo(np.float32).max, np.finfo(np.float32).max, 1e-42]
    kw = {"chunk_frames": 20, "references": "off"}
    data = _code(x, **kw)
    r = open_stream(data)
    assert r.header.version == lossless.VERSION and any(s & lossless.FLOAT_TEMPORAL for s in _sigma(data))
    assert r.read().tobytes() == x.tobytes()
    assert len(data) < 0.98 * len(_code_v4(x, **kw))
    assert read_stream(data)[0].tobytes() == x.tobytes()
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert _code(x, **kw) == data and open_stream(data).read().tobytes() == x.tobytes()
    monkeypatch.delenv("VCM_KERNELS")
    assert _code(x, threads=1, **kw) == _code(x, threads=2, **kw) == data


@pytest.mark.parametrize("fmt, kind", [("%.6f", lossless.MAP_FIXED), ("%g", lossless.MAP_DIGITS)])
def test_exporter_rounding_is_found_and_round_trips(fmt, kind):
    x = _obj(_motion(), fmt)
    data = _code(x)
    r = open_stream(data)
    assert r.header.version == lossless.VERSION
    maps = _maps(data)[0]
    assert maps is not None and {m[0] for m in maps} == {kind}
    assert all(m[1] == 6 for m in maps)  # 10^-6, or six significant digits
    assert r.read().tobytes() == x.tobytes()
    old = _code_v4(x)
    assert len(data) < 0.85 * len(old)
    theirs, *_ = read_stream(data)
    assert theirs.tobytes() == x.tobytes()


def _code_v4(x: np.ndarray, **kw) -> bytes:
    """The same stream without lossless v2 (what vcm wrote before version 6)."""
    saved = lossless.choose, lossless.choose_temporal
    lossless.choose = lossless.choose_temporal = lambda *a, **k: None
    try:
        return _code(x, **kw)
    finally:
        lossless.choose, lossless.choose_temporal = saved


def test_exceptions_signed_zeros_and_stray_values_are_kept_bit_for_bit(monkeypatch):
    x = _obj(_motion(), "%.6f")
    flat = x.reshape(-1)
    flat[3] = np.float32(-0.0)  # a sign bit the grid carries (u = -1)
    flat[10] = np.float32(0.0)
    flat[[7, 100, 2001]] = np.float32(0.1234567891)  # full precision: exceptions
    flat[50] = np.float32(1e-42)  # a subnormal: an exception
    data = _code(x)
    assert open_stream(data).header.version == lossless.VERSION and _maps(data)[0] is not None
    assert open_stream(data).read().tobytes() == x.tobytes()
    assert read_stream(data)[0].tobytes() == x.tobytes()
    monkeypatch.setenv("VCM_KERNELS", "python")  # the pure-Python kernel: the same bytes
    assert _code(x) == data and open_stream(data).read().tobytes() == x.tobytes()
    monkeypatch.delenv("VCM_KERNELS")
    assert _code(x, threads=1) == _code(x, threads=2) == data


def test_grids_are_exact_on_their_values():
    rng = np.random.default_rng(3)
    k = rng.integers(-(10**7), 10**7, 5000)
    for d in (0, 3, 6, 9):
        x = (k / 10.0**d).astype(np.float32)
        u = lossless.forward(x, lossless.MAP_FIXED, d, 0)
        assert np.array_equal(lossless.inverse(u, lossless.MAP_FIXED, d, 0).view(np.uint32), x.view(np.uint32))
    for s in (1, 4, 6):
        m = rng.integers(10 ** (s - 1), 10**s, 5000)
        e = rng.integers(-12, 3, 5000)
        x = (np.where(rng.random(5000) < 0.5, -1, 1) * m * 10.0 ** e.astype(np.float64)).astype(np.float32)
        p0 = int(e.min()) + s - 1
        u = lossless.forward(x, lossless.MAP_DIGITS, s, p0)
        back = lossless.inverse(u, lossless.MAP_DIGITS, s, p0)
        assert np.mean(back.view(np.uint32) == x.view(np.uint32)) > 0.999  # rare double roundings: exceptions
    z = np.array([-0.0, 0.0], np.float32)
    for m in ((lossless.MAP_FIXED, 6, 0), (lossless.MAP_DIGITS, 6, -3)):
        assert np.array_equal(lossless.inverse(lossless.forward(z, *m), *m).view(np.uint32), z.view(np.uint32))


def test_non_finite_input_is_refused():
    x = _obj(_motion(), "%.6f")
    for bad in (np.nan, np.inf, -np.inf):
        y = x.copy()
        y[2, 5, 1] = bad
        with pytest.raises(InputError, match="NaN"):
            _code(y)


def _block(x: np.ndarray) -> bytes:
    trav = spatial.traversal_for(TOPO)
    zero = np.broadcast_to(np.float32(0), x.shape)
    mode, blob, _ = res.encode_residual(x, zero, 0.0, traversal=trav)
    assert mode == res.RES_LOSSLESS and blob[4] & lossless.MAPPED
    return blob


def _decode(blob: bytes, shape, rec=None, version: int = 6) -> np.ndarray:
    trav = spatial.traversal_for(TOPO)
    rec = np.broadcast_to(np.float32(0), shape) if rec is None else rec
    return res.decode_residual(ByteReader(blob), rec, 0.0, trav, res.RES_LOSSLESS, stream_version=version)


def test_hostile_mapped_blocks_are_refused():
    x = _obj(_motion(T=6), "%.6f")
    x.reshape(-1)[[5, 9]] = np.float32(0.1234567891)
    blob = _block(x)
    assert _decode(blob, x.shape).tobytes() == x.tobytes()
    (size,) = struct.unpack_from("<I", blob, 14)
    exc = 18 + size  # u32 count, then positions, then bits
    assert struct.unpack_from("<I", blob, exc)[0] == 2

    def refused(b: bytes, match: str | None = "corrupt", **kw) -> None:
        with pytest.raises(StreamError, match=match) as e:
            _decode(b, x.shape, **kw)
        assert "\n" not in str(e.value)

    def patch(offset: int, fmt: str, *values) -> bytes:
        b = bytearray(blob)
        struct.pack_into("<" + fmt, b, offset, *values)
        return bytes(b)

    for rec in ((4, 0, 0), (1, 23, 0), (1, 255, 0), (1, 6, 1), (2, 0, 0), (2, 10, 0), (2, 6, -28), (2, 6, 23),
                (0, 1, 0), (3, 254, 0), (3, 10, 1)):
        refused(patch(5, "BBb", *rec), "mapping")  # unknown kinds, exponents past 10^22
    refused(patch(4, "B", 8 | 2 | 1), "lossless block")  # an unknown σ bit
    refused(blob, "v2", version=5)  # version 6's layout in a version-5 stream
    refused(blob, "v2", rec=np.full(x.shape, 1e-3, np.float32))  # over a base (latents, reference)
    assert _decode(blob, x.shape, rec=np.zeros(x.shape, np.float32)).tobytes() == x.tobytes()  # +0.0: same
    refused(patch(exc, "I", 10**9), "exception")  # more exceptions than values / bytes
    refused(patch(exc, "I", 3), None)  # the list runs past the block
    pos = struct.unpack_from("<II", blob, exc + 4)
    refused(patch(exc + 4, "II", pos[1], pos[0]), "positions")  # not ascending
    refused(patch(exc + 4, "II", pos[0], pos[0]), "positions")  # a duplicate
    refused(patch(exc + 8, "I", x.size), "positions")  # past the chunk
    refused(patch(exc + 12, "I", 0x7FC00000), "non-finite")  # a NaN put back
    refused(blob[:-1], None)  # truncated


def test_huge_integers_are_refused():
    # A forged block whose integers leave the grids' range (|u| >= 2^31): the kernel decodes them,
    # the mapping refuses them (no float64 overflow, no wrap-around).
    from vcm.codec import kernels

    trav = spatial.traversal_for(TOPO)
    n, V = 2, TOPO.n_vertices
    for value, maps in ((1 << 31, (1, 6, 0)), (-(1 << 31) - 1, (1, 6, 0)), (10**9 * 30, (2, 6, -5)),
                        (9 * 10**5 * 30, (2, 6, 0))):
        y = np.zeros((n, V, 3), np.int64)
        y[0, 3, 1] = value
        data = kernels.encode_grid(y, trav.tables, 0, 0, split=True)
        blob = (struct.pack("<BBBBB", res.RES_LOSSLESS, 1, 0, 0, 1 | lossless.MAPPED)
                + lossless.pack_maps([maps] * 3) + struct.pack("<I", len(data)) + data + struct.pack("<I", 0))
        with pytest.raises(StreamError, match="out of range"):
            _decode(blob, (n, V, 3))


def test_a_version_5_header_over_version_6_chunks_is_refused():
    x = _obj(_motion(), "%.6f")
    data = _code(x)
    assert open_stream(data).header.version == 6
    with pytest.raises(StreamError, match="v2"):
        open_stream(_rewrite_header(data, version=5)).read()


def test_info_names_the_grids():
    fixed = open_stream(_code(_obj(_motion(), "%.6f"))).info()
    assert fixed["format"] == "vcm stream v6"
    assert fixed["chunk_coding"] == {"lossless v2 (x 1e-6, y 1e-6, z 1e-6)": 1}
    digits = open_stream(_code(_obj(_motion(), "%g"))).info()
    assert digits["chunk_coding"] == {"lossless v2 (x 6 digits, y 6 digits, z 6 digits)": 1}
    binary = open_stream(_code(_motion().astype(np.float32))).info()
    (name,) = binary["chunk_coding"]
    assert name.startswith("lossless v2 (x 2^-2") and "z 2^-2" in name
    plain = open_stream(_code(_noise())).info()
    assert plain["format"] == "vcm stream v4" and plain["chunk_coding"] == {"lossless": 1}


def test_hostile_float_prediction_blocks_are_refused():
    # Frame 0 decodes to a NaN pattern (0x7FC00000 as u): its prediction of frame 1 would depend on
    # how the machine propagates NaN, so the block is refused; and a u beyond the range.
    from vcm.codec import kernels

    trav = spatial.traversal_for(TOPO)
    n, V = 3, TOPO.n_vertices
    for value in (0x7FC00000, 0x7F800000, 1 << 31):
        y = np.zeros((n, V, 3), np.int64)
        y[0, 3, 1] = value
        data = kernels.encode_grid(y, trav.tables, 0, 0, split=True)
        blob = (struct.pack("<BBBBB", res.RES_LOSSLESS, 2, 0, 0, 1 | lossless.FLOAT_TEMPORAL)
                + struct.pack("<I", len(data)) + data)
        with pytest.raises(StreamError, match="finite|range"):
            _decode(blob, (n, V, 3))


#: A version-6 stream written on 2026-12-25 (6x5 quad grid, 8 frames; x on the 10^-6 grid with an
#: exception and a -0.0, y and z full precision with float prediction), zlib + base64, and the
#: SHA-256 of its frames: later versions must decode it to the same bits.
PINNED_V6 = (
    "eNqFlmk0FIwax2fse2QZ69iyE1GyjzVm7DPMjKkkyZ4lyhZGyM6UrfK+ERKyL5VdlhLGZA8xk6FGQmPIbq73vO89955zP9znnN9z"
    "zv85z/LpOeefgjSz5eYQ5WABiACwAABgmduGPYpjreiG6by82NQvLQ2zV+ldINIi4eDaQp2quR7g/wTbCeD/0sYnAE9gBP5v76Zb"
    "ugHSyd5B5R/N8NegwAkOfw2InKTwP264nQSzu7aUZ4I7fNdG9goEUEYCsgnvBHcizays/32y+CRZYWXP8LAwMjCwAln+2Rh/Ui48"
    "uRzECADQ6XsP7xc0E3eSuBTEBzi1aFcdmhkA3I/mFv0qJH5+Kwf2OWNH/xR1UsMPZ2dyEJpSOJPZ0ZTZWJXb31jjRg+RVZNEclOt"
    "8RMgIHuCmz8wGU1oYxs0nWyue9RqiYf6SbmRIMl1OKJndlqhV/l5Qb6ky94biwm6wCojJ7blqEFruRHygiC/0Y0UpbrS7uG4LJE+"
    "WaKjzMPUGv0isdxi+0gwIpYnb1f7ilFkfREktkf65n6vIuWJuwcfaTxb1/F1sA4sd/SuXLl73rH0WzD6o7YdU7lrycT84ywiRutb"
    "gyGFa7Z4mcpgzKdJeDGKGmmxkdMUAfqHDR8c2YRPfm5NCQFfXO90c9eg0h0DxL3Q6QMBrJRpSP25W9eyu+bX3E9N8C4EKXaCOQHV"
    "/Ya42r2jT0qhKVIsg1VzD1BuiuXxaqYlFREe09FfqLI02yMXd/L2W8+pKOXgLk0NmFzgpvx5q8p8pqulQUPvQz9fN3ny8+XHAlen"
    "oVrSKmRZJwNj+nj6fVO4mHzWYwIbvOy+O54flhwTgZrg43z5Pdpwxpz9weUu+s7xxtjla3Q6/WBQY2sdC9B5Ib67pX7EjIeuCpO3"
    "PoOSG+/c4yDVCMUOyPPD+yzmtRk5wyXfinLuvH+68WFDsoigrZ/pjFHwEHdZb85+TttOVVB7F5/lrLoPuWpJmLWMs130YzWX0KMF"
    "6HirD6Fl4DXKs9WdBGco3keh2mYqMb4hjP7BbKiRSaEUGhMvnt+xFzV2xt7Te2J78/tKjgBqPvJjX23++9FgpEncRdEkbANsvPAx"
    "fxLXtBCv4lO+m1VT3eltPMYdrdBOeQcb9sK4xOQulnNQSuyO/i7OtUcCXlIU0NYjyBMfdCmRxuSO+Bpsdr60fZ2BL2x2B5RT5/kL"
    "S6wKfaOMQtGkU2PX1ixhgqeXLzhZtvREBSgpOmB8fXJSU7bEwnZM4HxmP8dngmmN9aJxiIVjIGBe/6bMS5VxhuY81ocGZlIYJiGh"
    "rsNntiHR1WTWY+bBYoMEHwvBiGOajA28COof8NNeBempSN+2fYATF8BR+La5N6bzv7sNFnr0Tz7tqj1eagnwaksU583bvLBhDFvG"
    "VV9P7nTnCmY5CO8/jyB1BBYIN1DI6kHgziy0oveLNLHvRXZNA6ryeqbmeiAMdYbXfrgmFZ/5UjPHuG0NKZmHX2HK/FONrMWFdLbm"
    "BvwmJU9y6+qelizkC7W7P7U7KcwFCEpQ2vEETRd371ngIyXuxpG1HljiWEc24qIXFev9vzjk0VT4r6IOc+XAuymZ7KBMa8HUyQoF"
    "eWZmq9yPoK8oQxmBeqEMEWnf1psbHREvDPRCe234O0yvHy8+ygLZwoc7Kh5TAAJHY/uOMbnhzvc2iU9v7POXOrZt6oVMsyEg0lYj"
    "4fc8FjwC95ck3qpU+/DuaSxzbbnNEYmdqVipUerSvm6VGFn3cuAWaNdeo4LCEjp6F9YpALfdKWjR902YoLYmHg2kszujw+oQNZVe"
    "gHshocrepsMOlIAbI+JQV/EfaVJDZ8stu219DpwkT/0JUX+tV5TZvJn7JH1qiwUbvKMOV9kaLNSXnq18sIsuW2+8s2p7NyTCFrnu"
    "Vk3zW3aQ7euGiL7hCiuEfR+riyofGAze6rHo5kYUF3QUMJvAWaMo1kl/0L3nojWH3n4l5bMpTYQjv8k1gJtLQktE6eT8TqjzH/uS"
    "lxKE+csfPsNcSx57qhMBiSBjsSd/drRd0WMiRifVWjH0kPjBX2h0AsivrneqxVO2ZLZxW+JpbXIlqsU1TPJr/IB8xwhXzqvQT2pE"
    "fPvH/Mj6knXtC+4GvIa6s7lfQHdoeAWa9rJQDJvuJT6EUgo1JGX5UiW995wuc3k2hhoojmuxZl2z0+x34A2DROJ4caT+Qn854NzG"
    "+LOkZ6X+GTL4FpIlxZEGXm5FgwQDtOVUuWHC9yePi+clM1Y4DwFE/Plhnu6haNbwL73WDKve5W5qV35fVVu6ieogTeyefOzaK0L+"
    "4ngDBQosOUjdgqWlp+gg/eUyFI7av7+RD+03+AjuJMYpzEAVAnZnioLB8y5J5KjbeYjbEnnza8w/VrXzaGWiXp+yglfUJmI939DL"
    "JH9YdzNOg8suLWiZ9VUScbDjr+svO9AapzccjSAXzgy/f543/AbZ439J2GIFhceHMHl9gnO4UvZD5pvcWhSveCwbP9PUkm+fw4rJ"
    "zOQh0B0PRKkbBMMCIyNTezQHe/XhktIj36qKamUr7ItnET2ySjDQ9XQJGQszMbmfKMXLhJg9OH3s1zZX/NbA29gMTOZQbtrLEt6q"
    "ofE5Xelz1+G/1u+F5KukFTaWei7E9nPkyMqnpVh7b0KozEoK9MjZxKxa0TYrX9aYJslW3jnsPZj6u1ixudXWrDOLt5wnNPvDzHef"
    "Q7K2gQg/v+Mk5dtRR7XvHgblOegcDWJ6xGYJxiqLBJMa+tYC27nSg7Cww0D9Mpo2j1dcdleV8/SqS3iDm0Onw8zK6VAB4A+VX4wr"
    "Fnd63WFF9kPqXWzzi9p3m1BvZkWcQQhe2xhYr5e4wNpyMzVH5/KaO/bTnmhP+oe1HdYDm42zQ/6Y5/jw9K7f/N9u8XgvbQ4tUXpX"
    "1pnH1DFFh6x2foev8nfKFwgu9VxONxyShgJF13jsC2nHepwkCQE/DVw6+0i7i6+QK5acRh3ncvlhgeIvGLDf6XHlMVLOee+7F1jZ"
    "eLsbGo6J8JOyUP09WVFianP2wpXgKc1iC+O+GQmsD65A82bO8EUDKKcfIg5z9jOTqsliomBNhkjRu976h/NBGYz4nA3bdrvI9gUT"
    "dWvUEuTVgsorbk200YUxy8MJEerrETcfZ50W9d0voddNCSxOqiFcjfafndV+AcrM7o4DPEra2tpd6aeieUtPJfxtgDpO+DF1aIiE"
    "mqP/0m3/WJTXbP8xTh8UWESD2f/WTZzGOKSFnfm/AIMyfb4="
)
PINNED_V6_FRAMES = "6c41134b28d30359ea7fcef56eca94efed85db8407e8e76fcd146cb001dab930"


def test_the_pinned_version_6_stream_still_decodes():
    import base64
    import hashlib
    import zlib

    data = zlib.decompress(base64.b64decode(PINNED_V6))
    r = open_stream(data)
    assert r.header.version == 6
    assert r.info()["chunk_coding"] == {"lossless v2 (x 1e-6, y bits, z bits, float prediction)": 1}
    assert hashlib.sha256(r.read().tobytes()).hexdigest() == PINNED_V6_FRAMES
    assert hashlib.sha256(read_stream(data)[0].tobytes()).hexdigest() == PINNED_V6_FRAMES


def test_binary_grid_keeps_every_value():
    # Full-precision values over many binades: k = trunc(x / 2^Q) on the largest binade's spacing
    # plus each value's remainder bits; zeros of both signs, tiny values (k = 0) and subnormals.
    x = _motion(T=12).astype(np.float32)
    flat = x.reshape(-1)
    flat[[1, 2, 3, 4, 5]] = np.array([-0.0, 0.0, 1e-42, -3e-39, 1e-30], np.float32)
    flat[6] = np.float32(1.5)  # the largest binade: Q = -23 on this axis
    kw = {"references": "off"}
    data = _code(x, **kw)
    assert any(m[0] == lossless.MAP_BINARY for maps in _maps(data) if maps for m in maps)
    assert open_stream(data).read().tobytes() == x.tobytes()
    assert read_stream(data)[0].tobytes() == x.tobytes()
    assert len(data) < 0.97 * len(_code_v4(x, **kw))


def test_bits_pack_and_unpack():
    rng = np.random.default_rng(4)
    nb = rng.integers(0, 33, 5000)
    r = rng.integers(0, 1 << 32, 5000) & ((1 << nb) - 1)
    data = lossless.pack_bits(nb, r)
    assert len(data) == (int(nb.sum()) + 7) // 8
    assert np.array_equal(lossless.unpack_bits(data, nb), r)


def test_hostile_binary_blocks_are_refused():
    from vcm.codec import kernels

    trav = spatial.traversal_for(TOPO)
    n, V = 2, TOPO.n_vertices

    def block(k: int, q: int, rem: bytes | None = None) -> bytes:
        y = np.zeros((n, V, 3), np.int64)
        y[0, 3, 1] = k
        data = kernels.encode_grid(y, trav.tables, 0, 0, split=True)
        maps = [(0, 0, 0), (lossless.MAP_BINARY, q + lossless.Q_BIAS, 0), (0, 0, 0)]
        nb = lossless._remainder_widths(np.cumsum(y[..., 1], axis=0), q)  # τ = 1: k = the running sum
        if rem is None:
            rem = bytes((int(nb.sum()) + 7) // 8)
        head = struct.pack("<BBBBB", res.RES_LOSSLESS, 1, 0, 0, 1 | lossless.MAPPED) + lossless.pack_maps(maps)
        return head + struct.pack("<I", len(data)) + data + struct.pack("<II", 0, len(rem)) + rem

    assert _decode(block(5, -23), (n, V, 3))[0, 3, 1] == np.float32(5 * 2.0**-23)
    # the largest k and Q: float32's largest value exactly, never beyond
    assert _decode(block((1 << 24) - 1, 104), (n, V, 3))[0, 3, 1] == np.finfo(np.float32).max
    for bad, match in ((block(1 << 24, -23), "range"), (block(-(1 << 24), -23), "range"),
                       (block(5, -23, bytes(3)), "length"), (block(5, -23)[:-1], None)):
        with pytest.raises(StreamError, match=match):
            _decode(bad, (n, V, 3))
    padded = bytearray(block(5, -23))
    padded[-1] |= 1  # a padding bit set (2·21 + 32·(2V - 2) bits: 6 of padding)
    with pytest.raises(StreamError):
        _decode(bytes(padded), (n, V, 3))
