"""Graphs and networks: graph sampling, vcConv/vdPool layers, the fully convolutional mesh
autoencoder, training, ONNX export and the ``.vcmm`` bundle.

Importing this package (or :mod:`vcm.models.bundle` / :mod:`vcm.models.inference`) does not
import torch: decoding needs only numpy and onnxruntime. The torch modules
(:mod:`~vcm.models.vc_conv`, :mod:`~vcm.models.vd_pool`, :mod:`~vcm.models.blocks`,
:mod:`~vcm.models.autoencoder`, :mod:`~vcm.models.training`, :mod:`~vcm.models.export`) are
imported on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from vcm.models.bundle import ModelBundle
from vcm.models.config import ModelConfig

if TYPE_CHECKING:  # pragma: no cover
    from vcm.models.training import train

__all__ = ["ModelBundle", "ModelConfig", "train"]


def __getattr__(name: str) -> Any:
    # Lazy so that `import vcm.models` stays torch-free for decoding.
    if name == "train":
        from vcm.models.training import train

        return train
    raise AttributeError(name)
