"""ONNX export: onnxruntime vs torch parity, dynamic batch, self-contained files."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from helpers import grid_topology  # noqa: E402

from vcm.models.bundle import onnx_float16  # noqa: E402
from vcm.models.config import ModelConfig  # noqa: E402
from vcm.models.export import OPSET, export_decoder, export_encoder  # noqa: E402
from vcm.models.inference import make_session  # noqa: E402
from vcm.models.training import build_model, build_model_hierarchy  # noqa: E402


@pytest.fixture(scope="module")
def model():
    topo = grid_topology(16, 14)
    cfg = ModelConfig(channels=[8, 16, 16], latent_channels=6, basis_size="auto", max_neighbors=None)
    torch.manual_seed(0)
    ae = build_model(build_model_hierarchy(topo, cfg), cfg).eval()
    # Non-trivial densities/biases so that every term matters in the comparison.
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in ae.named_parameters():
            if "rhos" in name or "bias" in name:
                p.add_(0.3 * torch.randn(p.shape, generator=g))
    return ae


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


@pytest.mark.parametrize("batch", [1, 5])
def test_encoder_decoder_parity(model, batch):
    enc = make_session(export_encoder(model))
    dec = make_session(export_decoder(model))
    x = torch.randn(batch, model.n_vertices, 3)
    with torch.no_grad():
        z = model.encode(x)
        y = model.decode(z)
    z_o = enc.run(None, {"offsets": x.numpy()})[0]
    y_o = dec.run(None, {"latents": z.numpy()})[0]
    assert z_o.shape == tuple(z.shape) and y_o.shape == tuple(y.shape)
    assert rel_err(z_o, z.numpy()) < 1e-4
    assert rel_err(y_o, y.numpy()) < 1e-4


def test_files_are_self_contained_and_einsum_free(model):
    for data in (export_encoder(model), export_decoder(model)):
        m = onnx.load_from_string(data)
        onnx.checker.check_model(m)
        assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= OPSET
        assert all(init.data_location != onnx.TensorProto.EXTERNAL for init in m.graph.initializer)
        ops = {n.op_type for n in m.graph.node}
        assert "Einsum" not in ops
        assert m.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"


def test_float16_weights_halve_size_and_stay_close(model):
    dec = export_decoder(model)
    dec16 = onnx_float16(dec)
    assert len(dec16) < 0.8 * len(dec)  # tiny model: graph structure is a large share
    z = np.random.default_rng(0).standard_normal((3, model.n_latent, 6)).astype(np.float32)
    a = make_session(dec).run(None, {"latents": z})[0]
    b = make_session(dec16).run(None, {"latents": z})[0]
    assert rel_err(b, a) < 1e-2
