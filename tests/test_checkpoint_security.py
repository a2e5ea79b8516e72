"""Training checkpoints are untrusted input: loading one never runs pickle code (issue 9)."""

from __future__ import annotations

import io
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from vcm.cli.main import main  # noqa: E402
from vcm.errors import InputError  # noqa: E402
from vcm.models import checkpoint as ckpt  # noqa: E402
from vcm.models.config import ModelConfig  # noqa: E402
from vcm.models.training import Trainer  # noqa: E402

SMALL = ModelConfig(channels=[8, 16], latent_channels=6, target_latent_vertices=4)


class _Payload:
    """Unpickling this creates ``marker`` (through the same mechanism a shell command uses)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def _evil_pickle(path: Path, marker: Path) -> Path:
    path.write_bytes(pickle.dumps({"kind": "vcm-train-checkpoint", "x": _Payload(marker)}))
    return path


def _evil_torch(path: Path, marker: Path) -> Path:
    buf = io.BytesIO()
    torch.save({"kind": "vcm-train-checkpoint", "x": _Payload(marker)}, buf)
    path.write_bytes(buf.getvalue())
    return path


def _grid(nx: int = 8, ny: int = 7, t: int = 12) -> tuple[np.ndarray, object]:
    from helpers import grid_topology

    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    base = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    frames = []
    for i in range(t):
        p = base.copy()
        p[:, 2] = rng.uniform(-0.2, 0.2) * np.sin(2 * np.pi * (u.ravel() + i / t))
        frames.append(p)
    return np.asarray(frames, np.float32), grid_topology(nx, ny)


@pytest.mark.parametrize("make", [_evil_pickle, _evil_torch])
def test_payload_is_live_but_never_runs_on_load(tmp_path: Path, make) -> None:
    # Control: the payload really does create its marker when unpickled (in a child process).
    live = make(tmp_path / "live.ckpt", tmp_path / "live-marker")
    loader = ("import pickle, sys; pickle.load(open(sys.argv[1], 'rb'))" if make is _evil_pickle
              else "import sys, torch; torch.load(sys.argv[1], weights_only=False)")
    subprocess.run([sys.executable, "-c", loader, str(live)], check=True,
                   cwd=Path(__file__).parent)
    assert (tmp_path / "live-marker").exists()

    marker = tmp_path / "marker"
    evil = make(tmp_path / "evil.ckpt", marker)
    with pytest.raises(InputError, match="pickle"):
        ckpt.load(evil, torch.from_numpy)
    p, topo = _grid()
    tr = Trainer(p, topo, SMALL, batch_size=4)
    with pytest.raises(InputError) as info:
        tr.load_checkpoint(evil)
    assert str(evil) in str(info.value) and "\n" not in str(info.value)
    assert not marker.exists()


def test_cli_resume_refuses_pickle_with_one_line(tmp_path: Path) -> None:
    p, topo = _grid()
    frames = tmp_path / "seq.npz"
    np.savez(frames, positions=p, faces=topo.cells.astype(np.int32))
    marker = tmp_path / "marker"
    for make in (_evil_pickle, _evil_torch):
        evil = make(tmp_path / f"evil-{make.__name__}.ckpt", marker)
        out = tmp_path / "m.vcmm"
        res = CliRunner().invoke(main, ["train", str(frames), "-o", str(out), "--epochs", "1",
                                        "--resume", str(evil)], catch_exceptions=False)
        assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
        lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith("vcm: ")]
        assert len(lines) == 1 and res.stderr.strip().endswith(lines[0]), res.stderr
        assert "pickle" in lines[0] and str(evil) in lines[0]
        assert "Traceback" not in res.stderr
        assert not marker.exists() and not out.exists()


@pytest.mark.slow  # trains two epochs, then one more
def test_real_checkpoint_resumes_and_round_trips(tmp_path: Path) -> None:
    p, topo = _grid()
    ck = tmp_path / "ck.ckpt"
    a = Trainer(p, topo, SMALL, batch_size=4, seed=2)
    a.fit(epochs=2, progress=False, checkpoint=ck)
    with zipfile.ZipFile(ck) as zf:  # the documented layout: JSON first, then raw arrays
        names = zf.namelist()
        assert names[0] == "checkpoint.json"
        assert all(n.startswith("arrays/") and n.endswith(".npy") for n in names[1:])
        assert all(i.compress_type == zipfile.ZIP_STORED for i in zf.infolist())
    b = Trainer(p, topo, SMALL, batch_size=4, seed=2)
    b.load_checkpoint(ck)
    assert (b.epoch, b.step, b.best_epoch) == (a.epoch, a.step, a.best_epoch)
    assert b.best_val == a.best_val and b.history.rows == a.history.rows
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    sa, sb = a.opt.state_dict(), b.opt.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    for i, st in sa["state"].items():
        for k, v in st.items():
            assert torch.equal(v, sb["state"][i][k]), (i, k)
    assert torch.equal(a._gen.get_state(), b._gen.get_state())
    b.fit(epochs=3, progress=False)
    assert b.epoch == 3


def test_tampered_checkpoints_are_one_line_errors(tmp_path: Path) -> None:
    p, topo = _grid()
    ck = tmp_path / "ck.ckpt"
    tr = Trainer(p, topo, SMALL, batch_size=4)
    tr.save_checkpoint(ck)
    with zipfile.ZipFile(ck) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}

    def rewrite(name: str, edit) -> Path:
        out = tmp_path / f"bad-{name}.ckpt"
        with zipfile.ZipFile(out, "w") as zf:
            for n, data in members.items():
                zf.writestr(n, edit(n, data))
        return out

    # An array header that claims far more elements than the member holds: refused unbuilt.
    def huge(n, data):
        if n != "arrays/0.npy":
            return data
        hdr = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            hdr, {"descr": "<f4", "fortran_order": False, "shape": (1 << 40,)})
        return hdr.getvalue() + b"\0" * 16

    def obj_dtype(n, data):
        if n != "arrays/0.npy":
            return data
        hdr = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            hdr, {"descr": "|O", "fortran_order": False, "shape": (1,)})
        return hdr.getvalue() + pickle.dumps([1])

    cases = {
        "huge": (rewrite("huge", huge), "oversized"),
        "object": (rewrite("object", obj_dtype), "dtype"),
        "version": (rewrite("version", lambda n, d: d.replace(b'"version": 2',
                                                              b'"version": 99')), "version"),
        "text": (tmp_path / "t.ckpt", "not a vcm training checkpoint"),
        "deep": (rewrite("deep", lambda n, d: d if n != "checkpoint.json" else (
            b'{"format": "vcm-train-checkpoint", "version": 2, "state": '
            + b'[' * 200000 + b']' * 200000 + b'}')), "bad checkpoint metadata"),
    }
    (tmp_path / "t.ckpt").write_text("hello")
    for name, (path, needle) in cases.items():
        with pytest.raises(InputError) as info:
            Trainer(p, topo, SMALL, batch_size=4).load_checkpoint(path)
        msg = str(info.value)
        assert needle in msg and str(path) in msg and "\n" not in msg, (name, msg)
