"""The models' shared pieces (issue 20, 18): the safe-NPY reader, the one model loader,
TrainSettings, the choice of the linear start, and per-row basis rounding in compact bundles.
None of these tests trains a network."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from helpers import grid_positions, grid_topology

from vcm.errors import StreamError
from vcm.formats.safe_npy import NpyError, read_npy, read_npz


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _header(descr: str, shape: tuple[int, ...], fortran: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": fortran, "shape": shape})
    return buf.getvalue()


# --------------------------------------------------------------------------- safe NPY
def test_read_npy_round_trips_c_and_fortran_order():
    a = np.arange(12, dtype="<f4").reshape(3, 4)
    assert np.array_equal(read_npy(_npy(a)), a)
    f = np.asfortranarray(a)
    assert np.array_equal(read_npy(_npy(f)), a)
    with pytest.raises(NpyError, match="Fortran"):
        read_npy(_npy(f), allow_fortran=False)


@pytest.mark.parametrize("data, needle", [
    (_header("<f4", (1 << 40,)) + b"\0" * 16, "oversized"),     # a header that claims 4 TB
    (_header("<f4", (4,)) + b"\0" * 15, "truncated"),           # one byte short
    (_header("|O", (1,)) + b"\0" * 8, "object dtype"),          # a pickle
    (b"\x93NUMPY\x09\x00" + b"\0" * 8, "version"),              # unknown .npy version
    (b"not an npy at all", "not a .npy"),
])
def test_read_npy_refuses_what_it_cannot_trust(data, needle):
    with pytest.raises(NpyError, match=needle):
        read_npy(data)


def test_read_npy_dtype_allow_list():
    with pytest.raises(NpyError, match="dtype"):
        read_npy(_npy(np.zeros(3, "<c8")), dtypes={"<f4"})
    assert read_npy(_npy(np.zeros(3, "<f4")), dtypes={"<f4"}).shape == (3,)


def test_read_npz_caps_members_and_bytes():
    buf = io.BytesIO()
    np.savez_compressed(buf, a=np.zeros(1000, np.float32), b=np.ones(10, np.int64))
    data = buf.getvalue()
    out = read_npz(data, 1 << 20, 4)
    assert set(out) == {"a", "b"} and out["b"].sum() == 10
    with pytest.raises(NpyError, match="members"):
        read_npz(data, 1 << 20, 1)
    with pytest.raises(NpyError, match="cap"):
        read_npz(data, 2000, 4)  # 4 KB of zeros inflate past a 2 KB cap
    with pytest.raises(NpyError, match="damaged"):
        read_npz(b"PK\x03\x04junk", 1 << 20, 4)
    other = io.BytesIO()
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("evil.pkl", b"\x80\x04N.")
    with pytest.raises(NpyError, match="not a .npy"):
        read_npz(other.getvalue(), 1 << 20, 4)


# --------------------------------------------------------------------------- the loader
def test_one_loader_for_both_kinds(tmp_path):
    from vcm.models import pca_bundle
    from vcm.models.container import pack_sections
    from vcm.models.loader import load_model

    topo = grid_topology(6, 5)
    base = grid_positions(6, 5)
    frames = np.stack([base + 0.01 * t * np.sin(base) for t in range(8)]).astype(np.float32)
    pca = pca_bundle.PCABundle.fit(frames, topo, 3)
    path = tmp_path / "p.vcmm"
    pca.save(path)
    for src in (path, path.read_bytes()):
        m = load_model(src)
        assert isinstance(m, pca_bundle.PCABundle) and m.k == 3
    # The old name is the same door.
    assert pca_bundle.load_model(path.read_bytes()).decoder_hash == pca.decoder_hash
    # A bundle of no known kind's sections: one error naming what is missing.
    with pytest.raises(StreamError, match="lacks section"):
        load_model(pack_sections({"meta": b"{}"}), "x.vcmm")
    with pytest.raises(StreamError, match="PCA model bundle lacks"):
        load_model(pack_sections({"meta": b'{"kind": "pca"}'}))


# --------------------------------------------------------------------------- settings
def test_train_settings_are_spelled_once():
    pytest.importorskip("torch")
    from vcm.models.training import DEFAULT_LR, PAPER_LR, TrainSettings

    s = TrainSettings()
    assert s.with_overrides() is s and s.peak_lr() == DEFAULT_LR
    assert TrainSettings(schedule="paper").peak_lr() == PAPER_LR
    t = s.with_overrides(epochs=3, lr=0.5)
    assert (t.epochs, t.lr, t.peak_lr(), s.epochs) == (3, 0.5, 0.5, None)
    with pytest.raises(TypeError, match="unknown training setting"):
        s.with_overrides(epoch=3)
    with pytest.raises(ValueError):
        TrainSettings(val_split="middle")
    with pytest.raises(ValueError):
        TrainSettings(batch_size=0)


# --------------------------------------------------------------------------- linear start
def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_linear_start_follows_the_data():
    from vcm.models.linear_start import choose_normalisation

    base = grid_positions(8, 6).astype(np.float64)
    base[:, 2] = 0.1 * np.cos(3 * base[:, 0])
    t = np.arange(40, dtype=np.float64)
    bump = np.exp(-((base[:, 0] - 0.5) ** 2) * 8)[None, :] * 0.05 * np.sin(0.3 * t)[:, None]
    train_idx, val_idx = np.arange(32), np.arange(32, 40)
    # A shape turning on the spot (past the angles it was trained on): aligned PCA extrapolates,
    # raw PCA cannot (a rotation is not linear in the coordinates).
    turning = np.stack([(base + np.stack([0 * bump[i], 0 * bump[i], bump[i]], 1)) @ _rotation(0.05 * i).T
                        for i in range(40)]).astype(np.float32)
    scheme, errors = choose_normalisation(turning, train_idx, val_idx, 4, 9)
    assert scheme == "rigid" and errors["rigid"] < errors["none"]
    # Linear physics (vertices moving along fixed directions): raw PCA is exact, alignment is not.
    drift = np.zeros_like(base)
    drift[: len(base) // 2, 0] = 1.0
    moving = np.stack([base + 0.02 * i * drift for i in range(40)]).astype(np.float32)
    scheme, errors = choose_normalisation(moving, train_idx, val_idx, 1, 9)
    assert scheme == "none" and errors["none"] < 0.5 * errors["rigid"]
    # No validation frames: the aligned start, nothing measured.
    assert choose_normalisation(moving, np.arange(40), np.arange(0), 1, 9) == ("rigid", {})


# --------------------------------------------------------------------------- compact rounding
def test_row_steps_round_each_row_to_its_own_step():
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    from vcm.models.inference import make_session
    from vcm.models.onnx_weights import onnx_quantise

    rng = np.random.default_rng(0)
    basis = (rng.normal(size=(4, 300)) * np.array([[1.0], [0.3], [0.05], [0.001]])).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["latents", "basis"], ["offsets"])], "g",
        [helper.make_tensor_value_info("latents", TensorProto.FLOAT, ["batch", 4])],
        [helper.make_tensor_value_info("offsets", TensorProto.FLOAT, ["batch", 300])],
        [numpy_helper.from_array(basis, "basis")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    steps = np.array([1e-2, 1e-2, 1e-3, 1e-1])
    small = onnx_quantise(model.SerializeToString(), 8, row_steps={"basis": steps})
    m = onnx.load_from_string(small)
    q = next(numpy_helper.to_array(i) for i in m.graph.initializer if i.name == "basis__q")
    assert q.dtype == np.int16  # row 0 needs more than 127 steps of 0.01
    eye = np.eye(4, dtype=np.float32)
    sess = make_session(small, 1, what="decoder", path="<test>")
    rows = sess.run(None, {"latents": eye})[0]
    err = np.abs(rows - basis).max(axis=1)
    assert np.all(err <= steps / 2 * (1 + 1e-5) + 1e-7)
    assert np.all(rows[3] == 0)  # a row far below its step rounds to nothing
    assert not np.allclose(rows[0], basis[0], atol=1e-4)  # and the coarse rows really are rounded
