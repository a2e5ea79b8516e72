"""Compact decoders (issue 18.1): a model whose correction was not kept exports as its linear
path alone (no convolution weights or tables) and equals the PCA of every frame; compact()
rounds that basis by row energy into a much smaller decoder for a small error."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import grid_positions, grid_topology

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from vcm.models.bundle import ModelBundle  # noqa: E402
from vcm.models.config import ModelConfig  # noqa: E402
from vcm.models.training import Trainer  # noqa: E402

NX, NY = 14, 12


def _frames(n: int = 40) -> np.ndarray:
    base = grid_positions(NX, NY, spacing=1 / NX)
    t = np.arange(n, dtype=np.float32)[:, None]
    f = np.repeat(base[None], n, 0)
    cx, cy = 0.5 + 0.3 * np.cos(t / 5), 0.45 + 0.3 * np.sin(t / 5)
    f[:, :, 2] = 0.2 * np.sin(6 * base[None, :, 0] + 0.4 * t) + 0.1 * np.exp(
        -80 * ((base[None, :, 0] - cx) ** 2 + (base[None, :, 1] - cy) ** 2))
    return f


def _err(b, x) -> float:
    return float(np.linalg.norm(b.decode(b.encode(x)).astype(np.float64) - x, axis=-1).mean())


@pytest.fixture(scope="module")
def start_only():
    """A bundle whose correction was never kept: no epoch ran (nothing is trained)."""
    x = _frames()
    tr = Trainer(x, grid_topology(NX, NY), ModelConfig(channels=[8, 16], latent_channels=6,
                                                       target_latent_vertices=4))
    tr.fit(epochs=0, progress=False)
    return tr.bundle(), x, tr


def test_start_only_model_is_the_pca_of_every_frame(start_only):
    b, x, tr = start_only
    assert b.metadata["training"]["correction"].startswith("off")
    names = {i.name for i in onnx.load_from_string(b._graphs["decoder"]).graph.initializer}
    assert "ae.lin_basis" in names and not any("alphas" in n or "index" in n for n in names), names
    # The same numbers as a numpy PCA of all frames in the bundle's coordinates.
    xn, g = b.normalise(x)
    flat = xn.reshape(len(x), -1).astype(np.float64)
    mean = flat.mean(0)
    k = b.n_latent_vertices * b.latent_channels
    v = np.linalg.svd(flat - mean, full_matrices=False)[2][:k]
    rec = ((flat - mean) @ v.T @ v + mean).reshape(xn.shape).astype(np.float32)
    lat = np.zeros((len(x), *b.latent_shape), np.float32)
    if b.has_global_row:
        lat[:, b.n_latent_vertices:] = g
    pca = float(np.linalg.norm(b.denormalise(rec, lat).astype(np.float64) - x, axis=-1).mean())
    assert pca > 1e-5 and abs(_err(b, x) - pca) <= 0.02 * pca
    assert len(b.metadata["training"]["latent_rms"]) == k
    # The start fitted without the validation block, on it: what compact rounds the rows by.
    rec = b.metadata["training"]
    assert len(rec["latent_rms_validation"]) == k


def test_row_rms_is_the_larger_of_in_sample_and_validation():
    from vcm.models.compact import row_rms

    assert row_rms({}) is None
    assert np.array_equal(row_rms({"latent_rms": [3.0, 1.0]}), [3.0, 1.0])  # bundles before it
    assert np.array_equal(row_rms({"latent_rms": [3.0, 1.0], "latent_rms_validation": [2.0, 5.0]}), [3.0, 5.0])
    # A record that does not match is ignored, not trusted.
    assert np.array_equal(row_rms({"latent_rms": [3.0, 1.0], "latent_rms_validation": [9.0]}), [3.0, 1.0])
    assert np.array_equal(row_rms({"latent_rms": [3.0, 1.0], "latent_rms_validation": [9.0, float("nan")]}),
                          [3.0, 1.0])


def test_compact_rounds_the_basis_by_energy(start_only):
    b, x, _ = start_only
    c = ModelBundle.from_bytes(b.compact().to_bytes())
    assert "row energy" in c.metadata["weights_dtype"]
    assert len(c.decoder_only_bytes()) < len(b.decoder_only_bytes()) / 2
    # The rounding adds a fraction of the validation error it is scaled by.
    added = _err(c, x) - _err(b, x)
    assert 0 < added <= b.metadata["training"]["val_error"]
    # Rows driven by smaller latent values are rounded more coarsely.
    m = onnx.load_from_string(c._graphs["decoder"])
    from onnx import numpy_helper

    step = next(numpy_helper.to_array(i) for i in m.graph.initializer if i.name == "ae.lin_basis__scale")
    from vcm.models.compact import row_rms

    rms = row_rms(b.metadata["training"])
    by_rms = step[:, 0][np.argsort(rms)]
    quarter = max(1, len(rms) // 4)
    assert by_rms[:quarter].min() > 10 * by_rms[-quarter:].max()
    # The decoder-only copy decodes to the same bits.
    z = c.encode(x)
    assert ModelBundle.from_bytes(c.decoder_only_bytes()).decode(z).tobytes() == c.decode(z).tobytes()


def test_decoder_budget_keeps_the_components_that_fit(start_only):
    b, x, _ = start_only
    whole = b.compact()
    budget = len(whole.decoder_only_bytes()) * 2 // 3
    cut = ModelBundle.from_bytes(b.compact(max_decoder_bytes=budget).to_bytes())
    k = b.n_latent_vertices * b.latent_channels
    kept = cut.metadata["linear_components_kept"]
    assert len(cut.decoder_only_bytes()) <= budget and 1 <= kept < k
    # The dropped components are the lowest-energy ones, and their latent values are exactly 0.
    z = cut.encode(x)[:, :cut.n_latent_vertices].reshape(len(x), -1)
    from vcm.models.compact import row_rms

    rms = row_rms(b.metadata["training"])  # the in-sample RMS raised to the validation block's
    dropped = np.argsort(-rms, kind="stable")[kept:]
    assert np.all(z[:, dropped] == 0) and np.all(np.abs(z[:, np.argsort(-rms)[:kept]]).max(0) > 0)
    assert _err(whole, x) <= _err(cut, x)
    # A budget the model already fits changes nothing.
    assert "linear_components_kept" not in b.compact(max_decoder_bytes=10**9).metadata


def test_components_cut_exactly(start_only):
    b, x, _ = start_only
    sizes = [len(b.compact(components=k).decoder_only_bytes()) for k in (2, 6)]
    assert sizes[0] < sizes[1]
    assert b.compact(components=2).metadata["linear_components_kept"] == 2
    with pytest.raises(ValueError):
        b.compact(components=0)


def test_decoder_budget_weighs_coarser_roundings(start_only, monkeypatch):
    """Under a budget that cuts components, compact() also tries the basis rounded 2x ... 64x
    coarser (more rows in the same bytes) and keeps the least expected error: never more bytes
    than the budget, never a higher error here than the one-rounding cut (dance at 512 KiB:
    12 -> 35 components, unseen 1.42 -> 0.60 %, docs/models.md)."""
    import vcm.models.compact as compact

    b, x, _ = start_only
    rows = len(b.metadata["training"]["latent_rms"])
    one, whole = (len(b.compact(components=k).decoder_only_bytes()) for k in (1, rows))
    budget = (one + whole) // 2
    new = ModelBundle.from_bytes(b.compact(max_decoder_bytes=budget).to_bytes())
    monkeypatch.setattr(compact, "COARSER_BASIS_STEPS", ())
    old = ModelBundle.from_bytes(b.compact(max_decoder_bytes=budget).to_bytes())
    assert len(new.decoder_only_bytes()) <= budget and len(old.decoder_only_bytes()) <= budget
    k_old = old.metadata["linear_components_kept"]
    k_new = new.metadata.get("linear_components_kept", rows)
    # Here (24 rows, 11 fit at the default step) a coarser step buys more rows and a lower error
    # (18 rows at step 3.2: 0.00024 vs 0.00139), and the record names the step.
    assert k_new > k_old and _err(new, x) < _err(old, x)
    assert "step 0.05)" not in new.metadata["weights_dtype"]
    z = new.encode(x)
    assert ModelBundle.from_bytes(new.decoder_only_bytes()).decode(z).tobytes() == new.decode(z).tobytes()
