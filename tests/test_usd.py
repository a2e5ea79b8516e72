"""USD stages (.usd/.usda/.usdc through usd-core): points time samples as frames, faces as
cells, prim selection, validation as untrusted input, and every CLI command end to end.

Every USD file here is written by the test itself with pxr (not by vcm's writer), so the
reader is checked against files vcm did not make.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_user_error, grid_positions, grid_quads, run

from vcm.errors import InputError
from vcm.formats import CellKind, MeshSequence, Topology, read_sequence, write_sequence
from vcm.formats import usd as vcm_usd

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, Vt  # noqa: E402


# --------------------------------------------------------------------------- fixtures
def mixed_faces(nx: int = 4, ny: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A grid whose first quad is split in two triangles: ``faceVertexCounts`` (3, 3, 4, 4 ...)
    and ``faceVertexIndices``."""
    quads = grid_quads(nx, ny)
    a, b, c, d = quads[0]
    faces = [[a, b, c], [a, c, d]] + [list(q) for q in quads[1:]]
    return np.array([len(f) for f in faces], np.int32), np.concatenate(faces).astype(np.int32)


def frames_of(n_vertices: int, n_frames: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((n_vertices, 3)).astype(np.float32)
    t = np.arange(n_frames, dtype=np.float32)[:, None, None]
    return (base[None] + np.float32(0.1) * np.sin(t + base[None])).astype(np.float32)


def add_mesh(stage, prim: str, counts, indices, frames=None, static=None, times=None):
    """Define a UsdGeomMesh: ``frames`` [T, V, 3] as time samples at ``times`` (default
    0..T-1), or ``static`` [V, 3] as the default value."""
    mesh = UsdGeom.Mesh.Define(stage, prim)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
    points = mesh.CreatePointsAttr()
    if static is not None:
        points.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(static, np.float32)))
    for k, frame in enumerate(frames if frames is not None else []):
        t = k if times is None else times[k]
        points.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frame, np.float32)),
                   Usd.TimeCode(t))
    return mesh


def new_stage(path: Path, tcps: float | None = None, fps: float | None = None):
    layer = Sdf.Layer.CreateNew(str(path))
    stage = Usd.Stage.Open(layer)
    if tcps is not None:
        stage.SetTimeCodesPerSecond(tcps)
    if fps is not None:
        stage.SetFramesPerSecond(fps)
    return stage


def save(stage) -> None:
    assert stage.GetRootLayer().Save()


@pytest.fixture()
def mixed_usda(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray, np.ndarray]:
    """``cloth.usda``: one animated mesh of triangles and quads at 30 time codes/s."""
    counts, indices = mixed_faces()
    frames = frames_of(12, 5)
    path = tmp_path / "cloth.usda"
    stage = new_stage(path, tcps=30)
    add_mesh(stage, "/World/Cloth", counts, indices, frames)
    save(stage)
    return path, frames, counts, indices


@pytest.fixture()
def two_meshes(tmp_path: Path) -> Path:
    """``two.usdc``: animated /World/A (12 points) and /World/B (20 points)."""
    path = tmp_path / "two.usdc"
    stage = new_stage(path, tcps=24)
    counts, indices = mixed_faces()
    add_mesh(stage, "/World/A", counts, indices, frames_of(12, 4, 1))
    add_mesh(stage, "/World/B", [4] * 12, grid_quads(5, 4).ravel(), frames_of(20, 6, 2))
    save(stage)
    return path


# --------------------------------------------------------------------------- reading
def test_mixed_triangles_and_quads_read_as_polygon(mixed_usda) -> None:
    path, frames, counts, indices = mixed_usda
    seq = read_sequence(path)
    assert seq.n_frames == 5 and seq.n_vertices == 12 and seq.frame_rate == 30.0
    assert seq.topology.kind is CellKind.POLYGON
    np.testing.assert_array_equal(seq.topology.sizes, counts)
    np.testing.assert_array_equal(seq.topology.cells, indices)
    np.testing.assert_array_equal(seq.positions, frames)
    assert seq.frame_names[3] == f"{path} (/World/Cloth at time 3)"
    # Lazy: a later chunk alone reads the same values.
    np.testing.assert_array_equal(seq.read(2, 4), frames[2:4])


@pytest.mark.parametrize("corners,kind", [(3, CellKind.TRIANGLE), (4, CellKind.QUAD)])
def test_uniform_faces_give_triangles_or_quads(tmp_path: Path, corners: int, kind) -> None:
    quads = grid_quads(4, 3)
    cells = quads if corners == 4 else np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    path = tmp_path / f"k{corners}.usdc"
    stage = new_stage(path)
    add_mesh(stage, "/M", [corners] * len(cells), cells.ravel(), frames_of(12, 3))
    save(stage)
    seq = read_sequence(path)
    assert seq.topology.kind is kind and seq.topology.n_cells == len(cells)
    np.testing.assert_array_equal(seq.topology.cells, cells)
    assert seq.frame_rate is None  # the stage authors no rate


def test_static_points_are_one_frame(tmp_path: Path) -> None:
    counts, indices = mixed_faces()
    rest = grid_positions(4, 3)
    path = tmp_path / "rest.usda"
    stage = new_stage(path)
    add_mesh(stage, "/Rest", counts, indices, static=rest)
    save(stage)
    seq = read_sequence(path)
    assert seq.n_frames == 1 and seq.frame_names == [f"{path} (/Rest)"]
    np.testing.assert_array_equal(seq.positions[0], rest)


def test_frame_rate_from_frames_per_second_and_sample_spacing(tmp_path: Path) -> None:
    counts, indices = mixed_faces()
    cases = [  # (tcps, fps, times, expected)
        (None, 25, [1, 2, 3], 25.0),           # framesPerSecond when it is all there is
        (24, None, [0, 0.5, 1.0, 1.5], 48.0),  # half-step samples: twice the time codes' rate
        (24, None, [0, 1, 3], None),            # uneven: no single rate
    ]
    for k, (tcps, fps, times, expected) in enumerate(cases):
        path = tmp_path / f"rate{k}.usda"
        stage = new_stage(path, tcps=tcps, fps=fps)
        add_mesh(stage, "/M", counts, indices, frames_of(12, len(times)), times=times)
        save(stage)
        seq = read_sequence(path)
        assert seq.n_frames == len(times) and seq.frame_rate == expected, (k, seq.frame_rate)


def test_prim_selection_and_listing_error(two_meshes: Path) -> None:
    line = assert_user_error(["info", two_meshes], "two.usdc", "/World/A", "/World/B",
                             "--prim")
    assert "2 animated meshes" in line
    code, out, err = run("info", two_meshes, "--prim", "/World/B", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["vertices"] == 20 and data["frames"] == 6 and data["cell_kind"] == "quad"
    assert data["frame_rate"] == 24.0
    # The choice does not stick to later runs in the same process.
    assert_user_error(["info", two_meshes], "2 animated meshes")
    assert_user_error(["info", two_meshes, "--prim", "/World/C"], "no prim at /World/C",
                      "/World/A, /World/B")
    assert_user_error(["info", two_meshes, "--prim", "/World"], "not a Mesh")
    assert_user_error(["info", two_meshes, "--prim", "World/A"], "absolute prim path")
    assert vcm_usd.read(two_meshes, prim="/World/A").n_vertices == 12


def test_one_animated_mesh_among_static_ones_is_chosen(tmp_path: Path) -> None:
    counts, indices = mixed_faces()
    path = tmp_path / "scene.usda"
    stage = new_stage(path)
    add_mesh(stage, "/Ground", [4] * 12, grid_quads(5, 4).ravel(), static=grid_positions(5, 4))
    add_mesh(stage, "/Cloth", counts, indices, frames_of(12, 3))
    add_mesh(stage, "/Rock", counts, indices, static=grid_positions(4, 3))
    save(stage)
    seq = read_sequence(path)
    assert seq.n_vertices == 12 and seq.n_frames == 3
    # Only static meshes, several of them: the error lists them.
    path2 = tmp_path / "static.usda"
    stage = new_stage(path2)
    add_mesh(stage, "/Ground", [4] * 12, grid_quads(5, 4).ravel(), static=grid_positions(5, 4))
    add_mesh(stage, "/Rock", counts, indices, static=grid_positions(4, 3))
    save(stage)
    assert_user_error(["info", path2], "2 meshes, none animated", "/Ground, /Rock")


# --------------------------------------------------------------------------- validation
def _one_mesh(tmp_path: Path, name: str, counts, indices, frames, times=None) -> Path:
    path = tmp_path / name
    stage = new_stage(path)
    add_mesh(stage, "/M", counts, indices, frames, times=times)
    save(stage)
    return path


def test_bad_faces_are_one_line_errors(tmp_path: Path) -> None:
    frames = frames_of(4, 2)
    cases = [
        ("range.usda", [3, 3], [0, 1, 2, 1, 3, 4], "refers to point 4 but the mesh has 4 points"),
        ("negative.usda", [3], [0, -1, 2], "refers to point -1"),
        ("sum.usda", [3, 4], [0, 1, 2, 1, 3, 2], "add up to 7 but faceVertexIndices has 6"),
        ("small.usda", [3, 2], [0, 1, 2, 1, 3], "face 1 has 2 vertices"),
        ("empty.usda", [], [], "no faces"),
    ]
    for name, counts, indices, needle in cases:
        path = _one_mesh(tmp_path, name, counts, indices, frames)
        assert_user_error(["info", path], name, needle)
        with pytest.raises(InputError, match=name):
            read_sequence(path)


def test_point_count_change_names_the_time_code(tmp_path: Path) -> None:
    counts, indices = mixed_faces()
    frames = list(frames_of(12, 4))
    frames[2] = np.concatenate([frames[2], frames[2][:1]])  # 13 points at time code 20
    path = _one_mesh(tmp_path, "grow.usdc", counts, indices, frames, times=[0, 10, 20, 30])
    assert_user_error(["info", path], "grow.usdc (/M at time 20)", "has 13 points",
                      "time 0 has 12")


def test_non_finite_points_name_the_time_code(tmp_path: Path) -> None:
    counts, indices = mixed_faces()
    frames = frames_of(12, 3)
    frames[1, 7, 2] = np.inf
    path = _one_mesh(tmp_path, "inf.usda", counts, indices, frames)
    assert "inf" in path.read_text()
    assert_user_error(["info", path], "inf.usda (/M at time 1)", "NaN or Inf", "vertex 7")


def test_animated_faces_must_not_change(tmp_path: Path) -> None:
    counts, indices = mixed_faces()
    # Faces written at every frame (as some exporters do) but equal: accepted.
    same = tmp_path / "same.usdc"
    stage = new_stage(same)
    mesh = add_mesh(stage, "/M", counts, indices, frames_of(12, 3))
    for t in range(3):
        mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([int(c) for c in counts]), Usd.TimeCode(t))
    save(stage)
    seq = read_sequence(same)
    assert seq.n_frames == 3 and seq.positions.shape == (3, 12, 3)
    np.testing.assert_array_equal(seq.topology.sizes, counts)
    path = tmp_path / "topo.usda"
    stage = new_stage(path)
    mesh = add_mesh(stage, "/M", counts, indices, frames_of(12, 3))
    attr = mesh.GetFaceVertexIndicesAttr()
    attr.Set(Vt.IntArray([int(i) for i in indices]), Usd.TimeCode(0))
    attr.Set(Vt.IntArray([int(i) for i in indices[::-1]]), Usd.TimeCode(2))
    save(stage)
    assert_user_error(["info", path], "topo.usda (/M at time 2)", "faces differ")


def test_malformed_files_are_one_line_errors(tmp_path: Path) -> None:
    (tmp_path / "garbage.usdc").write_bytes(b"PXR-USDC" + bytes(range(256)) * 4)
    (tmp_path / "text.usdc").write_text("not a crate file\n")
    (tmp_path / "cut.usda").write_text('#usda 1.0\ndef Mesh "M" {\n int[] faceVertexCounts = [3,\n')
    (tmp_path / "typed.usda").write_text(
        '#usda 1.0\ndef Mesh "M" {\n float[] faceVertexCounts = [3]\n'
        ' int[] faceVertexIndices = [0, 1, 2]\n point3f[] points = [(0,0,0), (1,0,0), (0,1,0)]\n}\n')
    (tmp_path / "nomesh.usda").write_text('#usda 1.0\ndef Xform "X" {\n}\n')
    (tmp_path / "sub.usda").write_text('#usda 1.0\n(\n subLayers = [@missing.usda@]\n)\n')
    (tmp_path / "empty.usd").write_bytes(b"")
    # pxr quotes the bad bytes in its message, which then is not UTF-8 either.
    (tmp_path / "latin.usda").write_bytes(b'#usda 1.0\ndef Mesh "M" {\n int[] x = [3\x96]\n}\n')
    for name, needle in [("garbage.usdc", "cannot read USD"), ("text.usdc", "cannot read USD"),
                         ("latin.usda", "malformed file"),
                         ("cut.usda", "parse error"), ("typed.usda", "must be an int[] array"),
                         ("nomesh.usda", "no UsdGeomMesh"), ("sub.usda", "missing.usda"),
                         ("empty.usd", "empty file")]:
        line = assert_user_error(["info", tmp_path / name], name, needle)
        assert "pxrInternal" not in line


def test_damaged_crate_files_fail_cleanly(tmp_path: Path, capfd) -> None:
    """Bytes flipped or cut in a crate file: either frames that read (the damage hit point
    data) or one InputError, never another exception, and no pxr noise on stderr."""
    good = tmp_path / "good.usdc"
    write_sequence(_tiny_seq(), good)
    data = good.read_bytes()
    rng = np.random.default_rng(7)
    failed = 0
    for k in range(40):
        b = bytearray(data)
        for i in rng.integers(88, len(b), size=int(rng.choice([1, 4, 16]))):
            b[i] = int(rng.integers(256))
        if k % 5 == 0:
            b = b[: int(rng.integers(16, len(b)))]
        path = tmp_path / f"bad{k}.usdc"
        path.write_bytes(bytes(b))
        try:
            read_sequence(path).read()
        except InputError as err:
            assert str(err).startswith(str(path)) and "\n" not in str(err)
            failed += 1
    assert failed > 20
    assert "madvise" not in capfd.readouterr().err


def test_missing_usd_core_is_one_line(tmp_path: Path, monkeypatch, mixed_usda) -> None:
    for mod in [m for m in sys.modules if m == "pxr" or m.startswith("pxr.")]:
        monkeypatch.setitem(sys.modules, mod, None)
    assert_user_error(["info", mixed_usda[0]], "cloth.usda", "pip install usd-core")
    with pytest.raises(InputError, match="pip install usd-core"):
        write_sequence(_tiny_seq(), tmp_path / "out.usda")
    assert not (tmp_path / "out.usda").exists()


# --------------------------------------------------------------------------- writing
def _tiny_seq(frame_rate: float | None = 12.0) -> MeshSequence:
    counts, indices = mixed_faces()
    topo = Topology(12, CellKind.POLYGON, indices, counts)
    return MeshSequence.from_arrays(frames_of(12, 4, 5), topo, frame_rate=frame_rate)


@pytest.mark.parametrize("ext", [".usda", ".usdc", ".usd"])
def test_write_read_roundtrip(tmp_path: Path, ext: str) -> None:
    seq = _tiny_seq()
    out = tmp_path / f"out{ext}"
    assert write_sequence(seq, out) == [out]
    back = read_sequence(out)
    np.testing.assert_array_equal(back.positions, seq.positions)
    assert back.topology.same_as(seq.topology) and back.frame_rate == 12.0
    # The file is what its extension says, and what pxr itself reads.
    head = out.read_bytes()[:8]
    assert head == (b"#usda 1." if ext == ".usda" else b"PXR-USDC")
    stage = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(stage.GetDefaultPrim())
    assert str(mesh.GetPath()) == vcm_usd.WRITE_PRIM and mesh.GetSubdivisionSchemeAttr().Get() == "none"
    assert mesh.GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0, 3.0]
    assert stage.GetTimeCodesPerSecond() == 12.0
    np.testing.assert_allclose(np.asarray(mesh.GetExtentAttr().Get(2)),
                               [seq.positions[2].min(0), seq.positions[2].max(0)])
    # No rate in, none written, none read back.
    write_sequence(_tiny_seq(None), out)
    assert read_sequence(out).frame_rate is None
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # no temporary left


def test_tetrahedra_are_refused_and_failures_leave_outputs_alone(tmp_path: Path,
                                                                  tet_sequence) -> None:
    with pytest.raises(InputError, match="cannot store tetra"):
        write_sequence(tet_sequence, tmp_path / "tet.usda")
    assert not (tmp_path / "tet.usda").exists()
    # A NaN met while writing: the existing output stays as it was, no temporary is left.
    out = tmp_path / "keep.usdc"
    write_sequence(_tiny_seq(), out)
    before = out.read_bytes()
    bad = _tiny_seq().positions
    bad[3, 2, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        write_sequence(MeshSequence.from_arrays(bad, _tiny_seq().topology), out)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == [out.name]


# --------------------------------------------------------------------------- CLI end to end
def test_cli_convert_usd_npz_usd_is_exact(mixed_usda, tmp_path: Path) -> None:
    path, frames, counts, indices = mixed_usda
    assert run("convert", path, "-o", tmp_path / "c.npz")[0] == 0
    with np.load(tmp_path / "c.npz") as z:
        np.testing.assert_array_equal(z["positions"], frames)
        np.testing.assert_array_equal(z["cells"], indices)
        np.testing.assert_array_equal(z["sizes"], counts)
        assert float(z["frame_rate"]) == 30.0
    code, _, err = run("convert", tmp_path / "c.npz", "-o", tmp_path / "back.usdc")
    assert code == 0, err
    back = read_sequence(tmp_path / "back.usdc")
    np.testing.assert_array_equal(back.positions, frames)
    assert back.frame_rate == 30.0
    hashes = {json.loads(run("info", p, "--json")[1])["topology_hash"]
              for p in (path, tmp_path / "c.npz", tmp_path / "back.usdc")}
    assert len(hashes) == 1
    # USD to per-frame OBJ and back to USD text: still the same numbers.
    assert run("convert", path, "-o", tmp_path / "frames")[0] == 0
    assert len(list((tmp_path / "frames").glob("frame_*.obj"))) == 5
    assert run("convert", tmp_path / "frames", "-o", tmp_path / "again.usda")[0] == 0
    np.testing.assert_array_equal(read_sequence(tmp_path / "again.usda").positions, frames)


@pytest.mark.slow
def test_cli_train_compress_decompress_archive_on_usd(tmp_path: Path) -> None:
    """A tiny model (about 2 s of training) on a USD flag; compress with an error bound,
    decompress to USD, archive the USD cache."""
    pytest.importorskip("torch")
    n, t = 8, 16
    x, y = np.meshgrid(np.arange(n, dtype=np.float32), np.arange(n, dtype=np.float32))
    phase = np.linspace(0, 3, t, dtype=np.float32)[:, None]
    z = np.sin(0.5 * x.ravel()[None] + phase)
    frames = np.stack([np.broadcast_to(x.ravel(), z.shape), np.broadcast_to(y.ravel(), z.shape),
                       z], -1).astype(np.float32)
    quads = grid_quads(n, n)
    src = tmp_path / "flag.usdc"
    stage = new_stage(src, tcps=25)
    add_mesh(stage, "/World/Flag", [4] * len(quads), quads.ravel(), frames)
    add_mesh(stage, "/World/Pole", [4], [0, 1, 2, 3], static=frames[0, :4])
    save(stage)
    light = tmp_path / "light.json"
    light.write_text(json.dumps({"channels": [8, 16], "basis_size": 8, "max_neighbors": 9}))

    code, _, err = run("train", src, "-o", tmp_path / "m.vcmm", "--epochs", "3", "--config",
                       light)
    assert code == 0, err
    code, out, err = run("compress", src, "-m", tmp_path / "m.vcmm", "-o", tmp_path / "f.vcm",
                         "--max-error", "0.01")
    assert code == 0, err
    code, _, err = run("decompress", tmp_path / "f.vcm", "-m", tmp_path / "m.vcmm", "-o",
                       tmp_path / "out.usda")
    assert code == 0, err
    back = read_sequence(tmp_path / "out.usda")
    assert back.n_frames == t and back.frame_rate == 25.0
    assert back.topology.kind is CellKind.QUAD
    np.testing.assert_array_equal(back.topology.cells, quads)
    assert np.abs(back.positions - frames).max() <= 0.01 * (1 + 1e-6)
    code, out, err = run("info", tmp_path / "f.vcm", "--json")
    assert code == 0 and json.loads(out)["frames"] == t

    archive = tmp_path / "archive"
    code, out, err = run("archive", src, "-o", archive, "-m", tmp_path / "m.vcmm",
                         "--max-error", "0.01")
    assert code == 0, (out, err)
    manifest = json.loads((archive / "manifest.json").read_text())
    [entry] = manifest["entries"]
    assert entry["name"] == "flag" and entry["frames"] == t
    code, _, err = run("decompress", archive / entry["stream"], "-m", tmp_path / "m.vcmm", "-o",
                       tmp_path / "arch.usdc")
    assert code == 0, err
    assert np.abs(read_sequence(tmp_path / "arch.usdc").positions - frames).max() <= 0.01 * (1 + 1e-6)
