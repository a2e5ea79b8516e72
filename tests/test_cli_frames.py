"""Frame files users can find (issue 20.7): decoded files carry their frame's number in the
sequence (``--first-frame``, ``--name``); ``--threads`` and ``--lossless`` on the command line."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO, assert_user_error, run, write_obj

from vcm.formats import read_sequence
from vcm.formats.frames import first_frame_number, frame_file_names
from vcm.pipeline import lossless_available


@pytest.fixture(scope="module")
def stream(tmp_path_factory) -> Path:
    """The demo cache's first 40 frames as a stream (chunks of 16, so a range crosses chunks)."""
    tmp = tmp_path_factory.mktemp("frames")
    cut = tmp / "cut.npz"
    seq = read_sequence(DEMO)
    np.savez(cut, positions=seq.read(0, 40), faces=seq.topology.cells)
    out = tmp / "s.vcm"
    code, _, err = run("compress", cut, "-o", out, "--chunk", "16", "--threads", "2")
    assert code == 0, err
    return out


def test_a_range_keeps_the_numbers_of_the_whole_sequence(stream: Path, tmp_path: Path) -> None:
    full, part = tmp_path / "full", tmp_path / "part"
    assert run("decompress", stream, "-o", full)[0] == 0
    code, out, err = run("decompress", stream, "-o", part, "--frames", "10:20", "--threads", "1")
    assert code == 0, err
    names = sorted(os.listdir(part))
    assert names == [f"frame_{n:05d}.obj" for n in range(11, 21)]
    assert "frame_00011.obj ... frame_00020.obj" in out
    for n in names:  # the same frame under the same name as in the full decode
        assert (part / n).read_bytes() == (full / n).read_bytes()


def test_first_frame_and_name_pattern(stream: Path, tmp_path: Path) -> None:
    out = tmp_path / "shot"
    code, _, err = run("decompress", stream, "-o", out, "--frames", "0:3", "--first-frame", "1001",
                       "--name", "shot_{frame:04d}.ply")
    assert code == 0, err
    assert sorted(os.listdir(out)) == ["shot_1001.ply", "shot_1002.ply", "shot_1003.ply"]
    assert (out / "shot_1001.ply").read_bytes().startswith(b"ply")
    zero = tmp_path / "zero"
    assert run("decompress", stream, "-o", zero, "--frames", "38:40", "--first-frame", "0")[0] == 0
    assert sorted(os.listdir(zero)) == ["frame_00038.obj", "frame_00039.obj"]


@pytest.mark.parametrize("name, needle", [
    ("shot.obj", "{frame}"),
    ("shot_{f}.obj", "{frame}"),
    ("shot_{frame:s}.obj", "--name"),
    ("sub/shot_{frame}.obj", "without a folder"),
    ("shot_{frame}.npz", "per-frame extension"),
    ("shot_{frame}_{take}.obj", "no other field"),
    ("shot_{frame.real}.obj", "{frame}"),
    ("shot_{frame:0999999999d}.obj", "at most 255"),
])
def test_bad_name_patterns_are_one_error_and_no_output(stream: Path, tmp_path: Path, name: str,
                                                       needle: str) -> None:
    out = tmp_path / "bad"
    assert_user_error(["decompress", stream, "-o", out, "--name", name], needle)
    assert not out.exists()


def test_name_needs_a_folder_and_a_matching_format(stream: Path, tmp_path: Path) -> None:
    assert_user_error(["decompress", stream, "-o", tmp_path / "x.npz", "--name", "f{frame}.obj"], "folder")
    assert_user_error(["decompress", stream, "-o", tmp_path / "d", "--name", "f{frame}.obj", "--format", "ply"],
                      "disagree")
    # Distinct numbers in a 'd' format never collide; a rounding format does.
    assert_user_error(["decompress", stream, "-o", tmp_path / "e", "--name", "f{frame:.0e}.obj",
                       "--first-frame", "100"], "same file name")


def test_frame_file_names() -> None:
    assert frame_file_names(3, ".obj") == ["frame_00001.obj", "frame_00002.obj", "frame_00003.obj"]
    assert frame_file_names(2, ".obj", first_frame=99999)[-1] == "frame_100000.obj"
    assert frame_file_names(2, ".ply", 7, "s.{frame:03d}.ply") == ["s.007.ply", "s.008.ply"]


def test_convert_names_frames_too(tmp_path: Path) -> None:
    src = tmp_path / "cut.npz"
    seq = read_sequence(DEMO)
    np.savez(src, positions=seq.read(0, 3), faces=seq.topology.cells)
    out = tmp_path / "frames"
    assert run("convert", src, "-o", out, "--name", "cloth.{frame:04d}.off", "--first-frame", "0")[0] == 0
    assert sorted(os.listdir(out)) == ["cloth.0000.off", "cloth.0001.off", "cloth.0002.off"]
    assert_user_error(["convert", src, "-o", out], "not empty", "--force")


def test_lossless_on_the_command_line(stream: Path, tmp_path: Path) -> None:
    src = tmp_path / "cut.npz"
    seq = read_sequence(DEMO)
    np.savez(src, positions=seq.read(0, 20), faces=seq.topology.cells)
    out = tmp_path / "l.vcm"
    if not lossless_available():
        assert_user_error(["compress", src, "-o", out, "--lossless"], "lossless")
        pytest.skip("this codec has no lossless mode yet")
    code, text, err = run("compress", src, "-o", out, "--lossless")
    assert code == 0 and "lossless" in text, err
    back = tmp_path / "back.npz"
    assert run("decompress", out, "-o", back)[0] == 0
    assert read_sequence(back).positions.tobytes() == seq.read(0, 20).tobytes()
    assert_user_error(["compress", src, "-o", tmp_path / "m.vcm", "--lossless", "--max-error", "0.1"],
                      "--max-error")


def test_convert_keeps_the_numbers_of_numbered_inputs(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    tri = [[0, 1, 2]]
    for n in (0, 1, 2):
        write_obj(src / f"shot_{n:04d}.obj", np.eye(3) * (n + 1), tri)
    out = tmp_path / "out"
    assert run("convert", src, "-o", out, "--format", "ply")[0] == 0
    assert sorted(os.listdir(out)) == ["frame_00000.ply", "frame_00001.ply", "frame_00002.ply"]
    (src / "shot_0002.obj").rename(src / "shot_0005.obj")  # a gap: numbering from 1
    again = tmp_path / "again"
    assert run("convert", src, "-o", again)[0] == 0
    assert sorted(os.listdir(again)) == ["frame_00001.obj", "frame_00002.obj", "frame_00003.obj"]
    assert first_frame_number(["a.tar.xz[frames/7.obj]", "a.tar.xz[frames/8.obj]"]) == 7
    assert first_frame_number(["cache.npz (frame 0)"]) is None
