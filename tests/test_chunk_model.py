"""Model chunks (vcm/codec/chunk.py): above ``LEGACY_RESIDUAL_MAX_VALUES`` the residual over a
model's reconstruction is coded by the compiled kernel alone, and the residual alone is not
coded where its first frame already costs more than the latents option; the choice, and so
the bytes, stay those of coding every option."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import DEMO

import vcm.pipeline as pipeline
from vcm.codec import chunk, residual, spatial
from vcm.formats import MeshSequence, read_sequence


def _setup(n: int = 64, k: int = 8):
    seq = read_sequence(DEMO)
    seq = MeshSequence.from_arrays(seq.read(0, n), seq.topology)
    model = pipeline.BundleModel(pipeline.fit_pca(seq, k=k))
    return seq, model, spatial.traversal_for(seq.topology)


def _code(block, model, trav, bound, step=0.02):
    lat = chunk.check_latents(model.encode(block), len(block), model.latent_shape)
    return chunk.code_chunk(block, lat, model.decode, np.full(model.latent_shape[1], step, np.float32),
                            (0, 1, 2), bound, traversal=trav)


@pytest.mark.parametrize("k, bound, step", [(32, 0.002, 0.02), (32, 0.0005, 0.001), (16, 0.01, 0.01),
                                             (8, 0.002, 0.02)])
def test_the_head_gate_keeps_the_smallest_option(monkeypatch, k: int, bound: float, step: float) -> None:
    """Every chunk gets the bytes it gets when both options are coded in full, and the gate
    does skip some where the model is good (so the test compares something)."""
    seq, model, trav = _setup(k=k)
    x = seq.read(0, seq.n_frames)
    blocks = [x[a:a + n] for n in (2, 4, 16) for a in (0, 44)]
    gated = [_code(b, model, trav, bound, step) for b in blocks]
    skipped = []
    real = chunk.alone_loses
    monkeypatch.setattr(chunk, "alone_loses", lambda *a, **kw: skipped.append(real(*a, **kw)) or False)
    full = [_code(b, model, trav, bound, step) for b in blocks]
    assert [c.payload for c in gated] == [c.payload for c in full]
    assert len(skipped) == len(blocks)
    for g, b in zip(gated, blocks, strict=True):
        assert np.abs(g.positions.astype(np.float64) - b).max() <= bound * (1 + 1e-6)
    # K=32 reconstructs the cloth closely (latents options of 250-1,300 bytes against first
    # frames of 1.4-2.3 KB alone); K=8 does not, and the gate lets every residual alone be coded.
    assert any(skipped) == (k > 8), skipped


def test_the_first_frame_bounds_the_residual_alone() -> None:
    """The gate's premise: the residual alone of a chunk is larger than that of its first frame."""
    seq, _, trav = _setup(121)
    x = seq.read(0, seq.n_frames)
    for n in (2, 4, 16, 64):
        for a in (0, 40, 121 - n):
            blk = x[a:a + n]
            zero = np.broadcast_to(np.float32(0), blk.shape)
            whole = residual.encode_residual(blk, zero, 0.002, (), None, trav)[1]
            head = residual.encode_residual(blk[:1], zero[:1], 0.002, (), None, trav)[1]
            assert len(whole) > len(head)


def test_large_model_chunks_use_the_kernel_alone(monkeypatch) -> None:
    """Above the threshold no per-block temporal mode is tried for the residual over the
    model's reconstruction; below it they are (as before); the stream decodes within the bound
    and its bytes do not depend on the thread count."""
    seq, model, trav = _setup(32)
    calls: list[tuple[int, ...]] = []
    real = residual.encode_residual

    def spy(x, rec, max_error, modes=(0, 1), *a, **kw):
        if not residual.is_zero_reconstruction(rec):
            calls.append(tuple(modes))
        return real(x, rec, max_error, modes, *a, **kw)

    monkeypatch.setattr(chunk.res, "encode_residual", spy)
    block = seq.read(0, 8)
    _code(block, model, trav, 0.002)
    assert calls == [(0, 1, 2)]
    calls.clear()
    monkeypatch.setattr(chunk, "LEGACY_RESIDUAL_MAX_VALUES", block.size - 1)
    c = _code(block, model, trav, 0.002)
    assert calls == [()]
    assert chunk.residual_code(c.payload[0]) in residual.KERNEL_MODES
    one, _ = pipeline.encode_sequence_bytes(seq, model=model.bundle, max_error=0.002, threads=1)
    two, _ = pipeline.encode_sequence_bytes(seq, model=model.bundle, max_error=0.002, threads=2)
    assert one == two
    assert 0 < pipeline.verify_stream(one, seq, model.bundle) <= 0.002 * (1 + 1e-6)
