"""The .vcmm bundle: round trip, decoder-only bytes, rejection of damaged files, torch-free
decoding."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
from helpers import grid_topology

from vcm.errors import StreamError, TopologyMismatchError, VcmError
from vcm.models.bundle import FORMAT_VERSION, MAGIC, ModelBundle, pack_sections, unpack_sections


def frames(t: int = 16) -> np.ndarray:
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.linspace(0, 1, 10), np.linspace(0, 1, 9))
    base = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    out = [base + [0, 0, 1] * (rng.uniform(-.2, .2) * np.sin(6 * u.ravel()))[:, None]
           + rng.uniform(-1, 1, 3) for _ in range(t)]
    return np.asarray(out, np.float32)


@pytest.fixture(scope="module")
def bundle_file(tmp_path_factory):
    pytest.importorskip("torch")
    from vcm.models.config import ModelConfig
    from vcm.models.training import Trainer

    # An untrained network (no epoch runs: nothing is trained, the suite's fast half keeps
    # these tests); the pure network, so the bundle holds the convolutional graphs.
    cfg = ModelConfig(channels=[8, 16], latent_channels=6, target_latent_vertices=4, linear_path=False)
    trainer = Trainer(frames(), grid_topology(10, 9), cfg, batch_size=8)
    trainer.fit(epochs=0, progress=False)
    b = trainer.bundle()
    path = tmp_path_factory.mktemp("bundle") / "m.vcmm"
    b.save(path)
    return path


def test_round_trip(bundle_file):
    b = ModelBundle.load(bundle_file)
    data = bundle_file.read_bytes()
    assert b.to_bytes() == data
    assert b.bundle_hash == __import__("hashlib").sha256(data).hexdigest()
    assert b.topology_hash == grid_topology(10, 9).hash()
    assert b.topology.same_as(grid_topology(10, 9))
    lv, c = b.latent_shape
    assert b.has_global_row and lv == b.n_latent_vertices + 1 and c == 6
    assert b.latent_vertices.dtype == np.int64 and b.latent_vertices.size == b.n_latent_vertices
    p = frames()
    z = b.encode(p)
    assert z.shape == (len(p), lv, c) and z.dtype == np.float32
    rec = b.decode(z)
    assert rec.shape == p.shape and rec.dtype == np.float32
    # The global row carries the centroid exactly (up to float32), then the rotation.
    c = p.astype(np.float64).mean(1)
    np.testing.assert_allclose(z[:, -1, :3] * b.scale + b.normalisation.centroid_mean, c,
                               atol=1e-5)
    assert np.all(z[:, -1, 6:] == 0)
    assert b.metadata["training"]["epochs"] == 0
    # The stored graph-sampling tables rebuild the hierarchy the latent rows come from.
    from vcm.models.graph_sampling import Hierarchy

    h = Hierarchy.from_arrays(b.hierarchy_arrays())
    np.testing.assert_array_equal(h.latent_vertices, b.latent_vertices)
    assert h.levels[0].n_in == b.n_vertices


def test_bad_inputs_are_one_line_errors(bundle_file):
    from vcm.errors import InputError

    b = ModelBundle.load(bundle_file)
    p = frames(2)
    p[1, 3, 0] = np.nan
    with pytest.raises(InputError, match="frame 1"):
        b.encode(p)
    with pytest.raises(TopologyMismatchError):
        b.encode(np.zeros((1, 7, 3), np.float32))
    with pytest.raises(InputError, match="latents have shape"):
        b.decode(np.zeros((1, 2, 2), np.float32))


def test_chunked_matches_single_call(bundle_file):
    b = ModelBundle.load(bundle_file)
    p = frames(10)
    z = b.encode(p)
    b.chunk = 3
    np.testing.assert_allclose(b.encode(p), z, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(b.decode(z), ModelBundle.load(bundle_file).decode(z), atol=1e-6)


def test_decoder_only(bundle_file):
    b = ModelBundle.load(bundle_file)
    d = ModelBundle.from_bytes(b.decoder_only_bytes())
    assert d.decoder_only and "encoder" not in d.section_names()
    assert len(b.decoder_only_bytes()) < len(b.to_bytes())
    z = b.encode(frames(4))
    np.testing.assert_array_equal(d.decode(z), b.decode(z))
    with pytest.raises(VcmError, match="only the decoder"):
        d.encode(frames(1))


def test_check_topology(bundle_file):
    b = ModelBundle.load(bundle_file)
    b.check_topology(grid_topology(10, 9))
    with pytest.raises(TopologyMismatchError) as err:
        b.check_topology(grid_topology(9, 10))
    assert "\n" not in str(err.value) and str(bundle_file) in str(err.value)


def _expect_stream_error(tmp_path, data: bytes, match: str):
    bad = tmp_path / "bad.vcmm"
    bad.write_bytes(data)
    with pytest.raises(StreamError, match=match) as err:
        ModelBundle.load(bad)
    msg = str(err.value)
    assert "\n" not in msg and str(bad) in msg
    return msg


def test_rejects_bad_magic(bundle_file, tmp_path):
    data = bytearray(bundle_file.read_bytes())
    data[:4] = b"NOPE"
    _expect_stream_error(tmp_path, bytes(data), "not a vcm model bundle")


def test_rejects_newer_version(bundle_file, tmp_path):
    data = bytearray(bundle_file.read_bytes())
    struct.pack_into("<H", data, 4, FORMAT_VERSION + 1)
    _expect_stream_error(tmp_path, bytes(data), "newer")


@pytest.mark.parametrize("where", ["header", "section", "last"])
def test_rejects_flipped_byte(bundle_file, tmp_path, where):
    data = bytearray(bundle_file.read_bytes())
    pos = {"header": 9, "section": len(data) // 2, "last": len(data) - 9}[where]
    data[pos] ^= 0x10
    _expect_stream_error(tmp_path, bytes(data), "damaged|truncated")


def test_rejects_truncation_and_empty(bundle_file, tmp_path):
    data = bundle_file.read_bytes()
    _expect_stream_error(tmp_path, data[:len(data) // 3], "truncated|damaged")
    _expect_stream_error(tmp_path, b"", "too short")


def test_container_layout():
    secs = {"meta": b"{}", "decoder": b"abc", "template": b"", "cells": b"12345678x"}
    data = pack_sections(secs, flags=2)
    assert data[:4] == MAGIC
    version, flags, n, crc = struct.unpack_from("<HHII", data, 4)
    # Version 1 unless a kind needs the newer reader (version 2: piecewise-rigid, format-bundle.md §4).
    assert (version, flags, n) == (1, 2, 4) and FORMAT_VERSION == 2
    assert struct.unpack_from("<H", pack_sections(secs, version=2), 4) == (2,)
    assert crc == zlib.crc32(data[:12] + data[16:16 + 72 * n])
    _, _, back = unpack_sections(data)
    assert back == secs
    for i in range(n):  # 8-byte aligned sections
        assert struct.unpack_from("<Q", data, 16 + 72 * i + 24)[0] % 8 == 0


def test_metadata_is_json(bundle_file):
    b = ModelBundle.load(bundle_file)
    meta = json.loads(b.section("meta"))
    assert meta["topology"]["hash"] == b.topology_hash
    assert meta["normalisation"]["scheme"] == "rigid"


def test_float16_bundle(bundle_file, tmp_path):
    pytest.importorskip("onnx")
    from vcm.models.bundle import onnx_float16

    b = ModelBundle.load(bundle_file)
    secs = {k: b.section(k) for k in b.section_names()}
    secs["decoder"] = onnx_float16(secs["decoder"])
    secs["encoder"] = onnx_float16(secs["encoder"])
    b16 = ModelBundle.from_bytes(pack_sections(secs, 2))
    z = b.encode(frames(4))
    assert np.abs(b16.decode(z) - b.decode(z)).max() < 1e-2 * np.abs(frames(4)).max()


def test_decoding_without_torch(bundle_file, tmp_path):
    b = ModelBundle.load(bundle_file)
    z = b.encode(frames(5))
    np.save(tmp_path / "z.npy", z)
    np.save(tmp_path / "ref.npy", b.decode(z))
    code = f"""
import sys
sys.modules['torch'] = None  # any 'import torch' now raises ImportError
import numpy as np
import vcm.models
from vcm.models.bundle import ModelBundle
b = ModelBundle.load({str(bundle_file)!r})
d = ModelBundle.from_bytes(b.decoder_only_bytes())
out = d.decode(np.load({str(tmp_path / 'z.npy')!r}))
ref = np.load({str(tmp_path / 'ref.npy')!r})
assert np.array_equal(out, ref)
assert sys.modules['torch'] is None
print('ok')
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"
