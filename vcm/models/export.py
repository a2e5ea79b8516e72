"""ONNX export of the encoder and decoder halves (torch's TorchScript-based exporter).

Each half becomes one self-contained ONNX file (opset 17, weights inside, dynamic batch axis).
For inference every vcConv/vcTransConv switches to its cheapest contraction order with the
kernel built once (``VCConv.cheapest(training=False)``): usually the precomputed per-vertex
kernel ``W = alpha @ B``. The graph keeps the *factored* weights (alpha, B) and the product
``alpha @ B`` as nodes: onnxruntime constant-folds them when the session is created, so the file
stays as small as the parameters while inference runs on precomputed kernels.

Why the legacy exporter (``dynamo=False``): it traces the index tables as constants and the
batch dimension as a symbolic shape without extra configuration, and measured identical
outputs; the dynamo exporter needs ``onnxscript`` and ``torch.export`` dynamic-shape specs.
"""

from __future__ import annotations

import copy
import io
import warnings

import torch

from vcm.models.autoencoder import DecoderModule, EncoderModule, MeshAutoencoder
from vcm.models.vc_conv import VCConv
from vcm.models.vd_pool import VDPool

#: Minimum opset: 17 (LayerNorm-era opsets; everything used here exists since 13).
OPSET = 17


def inference_copy(ae: MeshAutoencoder) -> MeshAutoencoder:
    """A CPU float32 copy in eval mode with every conv on its inference-cheapest order and the
    padding masks folded into the parameters (so the masks are not exported); a model whose
    correction is off (both gates 0) exports as its linear path alone (same outputs)."""
    m = copy.deepcopy(ae).to("cpu", torch.float32).eval()
    m.linear_only = m.correction_is_off()
    for mod in m.modules():
        if isinstance(mod, VCConv):
            mod.order = mod.cheapest(training=False)
        if isinstance(mod, (VCConv, VDPool)):
            mod.fold_mask()
    return m


def _export(module: torch.nn.Module, example: torch.Tensor, in_name: str, out_name: str,
            opset: int) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module, (example,), buf, dynamo=False, opset_version=opset,
            input_names=[in_name], output_names=[out_name],
            dynamic_axes={in_name: {0: "batch"}, out_name: {0: "batch"}},
            do_constant_folding=False,  # keep factored weights (ORT folds them at load)
        )
    return buf.getvalue()


def export_encoder(ae: MeshAutoencoder, opset: int = OPSET) -> bytes:
    """ONNX bytes: normalised offsets ``[B, V, 3]`` -> latents ``[B, L_v, C]``."""
    m = inference_copy(ae)
    x = torch.zeros(2, m.n_vertices, 3)
    return _export(EncoderModule(m), x, "offsets", "latents", opset)


def export_decoder(ae: MeshAutoencoder, opset: int = OPSET) -> bytes:
    """ONNX bytes: latents ``[B, L_v, C]`` -> normalised offsets ``[B, V, 3]``."""
    m = inference_copy(ae)
    z = torch.zeros(2, m.n_latent, m.latent_channels)
    return _export(DecoderModule(m), z, "latents", "offsets", opset)


def export_onnx(ae: MeshAutoencoder, opset: int = OPSET) -> tuple[bytes, bytes]:
    """``(encoder_bytes, decoder_bytes)``."""
    return export_encoder(ae, opset), export_decoder(ae, opset)
