"""onnxruntime runner for the exported encoder/decoder (torch-free).

Every graph is validated by :func:`vcm.models.onnx_check.check_graph` before a session is made
from it (no external data, only the exporter's operators, the expected signature). Sessions run
sequentially with ``threads`` intra-op threads; inputs are fed in chunks so memory stays bounded
for any sequence length.

Reproducibility: with one intra-op thread a session's output for a chunk depends only on the
graph and the chunk, not on the core count (multi-threaded kernels split reductions by the
number of threads, which changes float32 rounding). :func:`run_chunked` can still use several
cores by running whole chunks concurrently, each single-threaded, so the result stays
bit-identical whatever ``workers`` is. A frame's result does not depend on the other frames of
its chunk either (a one-frame chunk is run as a batch of two, see :func:`run_chunked`).
Different CPU families may still round differently (onnxruntime picks SIMD kernels by CPU).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from vcm.errors import StreamError
from vcm.formats.sequence import DEFAULT_CHUNK  # frames per onnxruntime call: one stream chunk
from vcm.models.onnx_check import TensorSpec, check_graph

# DEFAULT_CHUNK also bounds activation memory (a 10k-vertex decoder needs ~100 MB per call).


def default_threads() -> int:
    """Cores available to this process (``os.sched_getaffinity`` where it exists)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def make_session(model: bytes, threads: int | None = None, *, what: str = "ONNX",
                 path: str | os.PathLike[str] | None = None,
                 signature: tuple[Sequence[TensorSpec], Sequence[TensorSpec]] | None = None):
    """An ``onnxruntime.InferenceSession`` on the CPU for serialized ONNX ``model`` bytes,
    after :func:`~vcm.models.onnx_check.check_graph` accepted them.

    ``signature``: the ``(inputs, outputs)`` the graph must have; ``what``/``path`` name the
    graph and its file in a refusal (``StreamError``, also when onnxruntime rejects the graph).

    Graph optimisation stays at the default (all): it constant-folds the per-vertex kernels
    ``W = alpha @ B`` that the exported graphs build from their factored weights, so files stay
    small and inference still runs on precomputed kernels. With one thread the folding is as
    deterministic as the run.
    """
    inputs, outputs = signature if signature is not None else (None, None)
    check_graph(model, what, path, inputs, outputs)
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or default_threads()
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 4  # fatal only: a failure is reported as one StreamError line
    try:
        # onnxruntime prints an "EP Error" banner to stdout when creation fails (then retries):
        # keep it off the user's output, the refusal below is the one line.
        with contextlib.redirect_stdout(io.StringIO()):
            return ort.InferenceSession(model, sess_options=opts,
                                        providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's own exception types (Fail, InvalidGraph, ...)
        raise StreamError(f"{what} graph is invalid ({_first_line(exc)})",
                          "<bytes>" if path is None else path) from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


def run_chunked(session, x: np.ndarray, chunk: int = DEFAULT_CHUNK,
                callback: Callable[[int], None] | None = None, *, workers: int = 1,
                out_shape: Sequence[int] | None = None, what: str = "ONNX",
                path: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Run a one-input, one-output session over axis 0 of ``x`` in chunks of ``chunk`` rows.

    ``workers`` > 1 runs that many chunks at once (onnxruntime releases the GIL); chunk
    boundaries do not depend on it, so neither does the result. ``out_shape`` (the output shape
    after the batch axis) is checked for every chunk: a graph that returns anything else, or
    that onnxruntime fails to run, is refused with a ``StreamError`` naming ``what``/``path``.
    """
    name = session.get_inputs()[0].name
    x = np.ascontiguousarray(x, dtype=np.float32)
    where = "<bytes>" if path is None else path
    starts = range(0, x.shape[0], chunk)

    def one(s: int) -> np.ndarray:
        part = x[s:s + chunk]
        # A batch of one takes onnxruntime's matrix-vector kernels, whose rounding differs
        # from the batched ones: run it as two copies so each frame's result does not
        # depend on how many frames it is decoded with.
        feed = np.concatenate([part, part]) if len(part) == 1 else part
        try:
            y = session.run(None, {name: feed})[0][:len(part)]
        except Exception as exc:  # onnxruntime's runtime failures (bad index, shape, ...)
            raise StreamError(f"{what} graph failed to run ({_first_line(exc)})",
                              where) from None
        want = None if out_shape is None else (len(part), *out_shape)
        if not isinstance(y, np.ndarray) or y.dtype != np.float32 or (
                want is not None and y.shape != want):
            got = getattr(y, "shape", None)
            raise StreamError(f"{what} graph returned {getattr(y, 'dtype', type(y))} {got}, "
                              f"expected float32 {want}", where)
        return y

    parts: list[np.ndarray] = []
    if workers > 1 and len(starts) > 1:
        with ThreadPoolExecutor(min(workers, len(starts))) as pool:
            for s, y in zip(starts, pool.map(one, starts), strict=True):
                parts.append(y)
                if callback is not None:
                    callback(min(s + chunk, x.shape[0]))
    else:
        for s in starts:
            parts.append(one(s))
            if callback is not None:
                callback(min(s + chunk, x.shape[0]))
    if not parts:
        if out_shape is not None:
            return np.zeros((0, *out_shape), np.float32)
        tail = [d if isinstance(d, int) else 0 for d in session.get_outputs()[0].shape[1:]]
        return np.zeros((0, *tail), np.float32)
    return np.concatenate(parts, 0)
