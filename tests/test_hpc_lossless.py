"""Lossless anchors of the benchmarks (vcm.codec.hpc_baselines.LosslessFloatCodec): bit-exact
round trips, the layout search, and the container's checks. Each codec's tests skip when its
package is not installed (blosc2 and zstandard are not in the dev extra)."""

from __future__ import annotations

import importlib.util
import struct
import zlib

import numpy as np
import pytest

from vcm.codec import hpc_baselines as hpc
from vcm.errors import StreamError

NAMES = list(hpc.LOSSLESS)


def _codec(name: str, **kw) -> hpc.LosslessFloatCodec:
    module = hpc.LOSSLESS[name][0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} not installed")
    return hpc.LosslessFloatCodec(name, **kw)


def _frames(T: int = 12, V: int = 200, seed: int = 0) -> np.ndarray:
    """Smooth trajectories plus the float32 corner cases a bit-exact coder must keep."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(scale=0.01, size=(T, V, 3)), axis=0) + rng.normal(size=(1, V, 3))
    x = x.astype(np.float32)
    x[0, 0] = (-0.0, 0.0, np.float32(1e-42))  # signed zero and a subnormal
    x[1, 1] = (np.finfo(np.float32).max, -np.finfo(np.float32).tiny, 3.0)
    return x


def _forge(data: bytes, payload: bytes, **fields) -> bytes:
    """The container ``data`` with another payload (and header fields), CRC made valid."""
    magic, version, li, oi, reserved, T, V, param = hpc._HEAD.unpack_from(data, 0)
    vals = dict(magic=magic, version=version, li=li, oi=oi, reserved=reserved, T=T, V=V, param=param)
    vals.update(fields)
    head = hpc._HEAD.pack(*vals.values()) + struct.pack("<Q", len(payload))
    return head + struct.pack("<I", zlib.crc32(payload, zlib.crc32(head))) + payload


@pytest.mark.parametrize("name", NAMES)
def test_round_trip_is_bit_exact_and_keeps_the_smallest_layout(name: str) -> None:
    codec = _codec(name)
    x = _frames()
    data = codec.compress(x)
    y = codec.decompress(data)
    assert y.dtype == np.float32 and y.shape == x.shape
    assert y.tobytes() == x.tobytes()  # -0.0 and the subnormal included
    assert set(codec.last_candidates) == set(hpc.LOSSLESS_LAYOUTS)
    assert codec.last_candidates[codec.last_choice] == min(codec.last_candidates.values())
    assert len(data) == codec.last_candidates[codec.last_choice] + hpc._HEAD.size + 12
    # A fresh object decodes it too (nothing kept from compress).
    assert hpc.LosslessFloatCodec(name).decompress(data).tobytes() == x.tobytes()
    # Without the check in compress (one encode per layout) the bytes are the same.
    quick = hpc.LosslessFloatCodec(name, layouts=(codec.last_choice,), verify=False)
    assert quick.compress(x) == data


@pytest.mark.parametrize("name", NAMES)
def test_smooth_data_compresses(name: str) -> None:
    """On smooth trajectories every anchor beats the raw 96 bits per vertex per frame."""
    codec = _codec(name)
    x = np.repeat(_frames(T=2, V=500)[:1], 16, axis=0) + np.linspace(0, 1, 16, dtype=np.float32)[:, None, None]
    assert 8 * len(codec.compress(x)) / (16 * 500) < 96


@pytest.mark.parametrize("name", NAMES)
def test_container_damage_is_a_stream_error(name: str) -> None:
    codec = _codec(name, layouts=("[T,V,3]",))
    data = codec.compress(_frames(T=4, V=50))
    for bad in (data[:20], data[:-1], data[:-1] + bytes([data[-1] ^ 1]), b"VSZ3" + data[4:],
                _forge(data, data[hpc._HEAD.size + 12:], version=2),
                _forge(data, data[hpc._HEAD.size + 12:], param=1.0),
                _forge(data, data[hpc._HEAD.size + 12:], T=1 << 20, V=1 << 20)):
        with pytest.raises(StreamError):
            codec.decompress(bad)
    other = next((n for n in NAMES if n != name), None)
    if other is not None:  # a container of another codec is refused before its payload is read
        with pytest.raises(StreamError, match="holds codec"):
            codec.decompress(_forge(data, data[hpc._HEAD.size + 12:], oi=hpc.LOSSLESS[other][1]))


@pytest.mark.parametrize("name", [n for n in NAMES if n != "fpzip"])  # fpzip has no bounds checks
def test_payload_for_another_shape_is_refused(name: str) -> None:
    """A valid payload under a header that claims more values: a StreamError, not a misread."""
    codec = _codec(name, layouts=("[T,V,3]",))
    data = codec.compress(_frames(T=4, V=50))
    payload = data[hpc._HEAD.size + 12:]
    with pytest.raises(StreamError):
        codec.decompress(_forge(data, payload, T=8))
    with pytest.raises(StreamError):
        codec.decompress(_forge(data, payload[: len(payload) // 2]))


def test_arguments_and_missing_packages(monkeypatch) -> None:
    with pytest.raises(ValueError, match="unknown lossless codec"):
        hpc.LosslessFloatCodec("gzip")
    with pytest.raises(ValueError, match="layouts"):
        hpc.LosslessFloatCodec("fpzip", layouts=("[V,T,3]",))
    monkeypatch.setattr(hpc.importlib.util, "find_spec", lambda module: None)
    absent = hpc.lossless_missing()
    assert set(absent) == set(NAMES) and "zstandard not installed" in absent["zstd-19"]
    notes: list[str] = []
    assert hpc.lossless_codecs(notes) == [] and len(notes) == len(NAMES)
