"""Hostile model bundles: ONNX graphs that read files or run unexpected operators, metadata
that claims huge counts, pickles; reproducible decoding; a short seeded fuzz pass over the
bundle reader (benchmarks/fuzz_models.py runs the long one). Each test crafts its own small
file (docs/security.md, "Models")."""

from __future__ import annotations

import hashlib
import importlib.util
import io
import json
import os
import shutil
import subprocess
import sys
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_user_error, grid_positions, grid_topology

from vcm.errors import StreamError, VcmError
from vcm.models import onnx_check
from vcm.models.bundle import ModelBundle, pack_sections, unpack_sections
from vcm.models.container import FLAG_PACKED
from vcm.models.onnx_check import GraphError, check_model, parse_model

NX, NY = 10, 9


@pytest.fixture(scope="module")
def bundle_file(tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    from vcm.models.config import ModelConfig
    from vcm.models.training import Trainer

    base = grid_positions(NX, NY, spacing=1 / NX)
    t = np.arange(12, dtype=np.float32)[:, None]
    frames = np.repeat(base[None], 12, 0)
    frames[:, :, 2] = 0.2 * np.sin(6 * base[None, :, 0] + 0.5 * t)
    # Untrained (no epoch runs) pure network: real convolutional graphs, nothing trained.
    cfg = ModelConfig(channels=[8, 16], latent_channels=6, target_latent_vertices=4, linear_path=False)
    trainer = Trainer(frames, grid_topology(NX, NY), cfg, batch_size=8)
    trainer.fit(epochs=0, progress=False)
    b = trainer.bundle()
    path = tmp_path_factory.mktemp("models") / "m.vcmm"
    b.save(path)
    return path


@pytest.fixture(scope="module")
def good(bundle_file) -> ModelBundle:
    return ModelBundle.load(bundle_file)


def sections_of(path: Path) -> tuple[int, dict[str, bytes]]:
    _, flags, secs = unpack_sections(path.read_bytes())
    return flags, secs


def refused(path: Path, *words: str, cls: type[VcmError] = StreamError) -> str:
    """Load ``path``; expect one ``cls`` line naming it and containing ``words``."""
    with pytest.raises(cls) as info:
        ModelBundle.load(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


# --------------------------------------------------------------------------- crafting
def _onnx():
    return pytest.importorskip("onnx")


def external_tensor(name: str, shape: list[int], location: str = "secret.bin"):
    """A float tensor whose bytes live in file ``location`` (ONNX external data)."""
    onnx = _onnx()
    t = onnx.TensorProto(name=name, data_type=onnx.TensorProto.FLOAT, dims=shape)
    t.data_location = onnx.TensorProto.EXTERNAL
    entry = t.external_data.add()
    entry.key, entry.value = "location", location
    return t


def decoder_graph(good: ModelBundle, final: list, inits: list, *, out_shape=None,
                  in_name: str = "latents", opset: int = 17, functions=(), extra_opsets=(),
                  sparse=()) -> bytes:
    """A decoder ``offsets = 0 * sum(latents) + secret`` whose ``secret`` [1, V, 3] the
    ``final`` nodes / ``inits`` produce; signature as the bundle expects unless overridden."""
    onnx = _onnx()
    from onnx import TensorProto, helper, numpy_helper

    lv, c, v = good.n_latent_vertices, good.latent_channels, good.n_vertices
    nodes = [helper.make_node("ReduceSum", [in_name, "axes"], ["s"], keepdims=1),
             helper.make_node("Mul", ["s", "zero"], ["z"]), *final,
             helper.make_node("Add", ["z", "secret"], ["offsets"])]
    inits = [numpy_helper.from_array(np.zeros(1, np.float32), "zero"),
             numpy_helper.from_array(np.array([1, 2], np.int64), "axes"), *inits]
    g = helper.make_graph(
        nodes, "hostile", [helper.make_tensor_value_info(in_name, TensorProto.FLOAT,
                                                         ["batch", lv, c])],
        [helper.make_tensor_value_info("offsets", TensorProto.FLOAT,
                                       out_shape or ["batch", v, 3])], inits,
        sparse_initializer=list(sparse))
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset), *extra_opsets],
                          functions=list(functions))
    m.ir_version = 8
    assert onnx.ModelProto.FromString(m.SerializeToString()) == m
    return m.SerializeToString()


def with_decoder(bundle_file: Path, decoder: bytes, out: Path) -> Path:
    flags, secs = sections_of(bundle_file)
    secs["decoder"] = decoder
    out.write_bytes(pack_sections(secs, flags))
    return out


def _secret(tmp_path: Path, monkeypatch, v: int) -> np.ndarray:
    """Write ``secret.bin`` (3V float32) in the working directory a hostile graph points to."""
    monkeypatch.chdir(tmp_path)
    secret = np.arange(3 * v, dtype=np.float32) + 0.5
    (tmp_path / "secret.bin").write_bytes(secret.tobytes())
    return secret


def _if_node(out: str, then_init, depth: int = 1):
    """An ``If`` (condition true) whose then-branch returns ``then_init``, nested ``depth``
    levels deep."""
    from onnx import TensorProto, helper, numpy_helper

    cond = helper.make_node("Constant", [], ["cond"],
                            value=numpy_helper.from_array(np.array(True), "c"))
    if depth == 1:
        branch = helper.make_graph([helper.make_node("Identity", [then_init.name], ["o"])],
                                   "then", [], [helper.make_tensor_value_info(
                                       "o", TensorProto.FLOAT, None)], [then_init])
    else:
        inner_cond, inner = _if_node("o", then_init, depth - 1)
        branch = helper.make_graph([inner_cond, inner], "then", [],
                                   [helper.make_tensor_value_info("o", TensorProto.FLOAT, None)])
    other = helper.make_graph(
        [helper.make_node("Identity", ["zero"], ["o"])], "else", [],
        [helper.make_tensor_value_info("o", TensorProto.FLOAT, None)])
    return cond, helper.make_node("If", ["cond"], [out], then_branch=branch, else_branch=other)


def _hostile_graphs(good: ModelBundle) -> dict[str, bytes]:
    """Decoders reading ``secret.bin`` through each place a tensor can sit."""
    onnx = _onnx()
    from onnx import helper

    v = good.n_vertices
    ext = external_tensor("secret", [1, v, 3])
    graphs = {"initializer": decoder_graph(good, [], [ext])}
    graphs["constant"] = decoder_graph(
        good, [helper.make_node("Constant", [], ["secret"], value=external_tensor("k", [1, v, 3]))],
        [])
    values = external_tensor("vals", [3 * v])
    indices = onnx.numpy_helper.from_array(np.arange(3 * v, dtype=np.int64), "idx")
    graphs["sparse initializer"] = decoder_graph(
        good, [], [], sparse=[helper.make_sparse_tensor(values, indices, [1, v, 3])])
    for depth in (1, 3):
        cond, node = _if_node("secret", external_tensor("deep", [1, v, 3]), depth)
        graphs[f"If subgraph level {depth}"] = decoder_graph(good, [cond, node], [])
    return graphs


# --------------------------------------------------------------------------- issue 9.2
def test_external_data_is_read_by_onnxruntime_so_it_must_be_refused(good, tmp_path,
                                                                   monkeypatch):
    # The danger is real: onnxruntime itself resolves the reference against the working
    # directory and returns the file's bytes.
    ort = pytest.importorskip("onnxruntime")
    secret = _secret(tmp_path, monkeypatch, good.n_vertices)
    graph = decoder_graph(good, [], [external_tensor("secret", [1, good.n_vertices, 3])])
    sess = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])
    z = np.zeros((1, good.n_latent_vertices, good.latent_channels), np.float32)
    assert np.array_equal(sess.run(None, {"latents": z})[0].ravel(), secret)


@pytest.mark.parametrize("where", ["initializer", "constant", "sparse initializer",
                                   "If subgraph level 1", "If subgraph level 3"])
def test_graph_with_external_data_is_refused(bundle_file, good, tmp_path, monkeypatch, where):
    _secret(tmp_path, monkeypatch, good.n_vertices)
    path = with_decoder(bundle_file, _hostile_graphs(good)[where], tmp_path / "evil.vcmm")
    refused(path, "decoder graph refused", "external data")
    # No session can be made from it by another route either.
    from vcm.models.inference import make_session

    with pytest.raises(StreamError, match="external data"):
        make_session(sections_of(path)[1]["decoder"], 1, what="decoder", path=path)


def test_embedded_hostile_decoder_in_a_stream_is_refused(bundle_file, good, tmp_path,
                                                         monkeypatch):
    from vcm.codec import CallableModel, CodecParams, compress

    _secret(tmp_path, monkeypatch, good.n_vertices)
    flags, secs = sections_of(bundle_file)
    secs["decoder"] = _hostile_graphs(good)["initializer"]
    embedded = pack_sections({k: v for k, v in secs.items() if k not in ("encoder", "hierarchy")},
                             flags | 1)
    frames = good.decode(np.zeros((3, *good.latent_shape), np.float32))
    stream = tmp_path / "s.vcm"
    model = CallableModel(good.encode, good.decode, good.latent_shape,
                          hashlib.sha256(embedded).hexdigest(), good.topology_hash)
    compress(frames, model, stream, CodecParams(step=0.01), embedded_model=embedded)
    line = assert_user_error(["decompress", stream, "-o", tmp_path / "out.pc2"],
                             "embedded model", "external data")
    assert str(stream) in line
    assert not (tmp_path / "out.pc2").exists()


def test_operators_domains_and_functions_outside_the_allowlist_are_refused(
        bundle_file, good, tmp_path):
    onnx = _onnx()
    from onnx import helper, numpy_helper

    v = good.n_vertices
    inline = numpy_helper.from_array(np.ones((1, v, 3), np.float32), "one")
    sin = helper.make_node("Sin", ["one"], ["secret"])
    path = with_decoder(bundle_file, decoder_graph(good, [sin], [inline]), tmp_path / "a.vcmm")
    refused(path, "operator 'Sin'")
    custom = helper.make_node("FusedMatMul", ["one", "one"], ["secret"], domain="com.microsoft")
    graph = decoder_graph(good, [custom], [inline],
                          extra_opsets=[helper.make_opsetid("com.microsoft", 1)])
    refused(with_decoder(bundle_file, graph, tmp_path / "b.vcmm"), "domain 'com.microsoft'")
    fn = helper.make_function("local", "Twice", ["x"], ["y"],
                              [helper.make_node("Add", ["x", "x"], ["y"])],
                              [helper.make_opsetid("", 17)])
    call = helper.make_node("Twice", ["one"], ["secret"], domain="local")
    graph = decoder_graph(good, [call], [inline], functions=[fn],
                          extra_opsets=[helper.make_opsetid("local", 1)])
    refused(with_decoder(bundle_file, graph, tmp_path / "c.vcmm"), "local functions")
    ident = helper.make_node("Identity", ["one"], ["secret"])
    graph = decoder_graph(good, [ident], [inline], opset=11)
    refused(with_decoder(bundle_file, graph, tmp_path / "d.vcmm"), "opset")
    assert onnx  # the same graph at opset 17 is accepted: the refusals above are specific
    ModelBundle.load(with_decoder(bundle_file, decoder_graph(good, [ident], [inline]),
                                  tmp_path / "ok.vcmm"))


def test_signature_must_match_the_metadata(bundle_file, good, tmp_path):
    _onnx()
    from onnx import helper, numpy_helper

    v = good.n_vertices
    ident = helper.make_node("Identity", ["one"], ["secret"])
    inline = numpy_helper.from_array(np.ones((1, v, 3), np.float32), "one")
    for name, kw in {"shape": {"out_shape": ["batch", v + 1, 3]},
                     "fixed batch": {"out_shape": [1, v, 3]},
                     "input name": {"in_name": "z"}}.items():
        path = with_decoder(bundle_file, decoder_graph(good, [ident], [inline], **kw),
                            tmp_path / f"{name}.vcmm")
        refused(path, "graph", "bundle metadata says")


def test_graph_failing_at_run_time_is_one_line(bundle_file, good, tmp_path, capfd):
    _onnx()
    from onnx import helper, numpy_helper

    v = good.n_vertices
    table = numpy_helper.from_array(np.ones((4, 3), np.float32), "table")
    bad_index = numpy_helper.from_array(np.full((1, v), 10**6, np.int64), "idx")
    gather = helper.make_node("Gather", ["table", "idx"], ["secret"])
    path = with_decoder(bundle_file, decoder_graph(good, [gather], [table, bad_index]),
                        tmp_path / "run.vcmm")
    b = ModelBundle.load(path)
    with pytest.raises(StreamError, match="decoder graph failed to run") as info:
        b.decode(np.zeros((2, *b.latent_shape), np.float32))
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    out, err = capfd.readouterr()  # onnxruntime's own log lines stay off the terminal
    assert "Gather" not in out + err and "EP Error" not in out + err


# --------------------------------------------------------------------------- wire reader
def test_wire_reader_agrees_with_onnx_on_exported_graphs(good):
    onnx = _onnx()
    from vcm.models.bundle import onnx_float16

    for name in ("encoder", "decoder"):
        for data in (good.section(name), onnx_float16(good.section(name))):
            ours = parse_model(data)
            ref = onnx.load_from_string(data)
            g = ours["graph"][0]
            assert [n["op_type"][0] for n in g["node"]] == [n.op_type for n in ref.graph.node]
            assert [t["name"][0] for t in g["initializer"]] == \
                [t.name for t in ref.graph.initializer]
            assert ours["ir_version"] == [ref.ir_version]
            assert [(o.get("domain", [""])[0], o["version"][0]) for o in ours["opset_import"]] \
                == [(o.domain, o.version) for o in ref.opset_import]
            ops = {n.op_type for n in ref.graph.node}
            assert ops <= onnx_check.ALLOWED_OPS, ops - onnx_check.ALLOWED_OPS
            check_model(data)


def test_wire_reader_truncations_match_protobuf(good):
    onnx = _onnx()
    from onnx import helper

    ident = helper.make_node("Identity", ["zero"], ["secret"], doc_string="d")
    data = decoder_graph(good, [ident], [])
    assert len(data) < 2000
    for cut in range(1, len(data)):  # (an empty model is refused outright)
        piece = data[:cut]
        try:
            onnx.ModelProto.FromString(piece)
            theirs = True
        except Exception:  # noqa: BLE001 - protobuf's DecodeError
            theirs = False
        try:
            parse_model(piece)
            ours = True
        except GraphError:
            ours = False
        assert ours == theirs, cut


def test_wire_reader_bounds(monkeypatch):
    onnx = _onnx()
    from onnx import TensorProto, helper

    typ = helper.make_tensor_type_proto(TensorProto.FLOAT, [1])
    for _ in range(40):
        typ = helper.make_sequence_type_proto(typ)
    g = helper.make_graph([], "g", [helper.make_value_info("x", typ)], [])
    deep = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()
    onnx.ModelProto.FromString(deep)  # valid protobuf ...
    with pytest.raises(GraphError, match="nested deeper"):
        parse_model(deep)  # ... refused before any recursion limit
    many = b"".join(b"\x42\x00" for _ in range(5000))  # 5000 empty opset_import entries
    monkeypatch.setattr(onnx_check, "MAX_FIELDS", 1000)
    with pytest.raises(GraphError, match="more than 1000"):
        parse_model(many)
    with pytest.raises(GraphError, match="unknown field"):
        parse_model(b"\xf8\x07\x01")  # field 127, varint
    with pytest.raises(GraphError, match="wire type"):
        parse_model(b"\x0a\x00")  # ir_version (field 1) as bytes
    with pytest.raises(GraphError, match="varint"):
        parse_model(b"\x08" + b"\xff" * 11)


# --------------------------------------------------------------------------- issue 9.3
def _with_meta(bundle_file: Path, out: Path, edit) -> Path:
    flags, secs = sections_of(bundle_file)
    meta = json.loads(secs["meta"])
    edit(meta)
    secs["meta"] = json.dumps(meta).encode()
    out.write_bytes(pack_sections(secs, flags))
    return out


def _load_within(path: Path, cap: int = 32 * 2**20) -> str:
    """Refusal of ``path`` with a tracemalloc peak under ``cap`` bytes."""
    tracemalloc.start()
    try:
        msg = refused(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < cap, (peak, msg)
    return msg


@pytest.mark.parametrize("key,value,words", [
    ("n_latent_vertices", 20_000_000, "latent.n_latent_vertices"),
    ("channels", 10**9, "latent.channels"),
    ("n_latent_vertices", 4.0, "integer"),
    ("n_latent_vertices", True, "integer"),
    ("global_row", "yes", "global_row"),
])
def test_latent_counts_beyond_the_file_are_refused(bundle_file, tmp_path, key, value, words):
    def edit(meta):
        meta["latent"][key] = value

    msg = _load_within(_with_meta(bundle_file, tmp_path / "bomb.vcmm", edit))
    assert words in msg


@pytest.mark.parametrize("value,words", [(10**12, "n_vertices"), (91, "template section"),
                                         (2**32 + 90, "n_vertices"), ("90", "integer")])
def test_vertex_count_beyond_the_file_is_refused(bundle_file, tmp_path, value, words):
    def edit(meta):
        meta["topology"]["n_vertices"] = value

    assert words in _load_within(_with_meta(bundle_file, tmp_path / "v.vcmm", edit))


def test_other_metadata_claims_are_checked(bundle_file, tmp_path):
    flags, secs = sections_of(bundle_file)
    cases = {
        "inf": secs["meta"].replace(b'"n_vertices": ', b'"n_vertices": Infinity, "x": '),
        "deep": secs["meta"][:-1] + b', "deep": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
        "big": secs["meta"][:-1] + b', "pad": "' + b" " * (17 << 20) + b'"}',
    }
    for name, meta in cases.items():
        path = tmp_path / f"{name}.vcmm"
        path.write_bytes(pack_sections({**secs, "meta": meta}, flags))
        _load_within(path, 96 * 2**20)  # the 17 MiB meta itself is in memory
    for edit, words in [
        (lambda m: m["latent"].__setitem__("names", ["x" * 300] + [None] * 2), "names"),
        (lambda m: m["topology"].__setitem__("n_cells", 10**9), "n_cells"),
        (lambda m: m["normalisation"].__setitem__("scale", -1.0), "scale"),
        (lambda m: m["normalisation"].__setitem__("centroid_mean", [0, 0]), "centroid"),
    ]:
        assert words in _load_within(_with_meta(bundle_file, tmp_path / "m.vcmm", edit))
    secs2 = dict(secs, latent_vertices=secs["latent_vertices"] + bytes(8 * 1000))
    (tmp_path / "lv.vcmm").write_bytes(pack_sections(secs2, flags))
    assert "latent_vertices section" in _load_within(tmp_path / "lv.vcmm")
    (tmp_path / "fl.vcmm").write_bytes(pack_sections(secs, flags | 0x100))
    refused(tmp_path / "fl.vcmm", "unknown flags")


def test_vcm_info_on_a_bomb_is_one_line_quickly(bundle_file, tmp_path):
    def edit(meta):
        meta["latent"]["n_latent_vertices"] = 500_000_000

    path = _with_meta(bundle_file, tmp_path / "bomb.vcmm", edit)
    tracemalloc.start()
    try:
        assert_user_error(["info", path], str(path), "n_latent_vertices")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 32 * 2**20


def _npy(arr: np.ndarray, shape=None) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": arr.dtype.str, "fortran_order": False,
              "shape": arr.shape if shape is None else shape})
    return buf.getvalue() + arr.tobytes()


@pytest.mark.parametrize("case", ["huge shape", "zip bomb", "pickle", "not a zip",
                                  "zip version", "encrypted"])
def test_hierarchy_npz_is_read_without_trusting_it(bundle_file, tmp_path, case):
    flags, secs = sections_of(bundle_file)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        if case == "huge shape":
            z.writestr("a.npy", _npy(np.zeros(4, np.int64), (10**12,)))
        elif case == "zip bomb":  # 64 MiB of zeros in ~64 KiB, over the ~1.7 MB cap for V=90
            z.writestr("a.npy", _npy(np.zeros(8 << 20, np.int64)))
        elif case == "pickle":
            z.writestr("a.npy", _npy(np.array([{"x": 1}], dtype=object)))
        else:
            z.writestr("a.npy", _npy(np.zeros(4, np.int64)))
    data = bytearray(buf.getvalue())
    central = data.rfind(b"PK\x01\x02")
    if case == "zip version":  # "version needed to extract" 10.9: zipfile's NotImplementedError
        data[central + 6] = 109
    elif case == "encrypted":  # flag bit 0: zipfile's RuntimeError (password required)
        data[central + 8] |= 1
    secs["hierarchy"] = bytes(data) if case != "not a zip" else b"PK\x03\x04junk"
    path = tmp_path / "h.vcmm"
    path.write_bytes(pack_sections(secs, flags))
    b = ModelBundle.load(path)  # the encoder side is only read when asked for
    tracemalloc.start()
    try:
        with pytest.raises(StreamError, match="hierarchy section is invalid") as info:
            b.hierarchy_arrays()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    assert peak < 32 * 2**20


def test_real_hierarchy_still_reads(good):
    arrays = good.hierarchy_arrays()
    assert arrays and all(isinstance(a, np.ndarray) for a in arrays.values())


# --------------------------------------------------------------------------- issue 11.6
def _latents(good: ModelBundle, n: int = 70) -> np.ndarray:
    rng = np.random.default_rng(5)
    return rng.standard_normal((n, *good.latent_shape)).astype(np.float32)


def test_decoding_is_bit_identical_for_any_thread_count(bundle_file, good):
    z = _latents(good)
    outs = []
    for threads in (1, 2, 3, 4):
        b = ModelBundle.load(bundle_file)
        b.threads = threads
        outs.append(b.decode(z))
    for out in outs[1:]:
        assert out.tobytes() == outs[0].tobytes()
    # Each frame decodes the same alone, in a short chunk or in a full one.
    b = ModelBundle.load(bundle_file)
    alone = np.concatenate([b.decode(z[i:i + 1]) for i in range(5)])
    assert alone.tobytes() == outs[0][:5].tobytes()
    b.chunk = 7
    assert b.decode(z).tobytes() == outs[0].tobytes()


@pytest.mark.skipif(shutil.which("taskset") is None or not hasattr(os, "sched_getaffinity"),
                    reason="needs taskset")
def test_decoding_on_one_core_matches(bundle_file, good, tmp_path):
    z = _latents(good, 20)
    np.save(tmp_path / "z.npy", z)
    code = ("import sys, numpy as np; from vcm.models.bundle import ModelBundle; "
            f"b = ModelBundle.load({str(bundle_file)!r}); "
            f"sys.stdout.write(b.decode(np.load({str(tmp_path / 'z.npy')!r})).tobytes().hex())")
    cpu = sorted(os.sched_getaffinity(0))[0]
    res = subprocess.run(["taskset", "-c", str(cpu), sys.executable, "-c", code],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    b = ModelBundle.load(bundle_file)
    b.threads = 2
    assert bytes.fromhex(res.stdout) == b.decode(z).tobytes()


# --------------------------------------------------------------------------- fuzz
def _fuzz_module():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_models.py"
    spec = importlib.util.spec_from_file_location("fuzz_models", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while it executes
    spec.loader.exec_module(mod)
    return mod


def test_fuzzed_bundles_load_or_are_refused_cleanly(bundle_file):
    fuzz = _fuzz_module()
    seed = bundle_file.read_bytes()
    tallies = fuzz.fuzz(seed, inputs=30, seed=99, time_limit=5.0, memory_cap=64 * 2**20)
    failures = [f for t in tallies.values() for f in t.failures]
    assert not failures, "\n".join(failures)
    for kind, t in tallies.items():
        assert t.tried == 30 and t.refused > 0, kind
    # Every truncation is refused (hashes), and some repacked mutants are still valid bundles.
    assert tallies["truncate"].ok == 0
    assert tallies["meta"].ok + tallies["section"].ok > 0


def test_fuzzed_piecewise_rigid_bundles_load_and_decode_or_are_refused_cleanly():
    """The version-2 kind (docs/format-bundle.md §4): mutants keep container version 2, and
    every accepted one decodes within the time and memory caps."""
    fuzz = _fuzz_module()
    seed = (Path(__file__).resolve().parent / "data" / "v2-strip-prigid.vcmm").read_bytes()
    tallies = fuzz.fuzz(seed, inputs=60, seed=7, time_limit=5.0, memory_cap=64 * 2**20, decode=True)
    failures = [f for t in tallies.values() for f in t.failures]
    assert not failures, "\n".join(failures)
    for kind, t in tallies.items():
        assert t.tried == 60 and t.refused > 0, kind
    assert tallies["truncate"].ok == 0


def test_fuzzed_packed_bundles_load_and_decode_or_are_refused_cleanly(bundle_file):
    """The packed layout (flag FLAG_PACKED, docs/format-bundle.md §5) of both kinds: every
    mutant is accepted and decodes, or is refused with one line, within the time and memory caps."""
    pytest.importorskip("onnx")
    fuzz = _fuzz_module()
    data = Path(__file__).resolve().parent / "data"
    seeds = (fuzz.packed_seed(bundle_file.read_bytes()),
             fuzz.packed_seed((data / "v2-strip-prigid.vcmm").read_bytes()),
             # Refitted by this writer: its basis in the mesh layout (BASIS_MESH, session 10).
             fuzz.packed_seed((data / "v3-grid-prigid-delta.vcmm").read_bytes()))
    assert unpack_sections(seeds[2], required=("meta",))[2]["basis"][8 + 4 * 6] == 2
    for n, seed in enumerate(seeds):
        assert unpack_sections(seed, required=("meta",))[1] & FLAG_PACKED
        tallies = fuzz.fuzz(seed, inputs=20, seed=11 + n, time_limit=5.0, memory_cap=64 * 2**20, decode=True)
        failures = [f for t in tallies.values() for f in t.failures]
        assert not failures, "\n".join(failures)
        for kind, t in tallies.items():
            assert t.tried == 20 and t.refused > 0, kind
        assert tallies["truncate"].ok == 0
