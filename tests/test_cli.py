"""The command line: info/convert on real files, and one-line errors with exit status 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO, assert_user_error, run, write_obj

from vcm.cli.main import main


@pytest.fixture()
def tiny_frames(tmp_path: Path) -> list[Path]:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    return [write_obj(tmp_path / f"{i}.obj", v + 0.1 * i, f) for i in range(1, 4)]


def test_version_and_help() -> None:
    code, out, _ = run("--version")
    assert code == 0 and "vcm" in out
    code, top, _ = run("--help")
    assert code == 0
    # Every command is registered and documented, not just the ones someone thought to list.
    assert {"info", "convert", "train", "compress", "decompress", "archive", "encode", "decode",
            "latents", "mix", "interpolate", "bench"} <= set(main.commands)
    for cmd in main.commands:
        assert cmd in top, cmd
        code, out, _ = run(cmd, "--help")
        assert code == 0 and "Example" in out, cmd


def test_info_json_on_bundled_cache() -> None:
    code, out, _ = run("info", DEMO, "--json")
    assert code == 0
    data = json.loads(out)
    assert data["frames"] == 121 and data["vertices"] == 2145 and data["cells"] == 4096
    assert data["cell_kind"] == "triangle" and data["boundary_edges"] == 192
    assert len(data["topology_hash"]) == 64


def test_convert_npz_pc2_obj_roundtrip_is_exact(tmp_path: Path) -> None:
    with np.load(DEMO) as z:
        positions, faces = z["positions"][:5], z["faces"]
    src = tmp_path / "five.npz"
    np.savez(src, positions=positions, faces=faces)
    assert run("convert", src, "-o", tmp_path / "c.pc2")[0] == 0
    assert (tmp_path / "c.obj").is_file()
    assert run("convert", tmp_path / "c.pc2", "-t", tmp_path / "c.obj", "-o", tmp_path / "frames")[0] == 0
    assert run("convert", tmp_path / "frames", "-o", tmp_path / "back.npz")[0] == 0
    with np.load(tmp_path / "back.npz") as z:
        np.testing.assert_array_equal(z["positions"], positions)
        np.testing.assert_array_equal(z["cells"], faces)
    _, a, _ = run("info", src, "--json")
    _, b, _ = run("info", tmp_path / "frames", "--json")
    assert json.loads(a)["topology_hash"] == json.loads(b)["topology_hash"]


def test_missing_file(tmp_path: Path) -> None:
    assert_user_error(["info", tmp_path / "nope.obj"], "nope.obj")


def test_unknown_extension(tmp_path: Path) -> None:
    p = tmp_path / "mesh.xyz"
    p.write_text("1 2 3\n")
    assert_user_error(["info", p], "mesh.xyz")


def test_vertex_count_mismatch_names_the_frame(tiny_frames: list[Path]) -> None:
    bad = tiny_frames[2]
    write_obj(bad, np.zeros((5, 3)), np.array([[0, 1, 2]]))
    assert_user_error(["info", *tiny_frames], "3.obj", "vertices")


def test_nan_position_names_the_frame(tiny_frames: list[Path]) -> None:
    v = np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    write_obj(tiny_frames[1], v, [[0, 1, 2], [1, 3, 2]])
    assert_user_error(["info", *tiny_frames], "2.obj")


def test_truncated_pc2(tmp_path: Path) -> None:
    src = tmp_path / "five.npz"
    with np.load(DEMO) as z:
        np.savez(src, positions=z["positions"][:3], faces=z["faces"])
    assert run("convert", src, "-o", tmp_path / "c.pc2")[0] == 0
    data = (tmp_path / "c.pc2").read_bytes()
    (tmp_path / "c.pc2").write_bytes(data[:-7])
    assert_user_error(["info", tmp_path / "c.pc2", "-t", tmp_path / "c.obj"], "c.pc2")


def test_pc2_without_topology(tmp_path: Path) -> None:
    src = tmp_path / "five.npz"
    with np.load(DEMO) as z:
        np.savez(src, positions=z["positions"][:3], faces=z["faces"])
    assert run("convert", src, "-o", tmp_path / "c.pc2")[0] == 0
    assert_user_error(["info", tmp_path / "c.pc2"], "--topology")


def test_failed_convert_leaves_no_output(tiny_frames: list[Path], tmp_path: Path) -> None:
    write_obj(tiny_frames[2], np.zeros((5, 3)), np.array([[0, 1, 2]]))
    out = tmp_path / "out.npz"
    assert_user_error(["convert", *tiny_frames, "-o", out], "3.obj")
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".vcm-")]


def test_corrupt_stream_is_one_line(tmp_path: Path) -> None:
    p = tmp_path / "x.vcm"
    p.write_bytes(b"VCM\x00garbage")
    assert_user_error(["info", p], "x.vcm")
    assert_user_error(["decompress", p, "-o", tmp_path / "out"], "x.vcm")
    assert not (tmp_path / "out").exists()


def test_bad_option_values(tiny_frames: list[Path], tmp_path: Path) -> None:
    assert_user_error(["compress", *tiny_frames, "-o", tmp_path / "a.vcm", "--lossy"], "-m")
    assert_user_error(["compress", *tiny_frames, "-o", tmp_path / "a.vcm", "--train", "--max-error",
                       "-1"], "error bound")
    assert_user_error(["compress", *tiny_frames, "-o", tmp_path / "a.vcm", "--max-error", "x%"],
                      "error bound")
    assert not (tmp_path / "a.vcm").exists()


def test_compress_without_a_model_is_bounded_and_self_contained(tiny_frames: list[Path],
                                                                 tmp_path: Path) -> None:
    import numpy as np

    from vcm.formats import read_sequence
    from vcm.pipeline import default_max_error

    code, out, err = run("compress", *tiny_frames, "-o", tmp_path / "a.vcm")
    assert code == 0, err
    seq = read_sequence(tiny_frames)
    e = default_max_error(*seq.bbox())
    assert f"within {e:.4g}" in out and "model: none" in out
    code, _, err = run("decompress", tmp_path / "a.vcm", "-o", tmp_path / "back.npz")
    assert code == 0, err
    back = read_sequence([tmp_path / "back.npz"])
    assert back.topology.hash() == seq.topology.hash()
    assert np.abs(back.positions.astype(np.float64) - seq.positions).max() <= e


@pytest.mark.parametrize("content,needle", [
    (None, "cannot read architecture file"),
    ("{not json", "invalid architecture file"),
    ('{"chanels": [8]}', "unknown model config keys: chanels"),
    ('{"seam_levels": -1}', "seam_levels must be >= 0"),
    ("[1, 2]", "expected a table"),
])
def test_train_bad_architecture_file_is_one_line(tiny_frames: list[Path], tmp_path: Path,
                                                 content, needle) -> None:
    pytest.importorskip("torch")  # `vcm train` loads the training code before the file
    cfg = tmp_path / "arch.json"
    if content is not None:
        cfg.write_text(content)
    out = tmp_path / "m.vcmm"
    assert_user_error(["train", *tiny_frames, "-o", out, "--config", cfg], needle, str(cfg))
    assert not out.exists()


def test_train_reads_toml_architecture(tiny_frames: list[Path], tmp_path: Path) -> None:
    pytest.importorskip("torch")
    cfg = tmp_path / "arch.toml"
    cfg.write_text('channels = [8]\nbasis_size = 4\nlatent_channels = 6\nn_blocks = 1\n')
    out = tmp_path / "m.vcmm"
    code, stdout, err = run("train", *tiny_frames, "-o", out, "--config", cfg, "--epochs", "1")
    assert code == 0, err
    from vcm.models.bundle import ModelBundle

    b = ModelBundle.load(out)
    assert b.metadata["config"]["channels"] == [8] and b.latent_channels == 6
