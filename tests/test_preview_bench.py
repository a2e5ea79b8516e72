"""``vcm bench``'s rate-distortion curves: every codec on one plot, errors spanning the range
asked for, and the model / basis counted once over ``--frames-per-topology`` frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import grid_triangles, run, wave_sequence

import vcm.pipeline as pipeline
from vcm.codec.bench import RD_ERRORS_QUICK
from vcm.codec.topology_section import encode_topology
from vcm.formats import MeshSequence, Topology

bench = pipeline.bench


def _rows(prefix: Path) -> tuple[dict, list[dict]]:
    report = json.loads(prefix.with_name(prefix.name + ".json").read_text())
    return report, report["rows"]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> tuple[MeshSequence, Path, Path]:
    d = tmp_path_factory.mktemp("rd")
    topology = Topology(24 * 16, "triangle", grid_triangles(24, 16))
    seq = MeshSequence.from_arrays(wave_sequence(30), topology)
    bench(seq, output_prefix=d / "own", quick=True, title="wave")
    bench(seq, output_prefix=d / "many", quick=True, title="wave", frames_per_topology=3000)
    return seq, d / "own", d / "many"


def test_every_codec_is_on_the_plot(two_runs) -> None:
    _, own, _ = two_runs
    assert own.with_name("own.png").read_bytes()[:4] == b"\x89PNG"
    report, rows = _rows(own)
    names = {r["codec"] for r in rows}
    expected = {"vcm (no model)", "Draco (per frame)", "PCA", "Delta"}
    assert expected <= names and any(n.startswith("vcm + PCA K=") for n in names)
    for name in ("SZ3", "ZFP"):  # installed, or named as missing in the report
        assert name in names or f"{name} skipped" in report["description"]
    # The model-free coder's points sit at (just under) the mean errors the curves aim at.
    pct = sorted(r["mean_error_pct"] for r in rows if r["codec"] == "vcm (no model)")
    assert len(pct) == len(RD_ERRORS_QUICK)
    for got, aim in zip(pct, RD_ERRORS_QUICK, strict=True):
        assert 0.8 * aim <= got <= 1.1 * aim, (got, aim)


def test_frames_per_topology_spreads_the_side_bytes(two_runs) -> None:
    seq, own, many = two_runs
    r_own, rows_own = _rows(own)
    r_many, rows_many = _rows(many)
    assert r_own["amortise_frames"] == seq.n_frames and r_many["amortise_frames"] == 3000
    with_side = 0
    for a, b in zip(rows_own, rows_many, strict=True):
        assert (a["codec"], a["setting"], a["bytes"]) == (b["codec"], b["setting"], b["bytes"])
        t, v = a["frames"], a["vertices"]
        for row, n in ((a, seq.n_frames), (b, 3000)):
            expect = 8.0 * (row["bytes"] + row["side_bytes"] * t / n) / (t * v)
            assert row["bpvf_amortised"] == pytest.approx(expect)
        if a["side_bytes"]:
            with_side += 1
            assert b["bpvf_amortised"] < a["bpvf_amortised"]
            # Over the sequence's own frames, the test frames carry their share of the basis.
            assert a["bpvf_amortised"] - a["bpvf"] == pytest.approx(8.0 * a["side_bytes"] / (seq.n_frames * v))
        else:
            assert a["bpvf_amortised"] == b["bpvf_amortised"] == a["bpvf"]
    assert with_side >= 2  # vcm + PCA and PCA alone


def test_the_mesh_is_counted_once_like_a_model(two_runs) -> None:
    seq, own, _ = two_runs
    report, rows = _rows(own)
    mesh = len(encode_topology(seq.topology))
    assert report["mesh_counted_once"] == mesh > 0
    for r in rows:
        if r["codec"] in ("vcm (no model)", "Delta", "SZ3", "ZFP"):
            assert r["side_bytes"] == mesh and "mesh in side bytes" in r["note"]
        elif r["codec"] == "Draco (per frame)":  # its mesh is in every frame's bytes
            assert r["side_bytes"] == 0
        elif r["codec"] == "PCA":
            assert r["side_bytes"] > mesh


def test_cli_bench_refuses_a_bad_frame_count(tmp_path: Path) -> None:
    src = tmp_path / "w.npz"
    np.savez(src, positions=wave_sequence(6), faces=grid_triangles(24, 16))
    code, _, err = run("bench", src, "-o", tmp_path / "b", "--frames-per-topology", "0")
    assert code == 2 and "frames-per-topology" in err
    assert not (tmp_path / "b.png").exists()

