"""The packed section layout of model bundles (flag FLAG_PACKED, docs/format-bundle.md §5):
exact round trips of each coding, bundles written before it still load unchanged, the new ones
are smaller and decode the same after a reload, and hostile sections are refused with one
error before anything sized by them is allocated."""

from __future__ import annotations

import json
import lzma
import struct
from pathlib import Path

import numpy as np
import pytest
from helpers import grid_positions, grid_topology

from vcm.errors import StreamError
from vcm.models import container as c
from vcm.models.container import FLAG_COMPACT, FLAG_PACKED, KNOWN_FLAGS, pack_sections, unpack_sections
from vcm.models.loader import load_model

DATA = Path(__file__).parent / "data"
RNG = np.random.default_rng(18)


def test_codings_round_trip_exactly():
    cells = RNG.integers(0, 5000, (700, 3))
    assert np.array_equal(c.unpack_cells(c.pack_cells(cells, 3), cells.size, 3, "c", "x").reshape(-1, 3), cells)
    tets = RNG.integers(0, 2**31 - 1, (50, 4))  # the whole int32 range: differences need 33 bits
    assert np.array_equal(c.unpack_cells(c.pack_cells(tets, 4), tets.size, 4, "c", "x").reshape(-1, 4), tets)
    flat = RNG.integers(0, 300, 1001)  # a polygon mesh's flat corner list
    assert np.array_equal(c.unpack_cells(c.pack_cells(flat, None), flat.size, None, "c", "x"), flat)
    grid = RNG.integers(-2**31, 2**31, (333, 3))
    assert np.array_equal(c.unpack_grid(c.pack_grid(grid), 333, "g", "x"), grid)
    noise = RNG.integers(-32768, 32768, (4, 300)).astype(np.int16)
    smooth = np.cumsum(RNG.integers(-2, 3, (4, 300)), axis=1).astype(np.int16)
    for q, layout in ((noise, c.BASIS_PLAIN), (smooth, c.BASIS_DELTA)):
        blob = c.pack_basis(q)
        assert blob[0] == layout  # the smaller layout is chosen
        assert np.array_equal(c.unpack_basis(blob, *q.shape, "b", "x"), q)
    assert c.unpack_basis(c.pack_basis(np.zeros((0, 30), np.int16)), 0, 30, "b", "x").shape == (0, 30)


def test_hostile_packed_streams_are_refused():
    blob = c.pack_ints(np.arange(100), 4)
    with pytest.raises(StreamError, match="too short"):  # refused before inflating anything
        c.unpack_ints(blob, 1 << 40, 4, "v", "x")
    with pytest.raises(StreamError, match="does not inflate"):
        c.unpack_ints(blob, 99, 4, "v", "x")
    with pytest.raises(StreamError, match="does not inflate|corrupt"):
        c.unpack_ints(blob[:-4], 100, 4, "v", "x")
    with pytest.raises(StreamError, match="corrupt"):
        c.unpack_ints(b"\xff" * 64, 100, 4, "v", "x")
    # An LZMA2 bomb (64 MiB of zeros in ~10 KB) stops at the cap it is given.
    bomb = lzma.compress(bytes(64 << 20), format=lzma.FORMAT_RAW, filters=c._LZMA_FILTERS)
    with pytest.raises(StreamError, match="does not inflate"):
        c.lzma_unpack(bomb, None, "decoder", "x", cap=1 << 20)
    with pytest.raises(StreamError, match="layout"):
        c.unpack_basis(b"\x05" + blob, 1, 100, "b", "x")
    with pytest.raises(StreamError, match="int32"):  # cells past int32 once summed
        c.unpack_cells(c.pack_ints(np.full(6, 2**31 - 1), 5), 6, 3, "c", "x")
    assert FLAG_PACKED & KNOWN_FLAGS and not FLAG_PACKED & 7  # readers before it refuse the bit


def test_a_compact_bundle_of_the_old_layout_still_loads():
    """tests/data/v1-grid-compact-zlib.vcmm: a compact decoder written by the code before the
    packed layout (commit 1dee2cc, zlib sections): the same hash, the same frames."""
    pytest.importorskip("onnxruntime")
    data = (DATA / "v1-grid-compact-zlib.vcmm").read_bytes()
    want = json.loads((DATA / "v1-grid-compact-zlib.json").read_text())
    b = load_model(data)
    assert b._flags & FLAG_COMPACT and not b._flags & FLAG_PACKED
    assert b.decoder_hash == want["model_hash"] and b.to_bytes() == data
    out = b.decode(np.asarray(want["latents"], np.float32))
    assert np.allclose(out, np.asarray(want["decoded"], np.float32), atol=1e-6)


@pytest.fixture(scope="module")
def start_only():
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from vcm.models.config import ModelConfig
    from vcm.models.training import Trainer

    nx, ny = 14, 12
    base = grid_positions(nx, ny, spacing=1 / nx)
    t = np.arange(30, dtype=np.float32)[:, None]
    f = np.repeat(base[None], 30, 0)
    f[:, :, 2] = 0.2 * np.sin(6 * base[None, :, 0] + 0.4 * t) + 0.05 * np.cos(4 * base[None, :, 1] - 0.3 * t)
    tr = Trainer(f, grid_topology(nx, ny), ModelConfig(channels=[8, 16], latent_channels=6,
                                                       target_latent_vertices=4))
    tr.fit(epochs=0, progress=False)
    return tr.bundle(), f


def test_packed_compact_bundle_is_smaller_and_reloads_to_the_same_frames(start_only):
    import importlib

    b, f = start_only
    small = b.compact(8)
    _, flags, secs = unpack_sections(small.to_bytes())
    assert flags & FLAG_PACKED and flags & FLAG_COMPACT
    step = small.metadata["template_grid"]
    assert step > 0 and np.allclose(small.template, b.template, atol=step / 2 + 1e-7)
    again = load_model(small.to_bytes())
    z = small.encode(f)
    assert again.decode(z).tobytes() == small.decode(z).tobytes()
    dec = load_model(small.decoder_only_bytes())
    assert dec.decoder_hash == small.decoder_hash and dec.decode(z).tobytes() == small.decode(z).tobytes()
    # The same model with the zlib sections of before is larger.
    compact = importlib.import_module("vcm.models.compact")
    assert len(small.decoder_only_bytes()) < len(b.decoder_only_bytes()) / 2
    raw = compact._compacted(b._sections, b._graphs, b._flags, b.metadata, b.scale, 8, 0.05, None)[0]
    assert len(secs["template"]) < len(raw["template"]) + 1  # the grid form is what was written
    # The basis travels outside the graph, its bytes zeroed there (what LZMA2 then skips).
    assert "lin_basis" in secs
    at, k, d, width = struct.unpack_from("<QIIB", secs["lin_basis"], 0)
    assert k * d >= 4096 and width in (1, 2)
    moved = bytearray(secs["lin_basis"])
    struct.pack_into("<Q", moved, 0, at - 1)  # a range that is not all zeros
    far = bytearray(secs["lin_basis"])
    struct.pack_into("<Q", far, 0, 1 << 40)
    wide = bytearray(secs["lin_basis"])
    wide[16] = 4
    # Hostile packed sections: one StreamError each, before allocating from their claims.
    for bad, needle in (({**secs, "lin_basis": bytes(moved)}, "zeroed range"),
                        ({**secs, "lin_basis": bytes(far)}, "zeroed range"),
                        ({**secs, "lin_basis": bytes(wide)}, "lin_basis header"),
                        ({**secs, "lin_basis": secs["lin_basis"][:10]}, "too short"),
                        ({**secs, "lin_basis": secs["lin_basis"][:-6]}, "inflate|corrupt"),
                        ({**secs, "decoder": secs["decoder"][:-8]}, "inflate|corrupt"),
                        ({**secs, "template": struct.pack("<d", -1.0) + secs["template"][8:]}, "grid step"),
                        ({**secs, "cells": secs["cells"][:-3]}, "cells"),
                        ({**secs, "template": secs["template"][:5]}, "too short")):
        with pytest.raises(StreamError, match=needle):
            load_model(pack_sections(bad, flags))
    meta = json.loads(secs["meta"])
    meta["topology"]["n_vertices"] = 1 << 30
    with pytest.raises(StreamError, match="too short"):
        load_model(pack_sections({**secs, "meta": json.dumps(meta).encode()}, flags))
    with pytest.raises(StreamError, match="compact"):  # packed needs compact
        load_model(pack_sections(secs, FLAG_PACKED))


def test_packed_piecewise_rigid_bundle_and_the_zlib_one():
    from vcm.models.prigid_bundle import PACKED_FORMAT_VERSION, PiecewiseRigidBundle

    old = load_model(DATA / "v2-strip-prigid.vcmm")
    assert isinstance(old, PiecewiseRigidBundle) and old.template_step is None
    # A bundle of the zlib layout is written back in it: the same bytes, the same model hash.
    assert old.to_bytes() == (DATA / "v2-strip-prigid.vcmm").read_bytes()
    z = old.encode(old.decode(np.zeros((2, 1, old.code_size), np.float32)))
    frames = old.decode(z).astype(np.float64)
    new = PiecewiseRigidBundle.fit(np.concatenate([frames, frames + 0.01]), old.topology, old.sources,
                                   old.decay, old.k, error=0.01, metadata={"training": {}})
    _, flags, secs = unpack_sections(new.to_bytes(), required=("meta",))
    assert flags & FLAG_PACKED and json.loads(secs["meta"])["format_version"] == PACKED_FORMAT_VERSION
    back = load_model(new.to_bytes())
    assert back.template_step == new.template_step and back.to_bytes() == new.to_bytes()
    assert np.array_equal(back.template, new.template)
    zz = new.encode(frames)
    assert back.decode(zz).tobytes() == new.decode(zz).tobytes()
    assert len(new.to_bytes()) < len(old.to_bytes())
