"""Smaller ONNX graphs: float16 or N-bit integer initializers that the graph casts back
(``Cast`` / ``Mul``), so inference still runs in float32. Needs the ``onnx`` package (a
training-time dependency), not torch."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def onnx_float16(model: bytes, min_elements: int = 256) -> bytes:
    """Store the large float32 initializers of an ONNX model as float16 and its int64 index
    tables as int32 (halves the file).

    Each converted initializer gets a ``Cast`` back to its type, which onnxruntime folds when the
    session is created, so inference still runs in float32 on the rounded weights. Needs the
    ``onnx`` package (a training-time dependency), not torch.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m = onnx.load_from_string(model)
    g = m.graph
    casts, keep = [], []
    for init in g.initializer:
        big = int(np.prod(init.dims)) >= min_elements
        if init.data_type == TensorProto.FLOAT and big:
            arr = numpy_helper.to_array(init).astype(np.float16)
            to = TensorProto.FLOAT
        elif init.data_type == TensorProto.INT64 and big:
            # Neighbour tables: int32 is exact for any mesh vertex count.
            arr = numpy_helper.to_array(init)
            if arr.size and (arr.min() < -2**31 or arr.max() >= 2**31):
                keep.append(init)
                continue
            arr = arr.astype(np.int32)
            to = TensorProto.INT64
        else:
            keep.append(init)
            continue
        h = numpy_helper.from_array(arr, init.name + "__small")
        keep.append(h)
        casts.append(helper.make_node("Cast", [h.name], [init.name], to=to,
                                      name=init.name + "__cast"))
    del g.initializer[:]
    g.initializer.extend(keep)
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(casts + nodes)
    return m.SerializeToString()


def onnx_quantise(model: bytes, bits: int = 8, min_elements: int = 256,
                  row_steps: Mapping[str, np.ndarray] | None = None) -> bytes:
    """Store the large float initializers of an ONNX model as ``bits``-bit integers (int8 for
    8, int16 holding 12-bit values otherwise) with one float32 scale per tensor, and index
    tables as the narrowest exact integer type; the graph casts and scales them back (``Cast``,
    ``Mul``), so inference runs in float32 on the rounded weights. Needs ``onnx``.

    ``row_steps`` ``{initializer name: steps [rows]}``: those 2-D initializers are rounded to a
    multiple of their row's own step instead (int8 where every value fits, else int16, the
    step clipped so it does); the linear path's basis gets coarse steps on its low-energy rows
    this way (:meth:`vcm.models.bundle.ModelBundle.compact`)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if not 2 <= bits <= 16:
        raise ValueError("bits must be in 2..16")
    qmax = (1 << (bits - 1)) - 1
    m = onnx.load_from_string(model)
    g = m.graph
    nodes, keep = [], []
    row_steps = dict(row_steps or {})
    for init in g.initializer:
        big = int(np.prod(init.dims)) >= min_elements
        if init.name in row_steps and len(init.dims) == 2:
            w = numpy_helper.to_array(init).astype(np.float64)
            peak = np.abs(w).max(axis=1)
            # At least peak / 32767 so that every value fits int16; at most the row's peak.
            step = np.clip(np.asarray(row_steps[init.name], np.float64), peak / 32767, None)
            step = np.where(step > 0, step, 1.0).astype(np.float32).astype(np.float64)
            q = np.rint(w / step[:, None])
            q = q.astype(np.int8 if np.abs(q).max(initial=0) <= 127 else np.int16)
            qt = numpy_helper.from_array(q, init.name + "__q")
            st = numpy_helper.from_array(step.astype(np.float32)[:, None], init.name + "__scale")
            keep += [qt, st]
            nodes.append(helper.make_node("Cast", [qt.name], [init.name + "__f"], to=TensorProto.FLOAT,
                                          name=init.name + "__cast"))
            nodes.append(helper.make_node("Mul", [init.name + "__f", st.name], [init.name],
                                          name=init.name + "__dequant"))
        elif init.data_type in (TensorProto.FLOAT, TensorProto.FLOAT16) and big:
            w = numpy_helper.to_array(init).astype(np.float64)
            peak = float(np.abs(w).max(initial=0.0))
            scale = np.float32(peak / qmax if peak > 0 else 1.0)
            q = np.clip(np.rint(w / np.float64(scale)), -qmax, qmax).astype(np.int8 if bits <= 8 else np.int16)
            qt = numpy_helper.from_array(q, init.name + "__q")
            st = numpy_helper.from_array(np.array(scale, np.float32), init.name + "__scale")
            keep += [qt, st]
            nodes.append(helper.make_node("Cast", [qt.name], [init.name + "__f"], to=TensorProto.FLOAT,
                                          name=init.name + "__cast"))
            nodes.append(helper.make_node("Mul", [init.name + "__f", st.name], [init.name],
                                          name=init.name + "__dequant"))
        elif init.data_type in (TensorProto.INT64, TensorProto.INT32) and big:
            a = numpy_helper.to_array(init)
            narrow = next((t for t in (np.int16, np.int32)
                           if not a.size or (a.min() >= np.iinfo(t).min and a.max() <= np.iinfo(t).max)), None)
            if narrow is None or np.dtype(narrow).itemsize >= a.dtype.itemsize:
                keep.append(init)
                continue
            h = numpy_helper.from_array(a.astype(narrow), init.name + "__small")
            keep.append(h)
            nodes.append(helper.make_node("Cast", [h.name], [init.name], to=init.data_type,
                                          name=init.name + "__cast"))
        else:
            keep.append(init)
    del g.initializer[:]
    g.initializer.extend(keep)
    rest = list(g.node)
    del g.node[:]
    g.node.extend(nodes + rest)
    return m.SerializeToString()


def onnx_zero_slices(model: bytes, slices: Mapping[str, tuple[int, np.ndarray]]) -> bytes:
    """The model with parts of some initializers set to 0: ``{name: (axis, indices)}`` zeroes
    those rows (axis 0) or columns (axis 1) of a 2-D float initializer. Needs ``onnx``."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load_from_string(model)
    for init in m.graph.initializer:
        if init.name in slices:
            axis, idx = slices[init.name]
            w = numpy_helper.to_array(init).copy()
            if axis == 0:
                w[np.asarray(idx, np.int64)] = 0
            else:
                w[:, np.asarray(idx, np.int64)] = 0
            init.CopyFrom(numpy_helper.from_array(w, init.name))
    return m.SerializeToString()
