"""Compact model bundles (flag ``FLAG_COMPACT``; docs/format-bundle.md): integer weights, zlib
sections, the linear path's basis rounded row by row by the energy of the latent value that
drives it, and optionally a linear-only model cut to the components that fit a byte budget.
Needs ``onnx`` (a training-time dependency); :meth:`ModelBundle.compact` calls
:func:`compact_bundle`."""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from vcm.models.container import (
    COMPRESSED_SECTIONS,
    FLAG_COMPACT,
    FLAG_FLOAT16,
    FLAG_PACKED,
    MeshOrder,
    lzma_pack,
    pack_basis,
    pack_cells,
    pack_grid,
)
from vcm.models.onnx_weights import onnx_quantise, onnx_zero_slices

__all__ = ["LINEAR_BASIS", "LINEAR_PROJECTION", "basis_steps", "compact_bundle"]

#: The linear path's basis initializer in an exported decoder (``MeshAutoencoder.lin_basis``).
LINEAR_BASIS = "ae.lin_basis"
#: Its transpose in an exported encoder (``MeshAutoencoder.lin_proj``).
LINEAR_PROJECTION = "ae.lin_proj"
#: Coarser basis roundings (step factors) weighed when a decoder budget cuts components.
COARSER_BASIS_STEPS = (2, 4, 8, 16, 32, 64)


def row_rms(training: Mapping[str, Any]) -> np.ndarray | None:
    """The RMS each basis row's latent value is rounded and weighed by: ``latent_rms`` (on the
    frames fitted), raised to ``latent_rms_validation`` (the start fitted without the validation
    block, on that block; recorded since 2026-12-25, session 10) where that is larger. In
    sample, a PCA's trailing components are nearly silent; on frames it did not see they are
    not (dance: 10-30x), and rows rounded for the in-sample RMS add most of the unseen error
    (docs/models.md, session 10). None without a record."""
    rms = training.get("latent_rms")
    if not isinstance(rms, list) or not rms:
        return None
    r = np.asarray(rms, np.float64)
    val = training.get("latent_rms_validation")
    if isinstance(val, list) and len(val) == r.size:
        v = np.asarray(val, np.float64)
        if np.all(np.isfinite(v)):
            r = np.maximum(r, v)
    return r


def basis_steps(metadata: Mapping[str, Any], scale: float, basis_step: float,
                kept: int | None = None) -> np.ndarray | None:
    """Per-row rounding steps of the linear basis: ``basis_step * (val_error / scale) /
    (sqrt(K) * latent_rms[k])`` from the training record (None without one), ``K`` the rows
    kept (``kept``, default all): the same total rounding noise however many rows remain (a
    cut model's own error is larger, so the rounding costs it less than 2 %).
    ``basis_step`` 0.05, the default, measured +2.0 % unseen error on samba (docs/models.md)."""
    training = metadata.get("training", {})
    rms, err = row_rms(training), training.get("val_error")
    if rms is None or not isinstance(err, (int, float)) or not err > 0:
        return None
    r = np.maximum(rms, 1e-12)
    rows = r.size if kept is None else max(1, min(int(kept), r.size))
    return basis_step * (float(err) / scale) / (np.sqrt(rows) * r)


def compact_bundle(sections: Mapping[str, bytes], graphs: Mapping[str, bytes], flags: int,
                   metadata: Mapping[str, Any], scale: float, build: Callable[[dict, int], Any], *,
                   bits: int = 8, basis_step: float | None = 0.05,
                   max_decoder_bytes: int | None = None, components: int | None = None) -> Any:
    """The compact form of a bundle given as its stored ``sections``, inflated ``graphs``,
    ``flags``, ``metadata`` and normalisation ``scale``; ``build(sections, flags)`` makes the
    bundle object. The error the rounding adds is the decoder's to carry: error-bounded streams
    absorb it in their residual.

    ``max_decoder_bytes``: for a model that is its linear path alone (the correction not kept),
    keep only as many of the highest-energy components as fit its decoder-only form in that many
    bytes; the others are zeroed in the decoder and in the encoder, so their latent values are 0
    (and cost a stream almost nothing). Other models are returned compact but may stay larger.

    ``components``: keep exactly that many (a linear-only model; what a preview that weighs
    decoder bytes against latent bytes and error scans: ``vcm compress --mean-error``).
    """
    # The search sizes decoders only: each trial leaves the encoder out (its LZMA2 run on a
    # full-width int16 projection costs seconds), and the choice is built whole at the end.
    chosen: dict[int, tuple[float | None, int | None]] = {}

    def trial(step: float | None, keep: int | None) -> Any:
        out = build(*_compacted(sections, graphs, flags, metadata, scale, bits, step, keep, encoder=False))
        chosen[id(out)] = (step, keep)
        return out

    def whole(out: Any) -> Any:
        return build(*_compacted(sections, graphs, flags, metadata, scale, bits, *chosen[id(out)]))

    def make(keep: int | None) -> Any:
        return trial(basis_step, keep)

    training = metadata.get("training", {})
    rms = training.get("latent_rms")
    linear_only = str(training.get("correction", "")).startswith("off")
    keep = len(rms) if isinstance(rms, list) else 0
    if components is not None:
        if not linear_only or not 1 <= components <= keep:
            raise ValueError(f"components={components}: only a linear-only model with 1..{keep} "
                             "recorded components can be cut")
        out = make(components if components < keep else None)
        if max_decoder_bytes is None:
            return whole(out)
        keep = components
    else:
        out = make(None)
    if max_decoder_bytes is None or not linear_only:
        return whole(out)
    if components is not None:
        return whole(_cut_to(make, out, keep, keep, max_decoder_bytes, fixed=True)[0])
    total = len(rms) if isinstance(rms, list) else 0
    best, kept = _cut_to(make, out, keep, total, max_decoder_bytes)
    if basis_step is None or kept >= total:
        return whole(best)
    # Fewer bits per basis value buy more components under the same budget (as the
    # piecewise-rigid kind's compact does): each coarser rounding keeps the most components
    # that fit, and the one of least expected squared error per frame wins: the energy of the
    # components dropped plus the rounding noise, the same for any rows kept (basis_steps) and
    # growing with the square of the step: 3 V (step x val_error / scale)^2 / 12.
    energy = np.sort(row_rms(training) ** 2)[::-1]
    err = float(training.get("val_error", 0.0)) / scale
    counts = training.get("vertex_counts")
    values = 3 * int(counts[0]) if isinstance(counts, list) and counts else 0
    noise = values * (basis_step * err) ** 2 / 12

    def cost(k: int, factor: int) -> float:
        return float(energy[k:].sum()) + factor * factor * noise

    best_cost = cost(kept, 1)
    for factor in COARSER_BASIS_STEPS:
        def coarse(k: int | None, f: int = factor) -> Any:
            return trial(basis_step * f, k)

        cand, k = _cut_to(coarse, coarse(None), total, total, max_decoder_bytes)
        if cost(k, factor) < best_cost:
            best, best_cost = cand, cost(k, factor)
    return whole(best)


def _cut_to(make: Callable[[int | None], Any], out: Any, keep: int, total: int, max_decoder_bytes: int,
            fixed: bool = False) -> tuple[Any, int]:
    """``out`` (``keep`` rows) cut to the most highest-energy rows of ``total`` whose decoder fits
    ``max_decoder_bytes`` (``fixed``: never more than ``keep``); (the bundle, rows kept)."""
    while keep > 1 and len(out.decoder_only_bytes()) > max_decoder_bytes:
        size = len(out.decoder_only_bytes())
        # Bytes grow about linearly with the rows kept: aim under, then step down.
        keep = max(1, min(keep - 1, int(keep * max_decoder_bytes / size * 0.97)))
        out = make(keep)
    while not fixed and 0 < keep < total:
        trial = make(keep + 1)  # the estimate aims under: take back rows while they fit
        if len(trial.decoder_only_bytes()) > max_decoder_bytes:
            break
        out, keep = trial, keep + 1
    return out, keep


def _compacted(sections: Mapping[str, bytes], graphs: Mapping[str, bytes], flags: int,
               metadata: Mapping[str, Any], scale: float, bits: int, basis_step: float | None,
               keep: int | None, encoder: bool = True) -> tuple[dict[str, bytes], int]:
    """The sections and flags of the compact form (``encoder`` False: without the encoder and
    the sampling tables, for sizing decoders: the decoder-only bytes are the same)."""
    steps = basis_steps(metadata, scale, basis_step, keep) if basis_step is not None else None
    secs = dict(sections)
    graphs = dict(graphs)
    if not encoder:
        graphs.pop("encoder", None)
        for name in ("encoder", "hierarchy"):
            secs.pop(name, None)
    if keep is not None:
        dropped = np.argsort(-row_rms(metadata["training"]), kind="stable")[keep:]
        graphs["decoder"] = onnx_zero_slices(graphs["decoder"], {LINEAR_BASIS: (0, dropped)})
        if "encoder" in graphs:
            graphs["encoder"] = onnx_zero_slices(graphs["encoder"], {LINEAR_PROJECTION: (1, dropped)})
    for which, graph in graphs.items():
        # Only the decoder travels (embedded in streams, kept by archives): it gets ``bits``;
        # the encoder keeps 12 bits, so encoding adds almost no error.
        rows = {LINEAR_BASIS: steps} if steps is not None and which == "decoder" else None
        secs[which] = onnx_quantise(graph, bits if which == "decoder" else max(bits, 12), row_steps=rows)
    meta = json.loads(secs["meta"].decode("utf-8"))
    # The packed layout (docs/format-bundle.md §5): the template on a grid, the cells as
    # differences, the rest raw LZMA2 instead of zlib (samba: 511 KB -> see docs/models.md).
    topo = meta["topology"]
    corners = {"triangle": 3, "quad": 4, "tetra": 4, "edge": 2}.get(topo["kind"])
    template = np.frombuffer(secs["template"], "<f4").reshape(-1, 3)
    step = template_grid(metadata, template, basis_step, keep)
    secs["template"] = struct.pack("<d", step) + pack_grid(
        np.rint(template.astype(np.float64) / step).astype(np.int64) if step > 0
        else template.view("<i4").astype(np.int64))
    cells = np.frombuffer(secs["cells"], "<i4")
    sizes = np.frombuffer(secs["sizes"], "<i4") if corners is None and "sizes" in secs else None
    secs["cells"] = pack_cells(cells, corners)
    lifted = _lift_basis(secs["decoder"], MeshOrder(cells, corners, int(topo["n_vertices"]), sizes))
    if lifted is not None:
        secs["decoder"], secs["lin_basis"] = lifted
    for name in COMPRESSED_SECTIONS:
        if name in secs and name not in ("template", "cells"):
            secs[name] = lzma_pack(secs[name])
    meta["weights_dtype"] = f"int{bits} (per-tensor scale)" + (
        f", linear basis by row energy (step {basis_step:g})" if steps is not None else "")
    if keep is not None:
        meta["linear_components_kept"] = int(keep)
    if step > 0:
        meta["template_grid"] = step
    secs["meta"] = json.dumps(meta, sort_keys=True).encode("utf-8")
    return secs, (flags | FLAG_COMPACT | FLAG_PACKED) & ~FLAG_FLOAT16


def _lift_basis(graph: bytes, mesh: MeshOrder | None = None) -> tuple[bytes, bytes] | None:
    """The decoder graph with the bytes of its rounded linear basis (``ae.lin_basis__q``, int8
    or int16) zeroed in place, and the ``lin_basis`` section that restores them (docs/format-bundle.md
    §5): u64 offset of those bytes in the graph, u32 K, u32 D, u8 bytes per value, then
    ``pack_basis`` of the integers (given the ``mesh``, its neighbour prediction where that
    packs smaller). Differences along the vertex order are what LZMA2 cannot find inside the
    graph (dance: the basis 473 -> 389 KB). None where the graph has no such tensor or its bytes
    are not found exactly once."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load_from_string(graph)
    name = LINEAR_BASIS + "__q"
    q = next((numpy_helper.to_array(i) for i in model.graph.initializer if i.name == name), None)
    if q is None or q.ndim != 2 or q.dtype not in (np.int8, np.int16) or q.size < 4096:
        return None
    raw = q.astype(q.dtype.newbyteorder("<")).tobytes()
    at = graph.find(raw)
    if at < 0 or graph.find(raw, at + 1) >= 0:
        return None
    lifted = graph[:at] + bytes(len(raw)) + graph[at + len(raw):]
    head = struct.pack("<QIIB", at, q.shape[0], q.shape[1], q.dtype.itemsize)
    return lifted, head + pack_basis(q.astype(np.int16), mesh)


def template_grid(metadata: Mapping[str, Any], template: np.ndarray, basis_step: float | None,
                  kept: int | None) -> float:
    """The grid a compact bundle's template is rounded to (data units; 0: kept exact, as its
    float32 bits): ``basis_step * val_error / sqrt(K)``, ``K`` the basis rows kept, the step
    of a basis row whose latent value has unit RMS. Its rounding adds a noise of RMS ``step / 2``
    per vertex, ``1 / K`` of what the basis rounding adds (``basis_step * val_error / 2`` per
    vertex in all), so the error it adds is second order (docs/models.md). At least 2^-22 of the largest
    coordinate, so that float32 holds every grid point exactly; 0 without a training record."""
    training = metadata.get("training", {})
    err, rms = training.get("val_error"), training.get("latent_rms")
    if basis_step is None or not isinstance(err, (int, float)) or not err > 0 or not isinstance(rms, list):
        return 0.0
    rows = len(rms) if kept is None else max(1, min(int(kept), len(rms)))
    peak = float(np.abs(template).max()) if template.size else 0.0
    step = max(basis_step * float(err) / np.sqrt(max(rows, 1)), peak / 2**22)
    return float(step) if np.isfinite(step) and step > 0 else 0.0
