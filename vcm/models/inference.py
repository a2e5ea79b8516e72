"""onnxruntime runner for the exported encoder/decoder (torch-free).

Sessions use one intra-op thread per core (decoding is the codec's hot path) and sequential
execution; inputs are fed in chunks so memory stays bounded for any sequence length.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

#: Frames per onnxruntime call; bounds activation memory (a 10k-vertex decoder needs ~100 MB).
DEFAULT_CHUNK = 64


def default_threads() -> int:
    """Cores available to this process (``os.sched_getaffinity`` where it exists)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def make_session(model: bytes, threads: int | None = None):
    """An ``onnxruntime.InferenceSession`` on the CPU for serialized ONNX ``model`` bytes.

    Graph optimisation stays at the default (all): it constant-folds the per-vertex kernels
    ``W = alpha @ B`` that the exported graphs build from their factored weights, so files stay
    small and inference still runs on precomputed kernels.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or default_threads()
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    return ort.InferenceSession(model, sess_options=opts, providers=["CPUExecutionProvider"])


def run_chunked(session, x: np.ndarray, chunk: int = DEFAULT_CHUNK,
                callback: Callable[[int], None] | None = None) -> np.ndarray:
    """Run a one-input, one-output session over axis 0 of ``x`` in chunks of ``chunk`` rows."""
    name = session.get_inputs()[0].name
    x = np.ascontiguousarray(x, dtype=np.float32)
    parts = []
    for s in range(0, x.shape[0], chunk):
        parts.append(session.run(None, {name: x[s:s + chunk]})[0])
        if callback is not None:
            callback(min(s + chunk, x.shape[0]))
    if not parts:
        out_shape = session.get_outputs()[0].shape
        tail = [d if isinstance(d, int) else 0 for d in out_shape[1:]]
        return np.zeros((0, *tail), np.float32)
    return np.concatenate(parts, 0)
