"""Stream version 4: the kernel modes' data as three axis substreams (docs/format.md 3.3.4).

The substreams hold exactly version 3's values and models, so sizes differ by a few bytes per
block; compiled and pure paths and every axis thread count give the same bytes; hostile
substream lengths are refused; version-3 streams written by 0.3.0 still decode bit for bit and
the version-3 writer still gives their bytes."""

from __future__ import annotations

import base64
import functools
import hashlib
import zlib

import numpy as np
import pytest
from test_kernels import MESHES, _both, _frames

from vcm.codec import CodecParams, compress, kernels, lossless_rigid, open_stream, residual, spatial, stream
from vcm.codec.entropy import ByteReader
from vcm.codec.kernels import reference
from vcm.errors import StreamError
from vcm.formats import CellKind, Topology

pytestmark = pytest.mark.skipif(kernels._ckernel is None, reason="compiled kernel not built")

#: Version-3 streams written by vcm 0.3.0 (commit 2f1e0ab) from ``_frames(MESHES[mesh], n, seed=11)``:
#: (mesh, frames, chunk_frames, max_error, spatial_coding) -> (zlib+base64 stream, sha256 of the
#: decoded float32 frames, sha256 of the input frames).
V3_STREAMS = {
    ("parts", 6, 3, 0.002, "grid-first"): (
        "eNrrDHP25eWS4mJm4GRoYGBgKBZ/+8v1+VupL1nujQ55lVq+YubH0iS2NFRdez99dm5SAQMBwAbEokh8ZiBmAtGMDAx/Vn68"
        "5JuUYA+Te9N6zDssxD/ADspnBGkUAWIbkAYdIFExJzkBCNiSxBTSXJKMJ2r8+/z//38DQzeVSjUVM8NHa1Ru/W53qWacspGj"
        "OTrzkXSYs4c3zNZZIN9MNZvHxQKylzepwJ6JibETKOjZLMZ58vwnWaajh/uW/C4JlKpZ9GwFo83MY84z5j01KvPOrbr0venW"
        "jLPe62Z7SSuY553xk9hydve36g1MzMH3HBhULjc8NHBpauhPmtdd/OLRjvf/+yct3M7SGNV6UnnzrP1CvDnbuENF9SSkde7/"
        "CJJ5cODq3PcPbsuIhqy4nRWVGLTtKe+rDc/Srzi8mWoNci0z1LUrgFj/loUPimunAwXjD+vxlLjJebiznDOdPH1m2HPhJK6N"
        "1/Oy5W85yx9/+y48zSZsubPFpt/TQ58Ur4oVL2vZdY9pc0RUofLD4N9ffzB4b+GoT1poJJ1U1NF74TPzho7GR7Fu3L+Y7rX7"
        "nzq8a81ji0uX937lmXjU1C3K/d67Q32mnpfDN12bULT7zbT/15ra8pd/KIhquiv8rlT4n+Xl+U+eHRRm37WmeylDmKdLBChe"
        "z0Hjbh1SfNcwQth7oHwQnjtRsMCCCSLe0TZ1SZirnwsA3H7e/A=="
        , "c72eb32cd7cda54c4e2e6f7abe159e06828656f64682b369fe6d5b71d613fae9",
        "bb98ca1f7ec0d57a83bf5ea447525acb961682839e6fedc3f9f0bf121d719539"),
    ("tetra", 7, 7, 0.002, "closed-loop"): (
        "eNrrDHP25eWS4mJm4GRoYGBg8G1dLVnomTl7Scf8wMVJAp3bCv4x5vq8my99oeno/7fOogwEADsQq6DxGYGYGUj8Wfnxkm9S"
        "gj1MrsNbpTEsxD9AF8pnAWmUBOIUkAZpIFExJzkBCJiTyhTSWpK8fvgsfhZ4hJ1B6zFjtdcKm89hzh7eMEtuAS3Y3irDxsMK"
        "soY3qcCehYnxJFBw9321muhIJrlv1y2m3jX2P7dknnVH3dSE7RlC3E9mnZl488HL3deeOO4Sy0zefEDH3jo5vDG14M1aGekG"
        "xhNRS3tO6nmzrFfJqUs2mGK1ct0Rs2wTe7me9T9v9DVoefY5szHH+NebRvXMUZCx8k+emCrSrTrx+SzWL1b2j1MfPfB1FL8l"
        "verbUsMXRT+/VE1xtLz78oOY/ttH69dNEE04r/TmWXS0VOjrW8ffHPWe8NhpnWHwNuO9/KaTLvR+4tMULbjRueh/PPfbDds+"
        "X1gQ8koqlavAxsd5yuRHVyfmrxc9LLj+RswNwweOl+olk5a03PJorS/99n2nzKNrjSWXBBfOfrNywY+if49eM54oFPh/1677"
        "pMiHTXGr9pz72HA9eeIE9YTPpkc7DG7ZHVv9+9f5x57batZG1x9M0f1S83Db1Y8FxyxmOpadvX/3mPTR+71/8zabxCaJLpdg"
        "cwhvkJ4TM3chS7vyO6VT6+/et/ZsXnSu16RzR9ADU6XD/pUsGUn16rsNtZhksrtCrkUtYtg3e0ndii1ui5ICFe+u4gr6Mznu"
        "g+mB7bGT/v7LuvRs7lWvgHThA3W3Z9drpbybtp59ZwXz0Rdnp/s6BG97wNjJwT3xnGRzi8SWN+tly+bXHTKyD/N0iQAlpb3Q"
        "5PKOEZHEjHfUtK9mgvBnmc5iDXP1cwEAdgQkcw=="
        , "1d31d89acbaba93703b6cb16fdbccb2457773ff1882e9516aaeef7ec5015ae83",
        "8dc6358c63090e5c81d8911913c316c482c66b8304d099ed0bdc967972076116"),
    ("triangle", 9, 9, 0.002, "auto"): (
        "eNrrDHP25eWS4mJm4GRoYGBgWGLrsPD6bnm7eyxHHrysVWdaLzklqufO8fk2CuWnvXxnqDMQAJxALILGZwRiZiDxZ+XHS75J"
        "CfYwuVxl1fCwEP8AKyifEaRRAog9QBo0gETFnOQEIGBMClNIO3IwbdHiWf7///9v7zRUOqm8eWZBx2UnXoaNMiwHenTu/Qpz"
        "9vCG2egJtO3jnKJaLhaQnbxJBfZMTAwWQEHP0h0adY+qTQ6ek5rckJ5ZvWz/zENKG326D719+HZRh/j0OIWHIk+XbPXYyXGw"
        "5vop18MHs7rOHjplpvBl3o/t6xfcfeTw+EXEgyldCnm7mD46HvsY7iUXob95YfMKKRvPDYZmrwwPdDspLZ/2laXfuHjRwVqb"
        "Mx1+hrId3x+nvWfXvqWhwnt7drPgfZd4fx/f7aETIvcaJj5R4DjCX/3pddEZx1XGOhYb3qpdfG1lfburcF1mZ4TkyZb/lc9K"
        "FKZcuLHJdM0MpbcuvQx9OyfckNinmc2qEXD5wvru7F3GmtzKQoGvS+bdic7OC7b+M+3uIy7+E9u3h/90qfh+9Jeff8T16jmS"
        "hk+sFJyY820zT6aGRJ/9nbT6x4EY1p4mgcBTXreuFrd0yfz+d6bkwcYjQsoVYU48l5q8uY5cV52tIRqo/InD5bw6Q5inSwQo"
        "Gk9BoyqWERG9+3eGeqkzQfj8S/kYw1z9XADdM9n7"
        , "7ab2d5d8439200bbb2eb70c16b3e8bb00745d4c2d3b6b61744a5732cef1ae0f2",
        "ab4cfcd5da1a696c5e22228b9c2e9e1bd4f4bcba6def7c0b8c9a57fd6eaea6e3"),
    ("isolated", 4, 2, 0.0, "auto"): (
        "eNqFlXkwG+oaxpPGvvVwe6ytfTsnxbHm1L7vpK5aWmu11LXXFk2LNIoyYilC7USVUsTWUMQarWMtEqqWRLVqqdJDJBG5OteZ"
        "c2fuH/eded/ve755n/n++s2T5mrmwM8jzgMCiAEQAABAkvNz6JOXQRdIajk5QiMIPlm+4vcbjmEMoJEx0Yxslw74P8V22qL/"
        "pc+dNQj4v7vZRsePXK9Br+qeaaDomdn6h0H5dMSV3PI9LaCfq3TAUH9AFaYIymKxUtPUZd/KtT6NeDxjyg/AXmTr0z+U83I1"
        "s7b760cxEAAwSWHfFuAAAkHA86cKz6KeEHD0mFP7ITlodPf07CDnwRBSLPoHAFglRAyP4nZnz5QyOnCZssggLUleNDWW6Zis"
        "zwGyGQvJ+KzDgyaKPyVvB5Ryr5Blv/haeF76Vka2NdzSmV3DQYlLk4afVWn4egxsZTlh2Iuk+tBqIW+IOdX1tTAbwstiMXWj"
        "3NHwHs+GJw7KeCHZrTlpv04WzUciGje3l1o3q31e6CMP/jk8l0UZEL8GQVZ1kL883IgWKMf8nvVcOcxkbPCWbdTkcR1i/MqY"
        "4MlmkI5Uv8bdBnVDx3JH5/nGuCY4N3gYjubKmR5kJf5pfmTgXeL4fIbB03MUeW8/QOiwwaRP0b+8fXWY73N5Vxaa1285kti9"
        "jnlOHk+Bw/w09ZSToB9LTJvetjQsNNon5CekboM3QkopKovR9Nhf+ZQ2cCTwdYLgWmiRmEtAjeUSVOc9qLSkjHqVwK6DJuvd"
        "UfQkqffoKX6wOwil3WbMk1002nGPWq2tCbrilig3vYAn1CG5T/OkEu7+86wHnj5pNF+lMgPe8ekB3IaR9lcFZ7ol3v0lMPoX"
        "qm1gV6PH6/36Vw/OaeOZm0spBaWJmxxSWNcYJeg/qgDbg47fuaOj9HobNV80/XMwTbqr4xXg+N0F7qC9gwzX1/qpvkTMDkfI"
        "T9/tYLzsVwW7EvcWKweSSak5WpD1QnZjrYmfQX1qkrN6s8dcv7YRk6XZWz7XsV4MEG9C7MbGrcJHqskjuJ0wPIk5Bf5o2SfY"
        "AO4xZJXekCRTzTo6KsqdbYGdk465ws1IwELF44wU7QiHWFeEV4tb8NYNXSXS3FUIVTntQtP9GIfNcjOu60XG4fTK+Px6J4+n"
        "y6Kgj5hCfp6d31bcrTs795O+oKTTLDAGb2rI9ZBOq7FI4Gp17JU8ATWD9y4L4oRQJVV5b0u4HlA3TzTJqrzWOAQ59RtVtnPN"
        "pbD//k3lmL3ru/vBmYxxhGBR4pCBKmwK9QlCTPHiifCRVGyR5aRwmCChHYwpij82qnqViwAHCTe/MaaNw5JhK8L/YsIeomq7"
        "pwE/YPkLzf3TEcmWgfkBCwC4capO4WAS877L3D+lpnkY7YFisdqQTnNJmYkMMFcxzS7UKDtGDPOzwcphSMdqQNhBOqSuqx0n"
        "kpX+uNJrq0hvg58Um11Ng3MhwY0BUPpLk+O3fltRon/cuNGr1bYuGo71Yh0jhCIH8PFWcXI/2d9D2lAKvKM6mCHHLUNcoWuB"
        "Ewk4RvqMoX0DpWSSX5iXx5QPb4Nut4jJ6NHUvq2idEHjKRrWHeE+Zl3bx1ulrJ+//bgSpxtfejlAJjZWn+v29M4dAc8CqscL"
        "Cet7Y0qWr2jqpv53FQnZppq3bAqOetrHwm1AQ7/4KSLqpy4WrxhUyFzzJWL9ONyuPYOBy4y3MN2TJQJHf0oDUwae5YirPziE"
        "0kdiBUxPFEUXsalsHwREs9wC8aS64FpqSbSqAkRh5HLEM6RL7SZyO9BlZqTJKLNweXqGhpSUR51oLOkoOWKx4mu4ad0uVtlM"
        "3JhE5DZKZHr/ugXVpz8z+J4cBl41mOs0F6/ZAdJWO8eq+SNIq1xmKng+fr9VzPtbHZJiz9m2wU/3PjIPAVndzKP38lJGJ1zz"
        "Eh+c5Ph0DtVVTBGcz106f+RbZPF1UD7U8vKin0iaOWu+zSTJcAHspqLLKdndKllQtKw8+AT+cv1IZHbyqLJMRM1X/etea4Jq"
        "jMSgOzzfOIRtuGnWeZ1fKg4oKtUs4I4tsg+DXVndeJNvyw7d2a8q9BKzZSiCkE7hqEtEB4hOWWUr82aNf0JF95aAtgjTOBz5"
        "Onl3MHry7jh6N76n6Q52Yi/TPNp8xbEudRNT7o0o3SSGpfSLyUe9b4kxz8plMMDdhJ5uDUgiJZ36zdFw4pBmn4cCGEor8LJp"
        "rd85ioQKJy6yaxak0UYTmpcg5TUewFF9eWhbbn5OcBPqtkFLgRvYSUYqVJiFKyBRDphIzvDqgV70xO7lBfQnpTa2xHeP6LvP"
        "xjmZvWiJYnb/43dsswqBoy+gDFUbW3i3w++EmUTgCSiSxolwtTF3/0HA6FkAqYD+Di3q2Z0D9HeI6ZU4Q5kc/3l/s1Xi52rh"
        "aP5vx6xbbg=="
        , "d4ee8dd437d0d250205dae91803e651d1c76472c29208c076b8b4bdf01aa94d6",
        "d4ee8dd437d0d250205dae91803e651d1c76472c29208c076b8b4bdf01aa94d6"),
}


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


@pytest.mark.parametrize("key", sorted(V3_STREAMS))
def test_version_3_streams_of_0_3_0_decode_bit_exactly(key, tmp_path, monkeypatch):
    mesh, n, chunk, e, sc = key
    blob, want, want_x = V3_STREAMS[key]
    p = tmp_path / "v3.vcm"
    p.write_bytes(zlib.decompress(base64.b64decode(blob)))
    assert open_stream(p).header.version == 3
    dc, dp = _both(monkeypatch, lambda: open_stream(p).read())
    assert _sha(dc) == _sha(dp) == want
    x = _frames(MESHES[mesh], n, seed=11)
    assert _sha(x) == want_x
    if e == 0:
        assert dc.tobytes() == x.tobytes()
    # the version-3 writer is kept: the same input gives 0.3.0's chunk records (the topology
    # section may be coded differently since: docs/format-topology.md)
    import vcm.codec.encoder as encoder

    monkeypatch.setattr(encoder, "VERSION", 3)
    monkeypatch.setattr(residual, "WRITE_VERSION", 3)
    q = tmp_path / "again.vcm"
    compress(x, None, q, CodecParams(max_error=e, chunk_frames=chunk, spatial_coding=sc), topology=MESHES[mesh])
    assert _chunk_records(q) == _chunk_records(p)


def _chunk_records(path) -> list[bytes]:
    """The chunk records of a stream, without their offsets."""
    data = path.read_bytes()
    return [data[c.offset : c.offset + c.size] for c in open_stream(path).chunk_index]


def test_writer_version_is_the_streams():
    assert residual.WRITE_VERSION == stream.VERSION == 4 and 3 in stream.READABLE_VERSIONS


def _big_topology(nx: int = 72, ny: int = 64) -> Topology:
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    q = np.stack([a, b, c, d], -1).reshape(-1, 4)
    return Topology(nx * ny, CellKind.TRIANGLE, np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]))


def test_split_codes_the_values_of_version_3_and_any_thread_count_gives_the_same_bytes_and_costs():
    topo = _big_topology()  # 4,608 vertices x 5 frames: above the kernel's threading threshold
    t = spatial.traversal_for(topo).tables
    q = np.rint(_frames(topo, 5, seed=5) / 1e-3).astype(np.int64)
    y = residual.predict(q, 1)
    X = _frames(topo, 5, seed=6).astype(np.float64) / (1e-3 / 16)
    one = kernels.encode_grid(y, t, 1, 0)
    try:
        outs = {}
        for th in (1, 2, 3):
            kernels.set_axis_threads(th)
            blob = kernels.encode_grid(y, t, 1, 0, split=True)
            lblob, xh = kernels.encode_loop(X, t, 16, 2, 0, split=True)
            outs[th] = (blob, lblob, xh, kernels.grid_cost(y, t))
            assert np.array_equal(kernels.decode_grid(blob, 5, t, 1, 0, split=True), y)
            assert np.array_equal(kernels.decode_loop(lblob, 5, t, 16, 2, 0, split=True), xh)
    finally:
        kernels.set_axis_threads(None)
    b1, l1, x1, c1 = outs[1]
    assert all(b == b1 and lb == l1 and np.array_equal(xh, x1) and c == c1 for b, lb, xh, c in outs.values())
    l3, x3 = kernels.encode_loop(X, t, 16, 2, 0)
    assert np.array_equal(x3, x1)  # the closed loop decodes to version 3's values
    # three flushes and two lengths instead of one flush: a few bytes, no rate
    assert 0 < len(b1) - len(one) <= 20 and 0 < len(l1) - len(l3) <= 20


@pytest.mark.parametrize("mesh", ["tetra", "isolated"])
def test_split_matches_the_reference_for_every_weight(mesh):
    t = spatial.traversal_for(MESHES[mesh]).tables
    q = np.rint(_frames(MESHES[mesh], 4, seed=4) / 1e-3).astype(np.int64)
    y = residual.predict(q, 2)
    for w0, w1 in ((0, 3), (3, 1), (2, 2)):
        blob = kernels.encode_grid(y, t, w0, w1, split=True)
        assert blob == reference.encode_grid(y, t.astuple(), w0, w1, True)
        assert np.array_equal(reference.decode_grid(blob, 4, t.astuple(), w0, w1, True), y)


@pytest.mark.parametrize("backend", ["c", "python"])
def test_hostile_substream_lengths_are_refused(backend, monkeypatch):
    if backend == "python":
        monkeypatch.setenv("VCM_KERNELS", "python")
    t = spatial.traversal_for(MESHES["triangle"]).tables
    y = np.rint(_frames(MESHES["triangle"], 2) / 1e-3).astype(np.int64)
    blob = kernels.encode_grid(y, t, 1, 1, split=True)
    dec = functools.partial(kernels.decode_grid, n=2, tables=t, w0=1, w1=1, split=True)
    assert np.array_equal(dec(blob), y)
    lx, ly = np.frombuffer(blob[:8], "<u4")

    def lengths(a: int, b: int) -> bytes:
        return np.array([a, b], "<u4").tobytes() + blob[8:]

    bad = [blob[:7], b"", blob[:-1], blob + b"\0", lengths(0xFFFFFFFF, 0xFFFFFFFF), lengths(len(blob), 0),
           lengths(lx + 1, ly), lengths(lx - 1, ly), lengths(lx, ly + 1), lengths(0, 0)]
    for data in bad:
        with pytest.raises(ValueError, match="ends early|does not end|out of range"):
            dec(data)


def test_a_version_4_block_is_not_read_as_version_3():
    topo = MESHES["parts"]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, 3)
    zero = np.zeros_like(x)
    mode, blob, out = residual.encode_residual(x, zero, 2e-3, (), None, trav)
    assert residual.decode_residual(ByteReader(blob), zero, 2e-3, trav, mode).tobytes() == out.tobytes()
    with pytest.raises(StreamError, match="corrupt"):
        residual.decode_residual(ByteReader(blob), zero, 2e-3, trav, mode, stream_version=3)


def _kuhn_cube(n: int = 4) -> Topology:
    """An n^3-cube grid, each cube cut into 6 tetrahedra: inner vertices have dozens of
    parallelogram rules (the kernel merges them per vertex from 8 on, on meshes with 4 or more
    per vertex on average)."""
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    tets = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                c = [idx[i + a, j + b, k + d] for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                for path in ((1, 3, 7), (1, 5, 7), (2, 3, 7), (2, 6, 7), (4, 5, 7), (4, 6, 7)):
                    tets.append([c[0], c[path[0]], c[path[1]], c[path[2]]])
    return Topology((n + 1) ** 3, CellKind.TETRA, np.asarray(tets, np.int32))


def test_merged_parallelogram_rules_give_the_references_costs_and_bytes():
    topo = _kuhn_cube()
    t = spatial.traversal_for(topo).tables
    assert np.diff(t.pptr).mean() >= 4 and np.diff(t.pptr).max() >= 16  # the merged path is taken
    rng = np.random.default_rng(9)
    g = np.stack(np.meshgrid(*[np.linspace(0, 1, 5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = np.stack([g * (1 + 0.05 * f) + rng.normal(0, 1e-3, g.shape) for f in range(3)]).astype(np.float32)
    y = residual.predict(np.rint(x / 1e-3).astype(np.int64), 1)
    assert kernels.grid_cost(y, t) == reference.grid_cost(y, t.astuple())
    for w0, w1 in ((1, 2), (2, 1)):
        for split in (False, True):
            blob = kernels.encode_grid(y, t, w0, w1, split=split)
            assert blob == reference.encode_grid(y, t.astuple(), w0, w1, split)
            assert np.array_equal(kernels.decode_grid(blob, 3, t, w0, w1, split=split), y)


@pytest.mark.slow
def test_merged_rules_beyond_256_on_the_softbody_match_the_reference():
    """warp-softbody-twist: 603 vertices with more than 256 parallelogram rules (the 128-bit
    merged sums)."""
    from pathlib import Path

    data = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
    path = data / "warp-softbody-twist" / "softgrid_150.npz"
    if not path.exists():
        pytest.skip("shared data not present")
    d = np.load(path)
    topo = Topology(d["positions"].shape[1], CellKind.TETRA, d["tets"])
    t = spatial.traversal_for(topo).tables
    assert np.diff(t.pptr).max() > 256
    y = np.rint(d["positions"][40:41] / 1e-3).astype(np.int64)
    assert kernels.grid_cost(y, t) == reference.grid_cost(y, t.astuple())
    blob = kernels.encode_grid(y, t, 2, 2, split=True)
    assert blob == reference.encode_grid(y, t.astuple(), 2, 2, True)


@pytest.mark.parametrize("split", [False, True])
def test_frame_0_length_from_a_longer_coding_is_that_of_coding_frame_0_alone(split):
    """The encoder's grid-first / closed-loop trial (residual._loop_trial / _grid_trial) takes
    the window's first-frame size from the window's own coding: it must be exactly the length
    of coding that frame alone, on every mesh, scale and axis thread count."""
    cases = [(MESHES[name], 1e-3) for name in sorted(MESHES)] + [(MESHES["triangle"], 1e-5),
                                                                 (_big_topology(), 1e-3)]
    try:
        for th in (1, 3):
            kernels.set_axis_threads(th)
            for k, (topo, step) in enumerate(cases):
                t = spatial.traversal_for(topo).tables
                x = _frames(topo, 4, seed=20 + k)
                y = residual.predict(np.rint(x / step).astype(np.int64), 1)
                blob, first = kernels.encode_grid_first_len(y, t, 1, 0, split=split)
                assert blob == kernels.encode_grid(y, t, 1, 0, split=split)
                assert first == len(kernels.encode_grid(y[:1], t, 1, 0, split=split))
                X = x.astype(np.float64) / (step / 16)
                lblob, xh, lfirst = kernels.encode_loop_first_len(X, t, 16, 2, 1, split=split)
                l1, x1 = kernels.encode_loop(X[:1], t, 16, 2, 1, split=split)
                assert lfirst == len(l1) and np.array_equal(xh[:1], x1)
                assert lblob == kernels.encode_loop(X, t, 16, 2, 1, split=split)[0]
    finally:
        kernels.set_axis_threads(None)


def test_frame_0_length_through_the_pure_path(monkeypatch):
    topo = MESHES["tetra"]
    t = spatial.traversal_for(topo).tables
    y = np.rint(_frames(topo, 3, seed=3) / 1e-3).astype(np.int64)
    X = y.astype(np.float64) * 16 + 0.3
    c, (lb, lx, lf) = kernels.encode_grid_first_len(y, t, 0, 1, split=True), kernels.encode_loop_first_len(
        X, t, 16, 0, 1, split=True)
    monkeypatch.setenv("VCM_KERNELS", "python")
    assert kernels.backend() == "python"
    assert kernels.encode_grid_first_len(y, t, 0, 1, split=True) == c
    pb, px, pf = kernels.encode_loop_first_len(X, t, 16, 0, 1, split=True)
    assert (pb, pf) == (lb, lf) and np.array_equal(px, lx)


def test_the_trial_of_a_long_chunk_picks_as_coding_its_first_frame_alone_would(monkeypatch):
    """A chunk of more than 6 frames decides grid-first / closed loop on a 4-frame window: the
    compiled path (frame 0's size from the window's coding) gives the bytes of the pure path
    (frame 0 coded alone), for both outcomes."""
    topo = MESHES["triangle"]
    trav = spatial.traversal_for(topo)
    x = _frames(topo, 9, seed=8)
    u = np.linspace(0, 1, topo.n_vertices)[None, :, None]
    wave = (x[:1] + 0.02 * np.sin(6 * u + np.random.default_rng(1).uniform(0, 6, (9, 1, 3)))).astype(np.float32)
    modes = set()
    # Written as version 8 (no rigid grid-first trial, docs/format.md 3.3.9): the wave's bends are
    # what that block takes, and this test is about the grid-first / closed-loop trial.
    before_rigid = lossless_rigid.GRID_VERSION - 1
    for frames in (x, wave):
        zero = np.broadcast_to(np.float32(0), frames.shape)
        got = _both(monkeypatch,
                    lambda f=frames, z=zero: residual.encode_residual(f, z, 2e-3, (), traversal=trav,
                                                                      stream_version=before_rigid)[:2])
        assert got[0] == got[1]
        modes.add(got[0][0])
    assert modes == {residual.RES_KGRID, residual.RES_KLOOP}


@pytest.mark.parametrize("bits", [20, 40, 55])
def test_grid_cost_of_large_values_matches_the_reference(bits):
    """grid_cost's residual magnitudes take a 64-bit path within +-2^62 (a 128-bit one beyond):
    the same costs as the reference's Python integers."""
    rng = np.random.default_rng(bits)
    for name in sorted(MESHES):
        t = spatial.traversal_for(MESHES[name]).tables
        y = rng.integers(-(1 << bits), 1 << bits, (2, t.n_vertices, 3), dtype=np.int64)
        y[0, ::3] = (1 << bits) - 1
        assert kernels.grid_cost(y, t) == reference.grid_cost(y, t.astuple())


@pytest.mark.parametrize("split", [False, True])
def test_closed_loop_float32_ends_give_the_float64_paths_bytes_and_values(split):
    """encode_loop_f32 / decode_loop_f32 (the kernel divides x by the unit, writes float32 and
    measures the error as it codes) against the float64 target, int64 values and scale_f32,
    on every mesh, 1 and 3 axis threads, a 1-frame and a 5-frame chunk, and one chunk large
    enough for the axis threads."""
    cases = [(MESHES[name], n) for name in sorted(MESHES) for n in (1, 5)] + [(_big_topology(), 5)]
    try:
        for th in (1, 3):
            kernels.set_axis_threads(th)
            for k, (topo, n) in enumerate(cases):
                t = spatial.traversal_for(topo).tables
                x = _frames(topo, n, seed=40 + k)
                unit = 1e-3 / 16
                blob, xh, first = kernels.encode_loop_first_len(x.astype(np.float64) / unit, t, 16, 1, 2,
                                                                split=split)
                out, err = kernels.scale_f32(xh, unit, x)
                fb, fout, ffirst, ferr = kernels.encode_loop_f32(x, unit, t, 16, 1, 2, split=split)
                assert (fb, ffirst, ferr) == (blob, first, err) and fout.tobytes() == out.tobytes()
                dec = kernels.decode_loop_f32(blob, n, t, 16, 1, 2, unit, split=split)
                assert dec.dtype == np.float32 and dec.tobytes() == out.tobytes()
    finally:
        kernels.set_axis_threads(None)


def test_closed_loop_float32_ends_through_the_pure_path(monkeypatch):
    topo = MESHES["triangle"]
    t = spatial.traversal_for(topo).tables
    x = _frames(topo, 3, seed=9)
    def code():
        return kernels.encode_loop_f32(x, 7e-5, t, 16, 2, 0, split=True)

    (cb, co, cf, ce), (pb, po, pf, pe) = _both(monkeypatch, code)
    assert (cb, cf, ce) == (pb, pf, pe) and co.tobytes() == po.tobytes()
    dc, dp = _both(monkeypatch, lambda: kernels.decode_loop_f32(cb, 3, t, 16, 2, 0, 7e-5, split=True))
    assert dc.tobytes() == dp.tobytes() == co.tobytes()


def test_closed_loop_float32_ends_refuse_mismatched_buffers():
    topo = MESHES["triangle"]
    tab = spatial.traversal_for(topo).tables.astuple()
    V = topo.n_vertices
    x = np.zeros((2, V, 3), np.float32)
    out = np.empty((2, V, 3), np.float32)
    with pytest.raises(ValueError):  # float32 ends need a closed loop
        kernels._ckernel.code_chunk(True, x, 2, tab, 0, 0, 0, out, True, 1, True, 1e-4)
    with pytest.raises(ValueError):  # an int64-sized output
        wide = np.empty((2, V, 3), np.int64)
        kernels._ckernel.code_chunk(True, x, 2, tab, 16, 0, 0, wide, True, 1, True, 1e-4)
    with pytest.raises(ValueError):  # a negative or infinite unit
        kernels._ckernel.code_chunk(True, x, 2, tab, 16, 0, 0, out, True, 1, True, -1.0)
    with pytest.raises(ValueError):
        kernels._ckernel.code_chunk(True, x, 2, tab, 16, 0, 0, out, True, 1, True, float("inf"))
    with pytest.raises(ValueError):  # decoding into a short output
        kernels._ckernel.code_chunk(False, b"\0" * 20, 2, tab, 16, 0, 0, out[:1], True, 1, False, 1e-4)


def _beside_a_shorter_call(long_call, short_call, tries: int = 60):
    """``long_call()`` started while ``short_call()`` runs on another thread (so it begins on one
    thread, with its axes together) and outliving it (so it hands its axes over to three threads
    at a frame boundary): the long call's results and whether a hand-over was counted, over
    ``tries`` attempts until one is (thread timing decides where, never what is coded; at a load
    average of 12-14 on two cores 20 tries often saw none, with this build and the one before)."""
    import threading

    results = []
    for _ in range(tries):
        before = kernels._ckernel.handoffs()
        started = threading.Event()

        def other(started=started):
            started.set()
            short_call()

        th = threading.Thread(target=other)
        th.start()
        started.wait()
        results.append(long_call())
        th.join()
        if kernels._ckernel.handoffs() > before:
            return results, True
    return results, False


def _same(a, b) -> bool:
    """Equal results of a kernel call: bytes, numbers, arrays (compared as bytes) or tuples of them."""
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(u, v) for u, v in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.tobytes() == b.tobytes()
    return a == b


@pytest.mark.parametrize("coding", ["loop", "loop-over-rec", "grid"])
def test_a_chunk_that_hands_its_axes_over_mid_chunk_gives_the_same_bytes_and_values(coding):
    """A chunk begun on one thread goes on with its axes on three threads once it is the only
    kernel call left (at a frame boundary: the models, classes and previous frame carried over):
    the same bytes, frame-0 length, error and decoded values as the one-thread coding, for the
    closed loop with float32 ends (over zero and over a base reconstruction) and grid-first."""
    topo = _big_topology()  # 4,608 vertices: 40 frames are above the hand-over's threshold
    t = spatial.traversal_for(topo).tables
    x = _frames(topo, 40, seed=61)
    rec = _frames(topo, 40, seed=62) * np.float32(0.5) if coding == "loop-over-rec" else None
    unit = 1e-3 / 16
    y = residual.predict(np.rint(x / 1e-3).astype(np.int64), 1)

    def enc(n: int = 40):
        if coding == "grid":
            return kernels.encode_grid_first_len(y[:n], t, 1, 0, split=True)
        return kernels.encode_loop_f32(x[:n], unit, t, 16, 2, 0, split=True,
                                       rec=None if rec is None else rec[:n])

    def dec(blob: bytes, n: int = 40):
        if coding == "grid":
            return kernels.decode_grid(blob, n, t, 1, 0, split=True)
        return kernels.decode_loop_f32(blob, n, t, 16, 2, 0, unit, split=True,
                                       rec=None if rec is None else rec[:n])

    try:
        kernels.set_axis_threads(1)
        want, short = enc(), enc(8)[0]
        want_dec = dec(want[0])
        kernels.set_axis_threads(2)
        got, handed = _beside_a_shorter_call(enc, lambda: enc(8))
        assert handed, "the encoder handed no chunk over in 60 tries"
        assert all(_same(g, want) for g in got)
        got, handed = _beside_a_shorter_call(lambda: dec(want[0]), lambda: dec(short, 8))
        assert handed, "the decoder handed no chunk over in 60 tries"
        assert all(_same(g, want_dec) for g in got)
    finally:
        kernels.set_axis_threads(None)


@pytest.mark.parametrize("mesh", sorted(MESHES) + ["big"])
def test_a_hand_over_at_any_frame_gives_the_one_thread_bytes_and_values(mesh):
    """``handoff_at(k)`` hands every chunk over at frame k: on every mesh (tetrahedra: merged
    rules; isolated vertices; edges), both codings, both float32 ends, every frame of a 6-frame
    chunk, the encoder and the decoder equal the one-thread coding."""
    topo = _big_topology() if mesh == "big" else MESHES[mesh]
    t = spatial.traversal_for(topo).tables
    n = 6
    x = _frames(topo, n, seed=71)
    rec = _frames(topo, n, seed=72) * np.float32(0.5)
    y = residual.predict(np.rint(x / 1e-3).astype(np.int64), 2)
    unit = 1e-3 / 16
    target = x.astype(np.float64) / unit
    calls = {
        "grid": (lambda: kernels.encode_grid_first_len(y, t, 2, 1, split=True),
                 lambda blob: kernels.decode_grid(blob, n, t, 2, 1, split=True)),
        "loop": (lambda: kernels.encode_loop_f32(x, unit, t, 16, 1, 2, split=True),
                 lambda blob: kernels.decode_loop_f32(blob, n, t, 16, 1, 2, unit, split=True)),
        "loop-rec": (lambda: kernels.encode_loop_f32(x, unit, t, 16, 0, 0, split=True, rec=rec),
                     lambda blob: kernels.decode_loop_f32(blob, n, t, 16, 0, 0, unit, split=True, rec=rec)),
        "loop-int64": (lambda: kernels.encode_loop_first_len(target, t, 16, 2, 2, split=True),
                       lambda blob: kernels.decode_loop(blob, n, t, 16, 2, 2, split=True)),
    }
    try:
        for name, (enc, dec) in calls.items():
            kernels.set_axis_threads(1)
            want = enc()
            want_dec = dec(want[0])
            kernels.set_axis_threads(2)
            for k in range(1, n):
                before = kernels._ckernel.handoffs()
                kernels._ckernel.handoff_at(k)
                got = enc()
                got_dec = dec(want[0])
                kernels._ckernel.handoff_at(0)
                assert kernels._ckernel.handoffs() - before == (0 if mesh == "big" else 2), (name, k)
                assert _same(got, want) and _same(got_dec, want_dec), (name, k)
    finally:
        kernels._ckernel.handoff_at(0)
        kernels.set_axis_threads(None)


@pytest.mark.parametrize("split", [False, True])
def test_every_specialisation_of_the_one_thread_chunk_loop_matches_the_reference(split):
    """The one-thread chunk loop is compiled once per (encode or decode, grid-first or closed
    loop, float64 or float32 ends, one coder or three): each against the pure-Python reference,
    on every mesh, with weights that take the mean, the parallelogram, both and neither."""
    try:
        kernels.set_axis_threads(1)
        for k, name in enumerate(sorted(MESHES)):
            t = spatial.traversal_for(MESHES[name]).tables
            x = _frames(MESHES[name], 4, seed=70 + k)
            y = residual.predict(np.rint(x / 1e-3).astype(np.int64), 2)
            unit = 1e-3 / 16
            X = x.astype(np.float64) / unit
            for w0, w1 in ((0, 3), (3, 1), (2, 2), (1, 0)):
                blob = kernels.encode_grid(y, t, w0, w1, split=split)
                assert blob == reference.encode_grid(y, t.astuple(), w0, w1, split)
                assert np.array_equal(kernels.decode_grid(blob, 4, t, w0, w1, split=split), y)
                lblob, xh = kernels.encode_loop(X, t, 16, w0, w1, split=split)
                rblob, rxh = reference.encode_loop(X, t.astuple(), 16, w0, w1, split)
                assert lblob == rblob and np.array_equal(xh, rxh)
                assert np.array_equal(kernels.decode_loop(lblob, 4, t, 16, w0, w1, split=split), xh)
                fb, fout, _, _ = kernels.encode_loop_f32(x, unit, t, 16, w0, w1, split=split)
                assert fb == lblob and fout.tobytes() == kernels.scale_f32(xh, unit)[0].tobytes()
                back = kernels.decode_loop_f32(fb, 4, t, 16, w0, w1, unit, split=split)
                assert back.tobytes() == fout.tobytes()
    finally:
        kernels.set_axis_threads(None)
