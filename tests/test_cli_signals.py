"""A `vcm compress` stopped by SIGTERM (a job scheduler, `kill`) leaves nothing behind: the
atomic writer's cleanup runs as on Ctrl-C, the exit status is 128 + 15, one line on stderr."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO


def test_sigterm_leaves_no_partial_output(tmp_path: Path) -> None:
    with np.load(DEMO) as z:
        pos, faces = z["positions"], z["faces"]
    # Long enough that the stream is still being written when the signal comes.
    big = np.concatenate([pos + np.float32(1e-3 * k) for k in range(40)])
    np.savez(tmp_path / "cache.npz", positions=big, faces=faces)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "vcm", "compress", str(tmp_path / "cache.npz"), "-o",
                             str(out / "s.vcm"), "--max-error", "0.01%", "--threads", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(out.glob(".*.part")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if proc.poll() is not None:
        pytest.skip("compress finished before its temporary file was seen")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert err.strip().splitlines()[-1] == "vcm: terminated; no output was written", err
    assert "Traceback" not in err
    assert list(out.iterdir()) == []
