"""What a fresh ``vcm compress`` / ``vcm decompress`` process loads (issue 16: no pause a user
sees on every run): the codec path imports no model or mesh library, and a progress bar that
nobody sees (stderr not a terminal) does not import tqdm."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from helpers import DEMO

#: Packages the model-free codec path must not import (seconds of start-up between them).
HEAVY = ("torch", "scipy", "onnxruntime", "trimesh", "meshio", "pxr", "dask", "matplotlib", "tqdm")

_DRIVER = """
import json, sys
from vcm.cli.main import main
try:
    main(sys.argv[1:], standalone_mode=False)
finally:
    print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))
"""


def _loaded_by(*args: object) -> list[str]:
    """The HEAVY modules a fresh ``vcm ARGS`` process imported (stderr a pipe, not a tty)."""
    proc = subprocess.run([sys.executable, "-c", _DRIVER.format(heavy=HEAVY), *map(str, args)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_codec_commands_import_no_heavy_package(tmp_path: Path) -> None:
    with np.load(DEMO) as z:
        np.savez(tmp_path / "in.npz", positions=z["positions"][:6], faces=z["faces"])
    stream = tmp_path / "s.vcm"
    assert _loaded_by("compress", tmp_path / "in.npz", "-o", stream) == []
    assert stream.stat().st_size > 0
    assert _loaded_by("decompress", stream, "-o", tmp_path / "out.npz") == []
    assert _loaded_by("decompress", stream, "-o", tmp_path / "frames", "--frames", "2:4") == []
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == ["frame_00003.obj", "frame_00004.obj"]
    with np.load(tmp_path / "out.npz") as z:
        assert z["positions"].shape == (6, 2145, 3)


def test_no_progress_bar_in_a_pipe(tmp_path: Path) -> None:
    """A log gets the one result line, not tqdm's carriage-return redraws."""
    with np.load(DEMO) as z:
        np.savez(tmp_path / "in.npz", positions=z["positions"][:4], faces=z["faces"])
    for args in (["compress", tmp_path / "in.npz", "-o", tmp_path / "s.vcm"],
                 ["decompress", tmp_path / "s.vcm", "-o", tmp_path / "o.npz"]):
        proc = subprocess.run([sys.executable, "-m", "vcm", *map(str, args)], capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert "\r" not in proc.stderr and "it/s" not in proc.stderr and "frame/s" not in proc.stderr
