"""vcm.pipeline as the door (issue 20): it changes no byte the codec writes, the layers above
it import neither the models nor the codec, and the Python API works in bytes too."""

from __future__ import annotations

import ast
import io
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO, ROOT, run, shared_path

import vcm
import vcm.pipeline as pipeline
from vcm.codec import CodecParams, compress
from vcm.errors import InputError, StreamError
from vcm.formats import MeshSequence, read_sequence, sequence_info, write_sequence
from vcm.formats.sequence import DEFAULT_CHUNK


def _direct_bytes(seq: MeshSequence, bound: float, model=None, embedded: bytes | None = None) -> bytes:
    """The stream the codec itself writes for ``seq`` with the pipeline's settings."""
    buf = io.BytesIO()
    params = CodecParams(max_error=bound, frame_rate=seq.frame_rate)
    compress(seq.chunks(DEFAULT_CHUNK), model, buf, params, topology=seq.topology, embedded_model=embedded,
             total_frames=seq.n_frames)
    return buf.getvalue()


def _demo(n: int = 40) -> MeshSequence:
    seq = read_sequence(DEMO)
    return MeshSequence.from_arrays(seq.read(0, n), seq.topology, frame_rate=seq.frame_rate)


# --------------------------------------------------------------------------- same bytes
def test_the_door_writes_the_codecs_own_bytes() -> None:
    """Default bound (Draco-11's error), a share of the diagonal and a given PCA model: the
    stream compress_sequence writes is byte for byte the codec's."""
    seq = _demo()
    lo, hi = seq.bbox()
    data, choice = pipeline.encode_sequence_bytes(seq, model_kind="none")
    assert choice.kind == "none"
    assert data == _direct_bytes(seq, pipeline.default_max_error(lo, hi))
    data, _ = pipeline.encode_sequence_bytes(seq, max_error="0.05%")
    assert data == _direct_bytes(seq, 0.0005 * float(np.linalg.norm(hi - lo)))
    pca = pipeline.fit_pca(seq, k=8)
    data, choice = pipeline.encode_sequence_bytes(seq, model=pca, max_error=0.002)
    assert choice.kind.startswith("pca") and data == _direct_bytes(seq, 0.002, pipeline.BundleModel(pca))


@pytest.mark.slow
@pytest.mark.parametrize("folder, frames", [("samba/frames.tar.xz", 40), ("elastic-cow/frames.tar.xz", 64),
                                            ("lowpoly-cat-run/frames", 36)])
def test_shared_sets_same_bytes_through_the_door(folder: str, frames: int) -> None:
    seq = read_sequence(shared_path(*folder.split("/")))
    seq = MeshSequence.from_arrays(seq.read(0, frames), seq.topology)
    lo, hi = seq.bbox()
    data, _ = pipeline.encode_sequence_bytes(seq)
    assert data == _direct_bytes(seq, pipeline.default_max_error(lo, hi))


def test_threads_change_no_byte_and_verify_measures_the_error() -> None:
    seq = _demo(130)
    one, _ = pipeline.encode_sequence_bytes(seq, max_error=0.001, threads=1)
    two, _ = pipeline.encode_sequence_bytes(seq, max_error=0.001, threads=2)
    assert one == two
    worst = pipeline.verify_stream(one, seq, threads=2)
    assert 0 < worst <= 0.001 * (1 + 1e-6)
    shifted = MeshSequence.from_arrays(seq.positions + np.float32(0.01), seq.topology)
    assert pipeline.verify_stream(one, shifted) > 0.009
    with pytest.raises(InputError, match="threads"):
        pipeline.encode_sequence_bytes(seq, threads=0)


# --------------------------------------------------------------------------- checks once
@pytest.mark.parametrize("options, needle", [
    ({"step": 0.1, "rate": 2.0}, "at most one"),
    ({"mean_error": -1.0}, "positive"),
    ({"lossy": True}, "needs a model"),
    ({"lossy": True, "lossless": True}, "contradict"),
    ({"lossless": True, "max_error": 0.1}, "drop --max-error"),
    ({"model_kind": "pca", "lossless": True}, "without a model"),
    ({"model_kind": "maybe"}, "--model-kind"),
])
def test_settings_are_refused_before_any_frame_is_read(options: dict, needle: str) -> None:
    class Unreadable(MeshSequence):
        def read(self, start: int = 0, stop: int | None = None) -> np.ndarray:
            raise AssertionError("a frame was read before the settings were checked")

    seq = _demo(4)
    seq = Unreadable(topology=seq.topology, source=seq.source)
    with pytest.raises(InputError, match=needle):
        pipeline.compress_sequence(seq, io.BytesIO(), **options)


def test_parse_error_shares_and_zero() -> None:
    lo, hi = np.zeros(3), np.array([3.0, 4.0, 0.0])
    assert pipeline.parse_error("10%", lo, hi) == pytest.approx(0.5)
    assert pipeline.parse_error("0.25") == 0.25
    assert pipeline.parse_error("0", allow_zero=True) == 0.0
    for bad in ("0", "-1", "nan", "abc", "x%"):
        with pytest.raises(InputError):
            pipeline.parse_error(bad, lo, hi)
    with pytest.raises(InputError, match="share"):
        pipeline.parse_error("1%")


# --------------------------------------------------------------------------- bytes API
def test_encode_decode_in_bytes(tri_sequence: MeshSequence) -> None:
    x, cells = tri_sequence.positions, tri_sequence.topology.cells
    data = vcm.encode(x, cells, max_error=0.001)
    assert isinstance(data, bytes) and data[:4] == Path(_write(data)).read_bytes()[:4]
    out = vcm.decode(data)
    assert isinstance(out, vcm.Decoded) and out.sizes is None
    assert out.positions.shape == x.shape and np.abs(out.positions - x).max() <= 0.001 * (1 + 1e-6)
    np.testing.assert_array_equal(out.cells, cells)
    part = vcm.decode(data, frames=(2, 5))
    np.testing.assert_array_equal(part.positions, out.positions[2:5])
    one = vcm.encode(x[0], cells, max_error=0.001)
    assert vcm.decode(one).positions.shape == (1, *x.shape[1:])


def _write(data: bytes) -> str:
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".vcm", delete=False) as f:
        f.write(data)
    return f.name


def test_polygons_come_back_with_their_sizes(polygon_sequence: MeshSequence) -> None:
    topo = polygon_sequence.topology
    faces = np.split(topo.cells, np.cumsum(topo.sizes)[:-1])
    out = vcm.decode(vcm.encode(polygon_sequence.positions, faces))
    np.testing.assert_array_equal(out.sizes, topo.sizes)
    np.testing.assert_array_equal(out.cells, topo.cells)


def test_lossless_is_bit_exact_and_zero_means_lossless(tri_sequence: MeshSequence) -> None:
    if not pipeline.lossless_available():
        with pytest.raises(InputError, match="lossless"):
            vcm.encode(tri_sequence.positions, tri_sequence.topology.cells, max_error=0)
        pytest.skip("this codec has no lossless mode yet")
    x, cells = tri_sequence.positions, tri_sequence.topology.cells
    data = vcm.encode(x, cells, max_error=0)
    assert data == vcm.encode(x, cells, lossless=True)
    assert vcm.decode(data).positions.tobytes() == x.tobytes()


def test_bad_bytes_are_one_error() -> None:
    with pytest.raises(InputError, match="bytes"):
        vcm.decode("seq.vcm")
    with pytest.raises(StreamError):
        vcm.decode(b"VCM1" + bytes(60))
    with pytest.raises(InputError, match="cells"):
        vcm.encode(np.zeros((2, 4, 3), np.float32), None)
    with pytest.raises(InputError, match=r"\[T, V, 3\]"):
        vcm.encode(np.zeros((2, 4, 2), np.float32), np.array([[0, 1, 2]]))


# --------------------------------------------------------------------------- layers
def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_cli_and_archive_import_neither_models_nor_codec() -> None:
    """The layers above the door reach the models and the codec only through it."""
    reaching = {}
    for package in ("cli", "archive"):
        for path in sorted((ROOT / "vcm" / package).glob("*.py")):
            bad = sorted(n for n in _imports(path) if n.split(".")[:2] in (["vcm", "models"], ["vcm", "codec"]))
            if bad:
                reaching[f"{package}/{path.name}"] = bad
    assert not reaching, reaching


def test_no_context_variables_in_formats() -> None:
    users = [p.name for p in (ROOT / "vcm" / "formats").glob("*.py") if "contextvars" in _imports(p)]
    assert not users


def test_prim_is_an_argument() -> None:
    with pytest.raises(InputError, match="only USD"):
        read_sequence(DEMO, prim="/World/Cloth")


def test_decoded_frames_read_in_any_order() -> None:
    seq = _demo(50)
    data, _ = pipeline.encode_sequence_bytes(seq, max_error=0.001, chunk_frames=16)
    whole = pipeline.open_decoded(data).positions
    part = pipeline.open_decoded(data, start=5, stop=45)
    for a, b in ((30, 35), (0, 3), (14, 18), (39, 40), (0, 40)):  # backwards, across chunks, to the end
        np.testing.assert_array_equal(part.read(a, b), whole[5 + a:5 + b])
    with pytest.raises(InputError, match="outside"):
        pipeline.open_decoded(data, start=40, stop=60)


def test_describe_is_what_info_prints(tri_sequence: MeshSequence, tmp_path: Path) -> None:
    path = tmp_path / "tri.npz"
    write_sequence(tri_sequence, path)
    info = pipeline.describe([path])
    assert info == sequence_info(read_sequence(path)) and info["frames"] == 6
    code, out, _ = run("info", path, "--json")
    assert code == 0 and json.loads(out) == json.loads(json.dumps(info))
    stream = tmp_path / "tri.vcm"
    pipeline.compress_sequence(tri_sequence, stream)
    assert pipeline.describe([stream])["frames"] == 6


def test_the_python_api_example_runs(tmp_path: Path) -> None:
    """examples/python_api.py, what the README's Python section shows, asserts its own results."""
    import subprocess
    import sys

    if not pipeline.lossless_available():
        pytest.skip("the example codes losslessly")
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "python_api.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "lossless:" in done.stdout and (tmp_path / "api.vcm").is_file()


def test_every_door_name_is_found_and_info_needs_no_codec() -> None:
    """Every exported name resolves (the package imports its modules on first use), and reading
    a sequence's summary does not import the codec (``vcm info`` stays fast)."""
    import subprocess
    import sys

    assert set(pipeline.__all__) == set(pipeline._HOMES)
    for name in pipeline.__all__:
        assert getattr(pipeline, name) is not None
    code = ("import sys; from vcm.pipeline import describe; describe([sys.argv[1]]); "
            "print('vcm.codec' in sys.modules, 'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code, str(DEMO)], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["False", "False"], done.stderr


# --------------------------------------------------------------------------- the PCA trial
def test_pca_trial_is_bounded_at_any_size() -> None:
    """The auto/pca trial codes a bounded share of the frames: about 1/32 of the sequence
    (4..64 frames), at most 64 MiB of float32, and searches the step on at most 4 frames and
    32 MiB (1.2M vertices x 1,000 frames searched 128 frames 16 times before)."""
    from vcm.pipeline.compressing import trial_sizes

    assert trial_sizes(525, 9_971) == (16, 4)
    assert trial_sizes(40, 9_971) == (4, 4)
    assert trial_sizes(5_000, 2_000) == (64, 4)
    n_trial, n_step = trial_sizes(1_000, 1_200_000)
    assert n_trial * 12 * 1_200_000 <= 64 << 20 or n_trial == 2
    assert n_step * 3 * 1_200_000 <= 1 << 23 or n_step == 1
    assert trial_sizes(1, 100) == (1, 1)


def test_payload_only_codes_the_same_chunks_without_sections() -> None:
    """``payload_only`` (the trials' measurement) codes the chunks the stream holds, byte for
    byte as many, and encodes no topology section."""
    seq = _demo()
    lo, hi = seq.bbox()
    params = CodecParams(max_error=pipeline.default_max_error(lo, hi))
    full, trial = io.BytesIO(), io.BytesIO()
    x = seq.read(0, seq.n_frames)
    report = compress(x, None, full, params, topology=seq.topology)
    measured = compress(x, None, trial, params, topology=seq.topology, payload_only=True)
    stream = vcm.codec.open_stream(full.getvalue())
    from vcm.codec.stream import CHUNK_HEAD_SIZE

    index = list(stream.chunk_index)
    assert measured.payload_bytes == report.payload_bytes
    assert report.payload_bytes == sum(e.size for e in index) - CHUNK_HEAD_SIZE * len(index)
    topo_bytes = stream.info()["topology_bytes"]
    assert topo_bytes > 0 and len(trial.getvalue()) <= len(full.getvalue()) - topo_bytes


def test_forced_pca_is_coded_at_the_trials_step() -> None:
    """``--model-kind pca`` returns the bundle, the estimates and the step its trial found,
    and the stream is coded at that step (no second search)."""
    seq = _demo()
    lo, hi = seq.bbox()
    bundle, note, step = pipeline.choose_pca(seq, pipeline.default_max_error(lo, hi), force=True)
    assert bundle is not None and step is not None and step > 0 and "pca K=8" in note
    data, choice = pipeline.encode_sequence_bytes(seq, model_kind="pca")
    assert choice.kind.startswith("pca K=")
    assert float(vcm.codec.open_stream(data).header.step[0]) == pytest.approx(step, rel=1e-6)


def test_one_pca_fit_gives_every_k_byte_for_byte() -> None:
    """The trial's K ladder comes from one SVD: each model is the one a fit with that K gives."""
    from vcm.pipeline.models import fit_pca, fit_pca_ladder

    seq = _demo()
    x = seq.read(0, seq.n_frames)
    ladder = fit_pca_ladder(x, seq.topology, (8, 16, 32))
    for k in (8, 16, 32):
        assert ladder[k].k == k
        assert ladder[k].to_bytes() == fit_pca(x, seq.topology, k).to_bytes()


def test_no_exported_name_is_also_a_submodule():
    # A lazily exported name equal to a submodule's name is replaced by the module as soon as
    # that submodule is imported (the import system binds it on the package), so `from
    # vcm.pipeline import describe` returned a module once `bench` had been looked up first.
    import pkgutil

    import vcm.pipeline as pipeline

    submodules = {m.name for m in pkgutil.iter_modules(pipeline.__path__)}
    assert submodules, "no submodules found"
    assert not submodules & set(pipeline.__all__)
    import vcm.pipeline.describing  # noqa: F401

    assert callable(pipeline.bench) and callable(pipeline.describe)
