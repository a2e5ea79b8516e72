"""Compact model bundles (FLAG_COMPACT): 8/12-bit weights with per-tensor scales and zlib
sections; smaller, nearly the same output, reproducible, and checked like any bundle."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from helpers import grid_positions, grid_topology

from vcm.errors import StreamError
from vcm.models.bundle import FLAG_COMPACT, ModelBundle, pack_sections, unpack_sections

NX, NY = 12, 10


@pytest.fixture(scope="module")
def trained():
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from vcm.models.config import ModelConfig
    from vcm.models.training import train

    base = grid_positions(NX, NY, spacing=1 / NX)
    t = np.arange(16, dtype=np.float32)[:, None]
    frames = np.repeat(base[None], 16, 0)
    frames[:, :, 2] = 0.2 * np.sin(6 * base[None, :, 0] + 0.5 * t)
    cfg = ModelConfig(channels=[8, 16], latent_channels=6, target_latent_vertices=4)
    return train(frames, grid_topology(NX, NY), cfg, epochs=3, progress=False, batch_size=8), frames


@pytest.mark.parametrize("bits", [8, 12])
def test_compact_is_smaller_and_close(trained, bits):
    b, frames = trained
    c = ModelBundle.from_bytes(b.compact(bits).to_bytes())
    assert c.compact_weights and len(c.decoder_only_bytes()) < len(b.decoder_only_bytes()) / 2
    z = b.encode(frames)
    ref, out = b.decode(z), c.decode(z)
    scale = float(np.abs(ref).max())
    assert np.abs(out - ref).max() < (0.02 if bits == 8 else 0.002) * scale
    # The decoder-only copy decodes to the same bits (what an embedded decoder must do).
    d = ModelBundle.from_bytes(c.decoder_only_bytes())
    assert d.decode(z).tobytes() == out.tobytes() and d.decoder_hash == c.decoder_hash


def test_compact_sections_are_checked(trained):
    b, _ = trained
    data = b.compact(8).to_bytes()
    _, flags, secs = unpack_sections(data)
    assert flags & FLAG_COMPACT
    bomb = __import__("zlib").compress(bytes(64 << 20), 9)  # 64 MiB of zeros in ~64 KB
    for bad in ({**secs, "decoder": secs["decoder"][:-10]}, {**secs, "decoder": bomb},
                {**secs, "cells": b"not zlib"}):
        with pytest.raises(StreamError):
            ModelBundle.from_bytes(pack_sections(bad, flags))
    head = bytearray(data)
    struct.pack_into("<H", head, 6, flags | 0x100)  # an unknown flag bit (CRC now wrong too)
    with pytest.raises(StreamError):
        ModelBundle.from_bytes(bytes(head))
