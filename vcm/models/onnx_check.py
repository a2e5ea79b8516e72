"""Validation of untrusted ONNX graphs before onnxruntime sees them (torch- and onnx-free).

A ``.vcmm`` bundle (or the decoder embedded in a ``.vcm`` stream) carries ONNX graphs that
onnxruntime would otherwise run as given. onnxruntime follows *external data* references
(an initializer whose bytes live in another file, resolved against the working directory), so
a hostile graph can read any file the user can and return its bytes as vertex positions; it
also runs any operator of any domain it knows. :func:`check_graph` therefore walks the whole
serialized ``ModelProto`` with a small protobuf wire-format reader (the ``onnx`` package is a
training-time dependency only) and refuses, in one line:

- external data anywhere: initializers, sparse initializers, ``Constant`` / attribute tensors,
  and tensors inside subgraphs (``If``/``Loop``/``Scan`` attributes, walked recursively);
- an operator outside :data:`ALLOWED_OPS` (the operators :mod:`vcm.models.export` emits), a
  node of a non-default domain, an opset import other than the default domain at a version in
  ``[OPSET_MIN, OPSET_MAX]``, local functions, training info, sparse tensors;
- graph inputs/outputs whose names, element types or shapes differ from what the bundle
  metadata says (:class:`TensorSpec`);
- fields this reader does not know, wrong wire types, truncated or over-long fields, nesting
  deeper than :data:`MAX_DEPTH`, more than :data:`MAX_FIELDS` fields, a model larger than
  :data:`MAX_MODEL_BYTES`.

docs/format.md section 2 ("ONNX graph checks") is the normative list.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

from vcm.errors import StreamError

#: Every operator the exporter emits for any ModelConfig (vcConv/vdPool gathers, contractions,
#: ELU, the float16 ``Cast``), found by exporting the default model and several configurations
#: (normalisations, seam levels, radii, auto basis, uncapped neighbourhoods) on small and larger
#: grids, float32 and float16. Adding a layer that emits a new operator means adding it here.
ALLOWED_OPS: frozenset[str] = frozenset({
    "Abs", "Add", "Cast", "Concat", "Constant", "Div", "Elu", "Gather", "Identity", "MatMul",
    "Mul", "ReduceSum", "Reshape", "Shape", "Transpose", "Unsqueeze",
})
#: Default-domain opset versions accepted (the exporter writes 17; later versions keep the
#: semantics of every allowed operator).
OPSET_MIN, OPSET_MAX = 17, 21
#: ONNX IR versions accepted (opset 17 needs IR 8; onnxruntime 1.2x reads up to 10).
IR_MIN, IR_MAX = 8, 10
#: Largest serialized graph accepted (bytes); protobuf itself cannot parse more than 2 GiB.
MAX_MODEL_BYTES = 1 << 30
#: Deepest message nesting accepted (a top-level graph's tensor shape sits at depth 7; each
#: subgraph level adds 3).
MAX_DEPTH = 32
#: Most protobuf fields read from one model: bounds the time the pure-Python walk can take
#: (about 1 s). Exported graphs have a few thousand (weights are one ``raw_data`` field each).
MAX_FIELDS = 1_000_000
#: ``TensorProto.DataType.FLOAT``.
FLOAT = 1

_DEFAULT_DOMAINS = ("", "ai.onnx")

# Field kinds: "int" (varint, kept), "ints"/"f32s"/"f64s" (repeated scalars, packed or not;
# skipped), "f32" (fixed32, skipped), "str"/"text" (protobuf strings: must be UTF-8, as
# onnxruntime decodes them in its messages; "str" is kept), "bytes" (skipped),
# "refuse:<why>" (the exporter never writes it), or a message name (parsed recursively).
_SCHEMA: dict[str, dict[int, tuple[str, str]]] = {
    "Model": {1: ("ir_version", "int"), 8: ("opset_import", "OperatorSetId"),
              2: ("producer_name", "str"), 3: ("producer_version", "str"),
              4: ("domain", "str"), 5: ("model_version", "int"), 6: ("doc_string", "text"),
              7: ("graph", "Graph"), 14: ("metadata_props", "StringString"),
              20: ("training_info", "refuse:training info"),
              25: ("functions", "refuse:local functions"),
              26: ("configuration", "refuse:device configurations")},
    "OperatorSetId": {1: ("domain", "str"), 2: ("version", "int")},
    "StringString": {1: ("key", "text"), 2: ("value", "text")},
    "Graph": {1: ("node", "Node"), 2: ("name", "text"), 5: ("initializer", "Tensor"),
              15: ("sparse_initializer", "SparseTensor"), 10: ("doc_string", "text"),
              11: ("input", "ValueInfo"), 12: ("output", "ValueInfo"),
              13: ("value_info", "ValueInfo"), 14: ("quantization_annotation", "TensorAnnotation"),
              16: ("metadata_props", "StringString")},
    "TensorAnnotation": {1: ("tensor_name", "text"),
                         2: ("quant_parameter_tensor_names", "StringString")},
    "Node": {1: ("input", "text"), 2: ("output", "text"), 3: ("name", "text"),
             4: ("op_type", "str"), 7: ("domain", "str"), 8: ("overload", "text"),
             5: ("attribute", "Attribute"), 6: ("doc_string", "text"),
             9: ("metadata_props", "StringString"),
             10: ("device_configurations", "refuse:device configurations")},
    "Attribute": {1: ("name", "str"), 21: ("ref_attr_name", "refuse:attribute references"),
                  13: ("doc_string", "text"), 20: ("type", "int"), 2: ("f", "f32"),
                  3: ("i", "int"), 4: ("s", "bytes"), 5: ("t", "Tensor"), 6: ("g", "Graph"),
                  22: ("sparse_tensor", "SparseTensor"), 14: ("tp", "Type"),
                  7: ("floats", "f32s"), 8: ("ints", "ints"), 9: ("strings", "bytes"),
                  10: ("tensors", "Tensor"), 11: ("graphs", "Graph"),
                  23: ("sparse_tensors", "SparseTensor"), 15: ("type_protos", "Type")},
    "Tensor": {1: ("dims", "ints"), 2: ("data_type", "int"), 3: ("segment", "Segment"),
               4: ("float_data", "f32s"), 5: ("int32_data", "ints"), 6: ("string_data", "bytes"),
               7: ("int64_data", "ints"), 8: ("name", "str"), 12: ("doc_string", "text"),
               9: ("raw_data", "bytes"), 13: ("external_data", "StringString"),
               14: ("data_location", "int"), 10: ("double_data", "f64s"),
               11: ("uint64_data", "ints"), 16: ("metadata_props", "StringString")},
    "Segment": {1: ("begin", "int"), 2: ("end", "int")},
    "SparseTensor": {1: ("values", "Tensor"), 2: ("indices", "Tensor"), 3: ("dims", "ints")},
    "ValueInfo": {1: ("name", "str"), 2: ("type", "Type"), 3: ("doc_string", "text"),
                  4: ("metadata_props", "StringString")},
    "Type": {1: ("tensor_type", "TypeTensor"), 4: ("sequence_type", "TypeElem"),
             5: ("map_type", "TypeMap"), 9: ("optional_type", "TypeElem"),
             8: ("sparse_tensor_type", "TypeTensor"), 7: ("opaque_type", "TypeOpaque"),
             6: ("denotation", "text")},
    "TypeTensor": {1: ("elem_type", "int"), 2: ("shape", "Shape")},
    "TypeElem": {1: ("elem_type", "Type")},
    "TypeMap": {1: ("key_type", "int"), 2: ("value_type", "Type")},
    "TypeOpaque": {1: ("domain", "text"), 2: ("name", "text")},
    "Shape": {1: ("dim", "Dim")},
    "Dim": {1: ("dim_value", "int"), 2: ("dim_param", "str"), 3: ("denotation", "text")},
}
# Wire types each kind may arrive with (repeated scalars: unpacked or packed).
_WIRE = {"int": (0,), "ints": (0, 2), "f32": (5,), "f32s": (5, 2), "f64s": (1, 2),
         "str": (2,), "text": (2,), "bytes": (2,)}

Message = dict[str, list]


class GraphError(ValueError):
    """Why a serialized graph is refused (turned into a ``StreamError`` naming the file)."""


@dataclass(frozen=True)
class TensorSpec:
    """An expected graph input/output: name, ONNX element type, and shape where ``None`` is
    the symbolic batch axis and every other entry a fixed size."""

    name: str
    shape: tuple[int | None, ...]
    elem_type: int = FLOAT

    def describe(self) -> str:
        dims = ", ".join("batch" if d is None else str(d) for d in self.shape)
        return f"{self.name} float32 [{dims}]" if self.elem_type == FLOAT else \
            f"{self.name} type {self.elem_type} [{dims}]"


# --------------------------------------------------------------------------- wire reader
class _Reader:
    """Parses protobuf messages of :data:`_SCHEMA` into ``{field name: [values]}`` dicts."""

    def __init__(self, data: bytes) -> None:
        self.buf = memoryview(data)
        self.fields = 0

    def varint(self, pos: int, end: int) -> tuple[int, int]:
        value = shift = 0
        for i in range(10):
            if pos >= end:
                raise GraphError("truncated varint")
            b = self.buf[pos]
            pos += 1
            value |= (b & 0x7F) << shift
            if not b & 0x80:
                if i == 9 and b > 1:
                    raise GraphError("varint longer than 64 bits")
                return value, pos
            shift += 7
        raise GraphError("varint longer than 10 bytes")

    def message(self, kind: str, pos: int, end: int, depth: int) -> Message:
        if depth > MAX_DEPTH:
            raise GraphError(f"messages nested deeper than {MAX_DEPTH}")
        schema = _SCHEMA[kind]
        buf = self.buf
        out: Message = {}
        while pos < end:
            self.fields += 1
            if self.fields > MAX_FIELDS:
                raise GraphError(f"more than {MAX_FIELDS} protobuf fields")
            key = buf[pos]
            if key < 0x80:  # one-byte keys (fields 1..15) are nearly all of them
                pos += 1
            else:
                key, pos = self.varint(pos, end)
            number, wire = key >> 3, key & 7
            if number not in schema:
                raise GraphError(f"unknown field {number} in {kind}Proto")
            name, fkind = schema[number]
            if fkind.startswith("refuse:"):
                raise GraphError(f"{fkind[7:]} are not allowed ({kind}Proto.{name})")
            allowed = _WIRE.get(fkind, (2,))
            if wire not in allowed:
                raise GraphError(f"{kind}Proto.{name} has wire type {wire}")
            if wire == 0:
                value, pos = self.varint(pos, end)
                if value >= 1 << 63:  # int64 fields are two's complement
                    value -= 1 << 64
            elif wire == 1 or wire == 5:
                size = 8 if wire == 1 else 4
                if pos + size > end:
                    raise GraphError(f"{kind}Proto.{name} is truncated")
                pos += size
                value = None
            else:
                size = buf[pos] if pos < end else 0x80
                if size < 0x80:
                    pos += 1
                else:
                    size, pos = self.varint(pos, end)
                if size > end - pos:
                    raise GraphError(f"{kind}Proto.{name} runs past the end of its message")
                start, pos = pos, pos + size
                if fkind in _SCHEMA:
                    value = self.message(fkind, start, pos, depth + 1)
                elif fkind in ("str", "text"):
                    try:
                        value = str(self.buf[start:pos], "utf-8")
                    except UnicodeDecodeError:
                        raise GraphError(f"{kind}Proto.{name} is not UTF-8") from None
                else:  # bytes or packed scalars: not needed, only bounded
                    value = None
            if fkind in ("int", "str") or fkind in _SCHEMA:
                out.setdefault(name, []).append(value)
        return out


def parse_model(data: bytes) -> Message:
    """The ``ModelProto`` of serialized ``data`` as nested ``{field: [values]}`` dicts (scalar
    lists and raw bytes left out). Raises :class:`GraphError` on any wire-format problem."""
    if len(data) > MAX_MODEL_BYTES:
        raise GraphError(f"graph of {len(data)} bytes exceeds the {MAX_MODEL_BYTES}-byte cap")
    if not data:
        raise GraphError("empty graph")
    return _Reader(data).message("Model", 0, len(data), 0)


def _one(msg: Message, name: str, default=None):
    """A singular field (protobuf: the last occurrence wins)."""
    values = msg.get(name)
    return values[-1] if values else default


# --------------------------------------------------------------------------- checks
def _check_tensor(t: Message, where: str) -> None:
    name = _one(t, "name", "")
    if t.get("external_data") or _one(t, "data_location", 0) != 0:
        raise GraphError(f"{where} tensor {name!r} refers to external data")


def _check_sparse(s: Message, where: str) -> None:
    for part in ("values", "indices"):
        for t in s.get(part, []):
            _check_tensor(t, where)


def _check_attribute(a: Message, where: str, depth: int) -> list[tuple[Message, int]]:
    """Tensor checks of one attribute; returns its subgraphs (walked by the caller)."""
    for t in a.get("t", []) + a.get("tensors", []):
        _check_tensor(t, f"{where} attribute {_one(a, 'name', '')!r}")
    for s in a.get("sparse_tensor", []) + a.get("sparse_tensors", []):
        _check_sparse(s, f"{where} attribute {_one(a, 'name', '')!r}")
    return [(g, depth + 1) for g in a.get("g", []) + a.get("graphs", [])]


def _walk_graphs(top: Message) -> list[tuple[Message, int]]:
    """Every graph (the top one and all nested subgraphs) with its nesting level, after the
    external-data checks of all their tensors: external data is refused before anything else
    so the message names the real danger."""
    graphs, todo = [], [(top, 0)]
    while todo:
        g, level = todo.pop()
        graphs.append((g, level))
        where = "graph" if level == 0 else f"subgraph (level {level})"
        for t in g.get("initializer", []):
            _check_tensor(t, f"{where} initializer")
        for s in g.get("sparse_initializer", []):
            _check_sparse(s, f"{where} sparse initializer")
        for node in g.get("node", []):
            for a in node.get("attribute", []):
                todo.extend(_check_attribute(a, f"{where} node {_one(node, 'op_type', '')!r}",
                                             level))
    return graphs


def _value_spec(v: Message) -> TensorSpec | None:
    """A graph input/output as a :class:`TensorSpec` (``None`` if it is not a plain tensor or
    has a fixed batch size / missing dimension)."""
    typ = _one(v, "type")
    tensor = None if typ is None else _one(typ, "tensor_type")
    if tensor is None or set(typ) - {"tensor_type", "denotation"}:
        return None
    shape = _one(tensor, "shape")
    if shape is None:
        return None
    dims: list[int | None] = []
    for i, d in enumerate(shape.get("dim", [])):
        value, param = _one(d, "dim_value"), _one(d, "dim_param")
        if i == 0:
            if value is not None or not param:  # the batch axis must stay symbolic
                return None
            dims.append(None)
        else:
            if value is None or param:
                return None
            dims.append(value)
    return TensorSpec(_one(v, "name", ""), tuple(dims), _one(tensor, "elem_type", 0))


def _check_signature(g: Message, field: str, expect: Sequence[TensorSpec]) -> None:
    got = g.get(field, [])
    specs = [_value_spec(v) for v in got]
    if specs != list(expect):
        shown = ", ".join("(not a float tensor with a symbolic batch axis)" if s is None
                          else s.describe() for s in specs) or "none"
        raise GraphError(f"graph {field}s are {shown}; the bundle metadata says "
                         f"{', '.join(e.describe() for e in expect)}")


def check_model(data: bytes, inputs: Sequence[TensorSpec] | None = None,
                outputs: Sequence[TensorSpec] | None = None) -> None:
    """Validate serialized ONNX ``data``; raise :class:`GraphError` naming the first problem.

    ``inputs``/``outputs``: the exact graph signature expected (``None``: not checked).
    """
    model = parse_model(data)
    ir = _one(model, "ir_version")
    if ir is None or not IR_MIN <= ir <= IR_MAX:
        raise GraphError(f"ONNX IR version {ir} is outside {IR_MIN}..{IR_MAX}")
    graph = _one(model, "graph")
    if graph is None or len(model["graph"]) != 1:
        raise GraphError("the model must hold exactly one graph")
    graphs = _walk_graphs(graph)
    default = [o for o in model.get("opset_import", [])
               if _one(o, "domain", "") in _DEFAULT_DOMAINS]
    others = [_one(o, "domain", "") for o in model.get("opset_import", [])
              if _one(o, "domain", "") not in _DEFAULT_DOMAINS]
    if others:
        raise GraphError(f"operator domain {others[0]!r} is not allowed")
    if len(default) != 1 or not OPSET_MIN <= (_one(default[0], "version") or 0) <= OPSET_MAX:
        versions = [_one(o, "version") for o in default]
        raise GraphError(f"default-domain opset {versions} is outside {OPSET_MIN}..{OPSET_MAX}")
    for g, _ in graphs:
        if g.get("sparse_initializer"):
            raise GraphError("sparse initializers are not allowed")
        for node in g.get("node", []):
            op, domain = _one(node, "op_type", ""), _one(node, "domain", "")
            if domain not in _DEFAULT_DOMAINS:
                raise GraphError(f"operator domain {domain!r} is not allowed (node {op!r})")
            if op not in ALLOWED_OPS:
                raise GraphError(f"operator {op!r} is not one the vcm exporter emits")
            for a in node.get("attribute", []):
                if a.get("sparse_tensor") or a.get("sparse_tensors"):
                    raise GraphError(f"sparse tensor attributes are not allowed (node {op!r})")
    if inputs is not None:
        _check_signature(graph, "input", inputs)
    if outputs is not None:
        _check_signature(graph, "output", outputs)


def check_graph(data: bytes, what: str, path: str | os.PathLike[str] | None,
                inputs: Sequence[TensorSpec] | None = None,
                outputs: Sequence[TensorSpec] | None = None) -> None:
    """:func:`check_model`, refusing with a one-line :class:`StreamError` naming ``path`` and
    the graph (``what``, e.g. ``"decoder"``)."""
    try:
        check_model(data, inputs, outputs)
    except GraphError as exc:
        raise StreamError(f"model bundle {what} graph refused: {exc}",
                          "<bytes>" if path is None else path) from None
