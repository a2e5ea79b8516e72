"""The stream breakdown of benchmarks/bench_rate_breakdown.py: its parts tile the file, the
intra/inter split adds up, and the tables render from its JSON (small synthetic sheet, fast)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import grid_faces, wave_sequence

from vcm.codec import CodecParams, compress
from vcm.formats.topology import CellKind, Topology

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_rate_breakdown as rb  # noqa: E402


@pytest.fixture(scope="module")
def sheet() -> tuple[np.ndarray, Topology]:
    return wave_sequence(40, 12, 10), Topology(120, CellKind.TRIANGLE, grid_faces(12, 10))


@pytest.mark.parametrize("bound", [0.002, 0.0])
def test_parts_tile_the_stream(sheet, tmp_path: Path, bound: float) -> None:
    x, topo = sheet
    path = tmp_path / "s.vcm"
    compress(x, None, path, CodecParams(max_error=bound, chunk_frames=16), topology=topo)
    b = rb.breakdown(path)
    assert b["bytes"] == path.stat().st_size
    assert sum(b[p] for p in ("header", "model", "topology", "chunk side", "data")) == b["bytes"]
    assert b["chunks"] == 3 and len(b["chunk_data"]) == 3 and b["model"] == 0
    assert b["topology"] > 16 and b["data"] > 0
    # Kernel modes carry mode fields beyond the 20-byte record head; none is counted as data.
    assert b["chunk side"] >= 3 * (20 + 2)


def test_intra_split_and_its_estimate(sheet, tmp_path: Path) -> None:
    x, topo = sheet
    row = rb._with_intra(x, topo, 0.002, tmp_path / "s.vcm")
    b = row["breakdown"]
    assert b["intra"] + b["inter"] == b["data"]
    assert 0 < b["intra"] < b["data"]
    # A first frame costs more than an average later frame of a smooth sequence.
    assert b["intra_per_frame"] > b["inter"] / (len(x) - b["chunks"])
    assert row["max_error"] <= 0.002


def test_motion_stats_and_chunk_fields() -> None:
    still = np.zeros((5, 4, 3), np.float32)
    assert rb._motion_stats(still, 0.1) == (1.0, 0.0)
    zero, entropy = rb._motion_stats(np.random.default_rng(0).normal(size=(6, 50, 3)).astype(np.float32), 0.01)
    assert zero < 0.2 and entropy > 3
    # Mode 4 (grid-first): kind, mode, f64 step, three u8, u32 size, data.
    payload = bytes([8, 4]) + bytes(8) + bytes(3) + (5).to_bytes(4, "little") + bytes(5)
    assert rb._chunk_data_split(payload) == (17, 5)
    v4 = bytes([8, 4]) + bytes(8) + bytes(3) + (13).to_bytes(4, "little") + bytes(13)
    assert rb._chunk_data_split(v4, 4) == (25, 5)  # the two u32 substream lengths are side bytes
    assert rb._chunk_data_split(bytes([6, 2, 1, 2, 3])) == (2, 3)  # an older mode: all data


def test_tables_render_from_a_result(sheet, tmp_path: Path, monkeypatch) -> None:
    """render_tables on a hand-made result: every table present, a ratio over target in bold."""
    x, topo = sheet
    T, V = x.shape[:2]
    vcm = rb._with_intra(x, topo, 0.002, tmp_path / "s.vcm")
    s = {"frames": T, "vertices": V, "cells": topo.n_cells, "draco11": {"bytes": vcm["bytes"]},
         "bounds": {b: {"max_error": 0.002, "pct": 0.1, "zero_share": 0.5, "delta_entropy": 1.0,
                        "vcm": vcm, "sz3": {"bytes": vcm["bytes"] // 2, "choice": "[T,V,3] LORENZO_REG"}}
                    for b in rb.BOUNDS},
         "lossless": {"vcm": vcm, "fpzip": {"bytes": vcm["bytes"], "choice": "[T,V,3]"}}}
    md = rb.render_tables({"date": "d", "machine": "m", "load": "1", "commit": "c", "quick": True,
                           "sets": {"sheet": s}})
    assert "| sheet | 40 x 120 |" in md and "**1.00**" in md and "**2.00**" in md
    for title in ("## Lossless", "## Where the bits go", "SZ3's best"):
        assert title in md


def test_predictor_study_orders_the_predictors_on_noise() -> None:
    """Positions jittering around fixed points: interpolation leaves the least to code, linear
    extrapolation the most (residual variances 1.5, 2 and 6 times the jitter's)."""
    x = np.random.default_rng(1).normal(scale=1.0, size=(65, 300, 3)).astype(np.float32)
    st = rb.predictor_study(x, 0.05)
    assert st["interpolation"] < st["order 1"] < st["order 2"]
    assert rb.predictor_study(np.zeros((9, 4, 3), np.float32), 0.1) == {
        "order 1": 0.0, "order 2": 0.0, "interpolation": 0.0}
