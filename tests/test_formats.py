"""Readers and writers of vcm.formats: round trips, laziness, validation, the shared data."""

from __future__ import annotations

import io
import json
import os
import re
import struct
import tarfile
from pathlib import Path

import numpy as np
import pytest
from helpers import write_obj
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vcm.errors import InputError
from vcm.formats import (
    MeshSequence,
    Topology,
    load_topology,
    natural_sorted,
    read_mesh,
    read_sequence,
    write_sequence,
)
from vcm.formats import obj as obj_format
from vcm.formats.registry import known_extensions
from vcm.formats.sequence import FileListSource
from vcm.formats.topology import CellKind

HORSE = "horse-gallop"
CAT = "lowpoly-cat-run"


def same(a: MeshSequence, b: MeshSequence) -> None:
    """Bit-exact positions and identical cells."""
    assert a.n_frames == b.n_frames
    assert a.topology.kind is b.topology.kind
    assert np.array_equal(a.topology.cells, b.topology.cells)
    if a.topology.sizes is not None:
        assert np.array_equal(a.topology.sizes, b.topology.sizes)
    assert a.topology.hash() == b.topology.hash()
    pa, pb = a.positions, b.positions
    assert pa.dtype == pb.dtype == np.float32
    assert np.array_equal(pa.view(np.uint32), pb.view(np.uint32))


TRI_POS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
TRI_FACES = [[0, 1, 2], [1, 3, 2]]


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("folder", [HORSE, CAT])
@pytest.mark.parametrize("via", [".pc2", ".npz", ".mdd"])
def test_obj_cache_obj_bit_exact(shared_frames, tmp_path, folder, via):
    frames = shared_frames(folder, 5)
    seq = read_sequence([str(p) for p in frames])
    assert seq.n_frames == 5
    written = write_sequence(seq, tmp_path / f"seq{via}")
    assert written[0] == tmp_path / f"seq{via}"
    if via != ".npz":
        assert written[1] == tmp_path / "seq.obj" and written[1].is_file()
        back = read_sequence([written[0]], topology=written[1])
    else:
        back = read_sequence([written[0]])
    same(seq, back)
    objs = write_sequence(back, tmp_path / "out")
    assert [p.name for p in objs] == [f"frame_{i:05d}.obj" for i in range(1, 6)]
    same(seq, read_sequence(tmp_path / "out"))


def test_cat_quads_kept(shared_frames, tmp_path):
    seq = read_sequence(shared_frames(CAT, 2))
    assert seq.topology.kind is CellKind.POLYGON
    assert set(np.unique(seq.topology.sizes).tolist()) == {3, 4}
    assert seq.n_vertices == 398 and seq.topology.n_cells == 482
    # The written OBJ has the same f lines, corner for corner.
    write_sequence(seq, tmp_path / "o", fmt="obj")
    text = (tmp_path / "o" / "frame_00001.obj").read_text()
    f_lines = [ln for ln in text.splitlines() if ln.startswith("f ")]
    assert len(f_lines) == 482
    assert {len(ln.split()) - 1 for ln in f_lines} == {3, 4}


@pytest.mark.parametrize("fmt", ["obj", "ply", "off", "vtu"])
@pytest.mark.parametrize("which", ["tri_sequence", "quad_sequence", "polygon_sequence"])
def test_frame_format_round_trip(request, tmp_path, fmt, which):
    seq = request.getfixturevalue(which)
    written = write_sequence(seq, tmp_path / "d", fmt=fmt)
    assert len(written) == seq.n_frames and all(p.suffix == "." + fmt for p in written)
    back = read_sequence(tmp_path / "d")
    same(seq, back)
    if "rgb" in seq.attributes and fmt in ("obj", "ply"):
        assert np.allclose(back.attributes["rgb"][0], seq.attributes["rgb"][0], atol=1e-6)


def test_ply_ascii_and_big_endian_read(tmp_path):
    head = ("ply\nformat {fmt} 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
            "element face 2\nproperty list uchar int vertex_indices\nend_header\n")
    body = "".join(f"{x} {y} {z} 255 0 51\n" for x, y, z in TRI_POS.tolist())
    body += "3 0 1 2\n4 0 1 3 2\n"
    (tmp_path / "a.ply").write_text(head.format(fmt="ascii") + body)
    verts = b"".join(struct.pack(">fffBBB", *p, 255, 0, 51) for p in TRI_POS.tolist())
    faces = struct.pack(">Biii", 3, 0, 1, 2) + struct.pack(">Biiii", 4, 0, 1, 3, 2)
    (tmp_path / "b.ply").write_bytes(head.format(fmt="binary_big_endian").encode() + verts
                                     + faces)
    for name in ("a.ply", "b.ply"):
        seq = read_mesh(tmp_path / name)
        assert np.array_equal(seq.positions[0], TRI_POS)
        assert seq.topology.kind is CellKind.POLYGON
        assert seq.topology.sizes.tolist() == [3, 4]
        assert seq.topology.cells.tolist() == [0, 1, 2, 0, 1, 3, 2]
        assert np.allclose(seq.attributes["rgb"][0, 0], [1.0, 0.0, 0.2])


def test_ply_keeps_vertex_order_against_trimesh(tmp_path, shared_frames):
    import trimesh

    seq = read_sequence(shared_frames(HORSE, 1))
    out = write_sequence(seq, tmp_path / "h.ply")[0]
    tm = trimesh.load(out, process=False, maintain_order=True)
    assert np.array_equal(np.asarray(tm.vertices, np.float32), seq.positions[0])
    assert np.array_equal(np.asarray(tm.faces), seq.topology.cells)


def test_tetra_formats(tmp_path, tet_sequence):
    for name in ("t.vtu", "t.msh", "t.vtk"):
        one = MeshSequence.from_arrays(tet_sequence.read(0, 1), tet_sequence.topology)
        write_sequence(one, tmp_path / name)
        same(one, read_mesh(tmp_path / name))
    # A frame set of .vtu files, and a tet PC2 gets a .vtu topology file.
    write_sequence(tet_sequence, tmp_path / "vtus", fmt="vtu")
    same(tet_sequence, read_sequence(sorted((tmp_path / "vtus").iterdir())))
    cache, side = write_sequence(tet_sequence, tmp_path / "t.pc2")
    assert side.suffix == ".vtu"
    same(tet_sequence, read_sequence([cache], topology=side))
    with pytest.raises(InputError, match="cannot store tetra"):
        write_sequence(tet_sequence, tmp_path / "objs", fmt="obj")


def test_tar_round_trip(tmp_path, polygon_sequence, tet_sequence):
    for seq, name in ((polygon_sequence, "p.tar.xz"), (tet_sequence, "t.tar.gz"),
                      (polygon_sequence, "p.tar")):
        out = write_sequence(seq, tmp_path / name)
        assert out == [tmp_path / name]
        same(seq, read_sequence(out))


def test_npz_keys_and_constant_attribute(tmp_path, polygon_sequence):
    polygon_sequence.frame_rate = 24.0
    out = write_sequence(polygon_sequence, tmp_path / "p.npz")[0]
    z = np.load(out)
    assert z["positions"].dtype == np.float32 and z["positions"].shape == (3, 20, 3)
    assert str(z["cell_kind"]) == "polygon" and z["cells"].dtype == np.int32
    assert z["sizes"].dtype == np.int32 and float(z["frame_rate"]) == 24.0
    assert z["attr_rgb"].shape == (1, 20, 3)  # constant over frames: stored once
    back = read_sequence(out)
    assert back.frame_rate == 24.0
    assert isinstance(back.source.positions, np.memmap)  # stored members are mapped
    assert back.attributes["rgb"].shape == (3, 20, 3)
    same(polygon_sequence, back)


def test_npz_compressed_and_warp_keys(tmp_path, tri_sequence):
    pos = tri_sequence.positions
    np.savez_compressed(tmp_path / "w.npz", positions=pos, faces=tri_sequence.topology.cells)
    same(tri_sequence, read_sequence(tmp_path / "w.npz"))
    np.savez(tmp_path / "t.npz", positions=pos[:, :5], tets=np.array([[0, 1, 2, 3]]))
    assert read_sequence(tmp_path / "t.npz").topology.kind is CellKind.TETRA
    np.savez(tmp_path / "one.npz", positions=pos[0], faces=tri_sequence.topology.cells)
    assert read_sequence(tmp_path / "one.npz").n_frames == 1


def test_mdd_with_and_without_rest_block(tmp_path, tri_sequence):
    tri_sequence.frame_rate = 25.0
    cache, side = write_sequence(tri_sequence, tmp_path / "a.mdd")
    plain = read_sequence([cache], topology=side)
    assert plain.frame_rate == 25.0
    same(tri_sequence, plain)
    raw = cache.read_bytes()
    t, v = tri_sequence.n_frames, tri_sequence.n_vertices
    times_end = 8 + 4 * t
    rest = np.full((v, 3), 7.0, ">f4").tobytes()
    (tmp_path / "b.mdd").write_bytes(raw[:times_end] + rest + raw[times_end:])
    same(tri_sequence, read_sequence([tmp_path / "b.mdd"], topology=side))
    # MDD times are the frame rate; an irregular spacing means "unknown".
    irregular = bytearray(raw)
    irregular[8 + 4 * 2:8 + 4 * 3] = np.array([5.0], ">f4").tobytes()
    (tmp_path / "c.mdd").write_bytes(bytes(irregular))
    assert read_sequence([tmp_path / "c.mdd"], topology=side).frame_rate is None


def test_pc2_header(tmp_path, tri_sequence):
    cache, _ = write_sequence(tri_sequence, tmp_path / "a.pc2")
    magic, version, n_points, start, rate, n_samples = struct.unpack(
        "<12siiffi", cache.read_bytes()[:32])
    assert (magic, version, n_points, start, rate, n_samples) == (
        b"POINTCACHE2\0", 1, tri_sequence.n_vertices, 0.0, 1.0, tri_sequence.n_frames)
    assert read_sequence([cache], topology=tmp_path / "a.obj").frame_rate is None


def test_pc2_large_cache_streams(tmp_path):
    """A 10,000-frame x 50,000-vertex PC2 (6 GB, sparse on disk) opens memory-mapped and a
    late chunk reads without loading the rest."""
    t, v = 10_000, 50_000
    path = tmp_path / "big.pc2"
    with open(path, "wb") as f:
        f.write(struct.pack("<12siiffi", b"POINTCACHE2\0", 1, v, 0.0, 1.0, t))
        f.truncate(32 + 12 * t * v)
    topo = Topology(v, CellKind.EDGE, np.stack([np.arange(v - 1), np.arange(1, v)], 1))
    seq = read_sequence([path], topology=topo)
    assert isinstance(seq.source.positions, np.memmap)
    block = seq.read(t - 3, t)
    assert block.shape == (3, v, 3) and not block.any()


# --------------------------------------------------------------------------- OBJ details
def test_obj_parser_forms(tmp_path):
    text = (
        "# comment\r\nmtllib x.mtl\r\no thing\r\n"
        "v 0 0 0 1 0 0\r\nv 1 0 0 0 1 0\r\nv\t0 1 0 0 0 1\r\nv 1 1 0 1 1 1\r\n"
        "vt 0 0\r\nvn 0 0 1\r\ns off\r\nusemtl m\r\n"
        "f 1/1/1 2/1/1 3/1/1\r\nf -3//1 -1//1 -2//1\r\n"
    )
    (tmp_path / "a.obj").write_bytes(text.encode())
    seq = read_mesh(tmp_path / "a.obj")
    assert seq.topology.kind is CellKind.TRIANGLE
    assert seq.topology.cells.tolist() == [[0, 1, 2], [1, 3, 2]]
    assert seq.attributes["rgb"][0].tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]
    assert np.array_equal(seq.positions[0], TRI_POS)


def test_obj_lines_give_edges_only_without_faces(tmp_path):
    write_obj(tmp_path / "l.obj", TRI_POS, [], extra="l 1 2 3\nl 4 1\n")
    seq = read_mesh(tmp_path / "l.obj")
    assert seq.topology.kind is CellKind.EDGE
    assert seq.topology.cells.tolist() == [[0, 1], [1, 2], [3, 0]]
    write_obj(tmp_path / "f.obj", TRI_POS, TRI_FACES, extra="l 1 4\n")
    assert read_mesh(tmp_path / "f.obj").topology.kind is CellKind.TRIANGLE


def test_obj_quads_are_quad_kind_and_vertices_not_merged(tmp_path):
    pos = np.concatenate([TRI_POS, TRI_POS])  # duplicated vertices must survive
    write_obj(tmp_path / "q.obj", pos, [[0, 1, 3, 2], [4, 5, 7, 6]])
    seq = read_mesh(tmp_path / "q.obj")
    assert seq.topology.kind is CellKind.QUAD and seq.n_vertices == 8
    assert np.array_equal(seq.positions[0], pos)


def test_obj_later_frame_with_other_texture_indices_is_accepted(tmp_path):
    a = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1 2/2 3/3\n"
    b = "v 0 0 1\nv 1 0 1\nv 0 1 1\nf 1/4 2/5 3/6\n"
    (tmp_path / "1.obj").write_text(a)
    (tmp_path / "2.obj").write_text(b)
    seq = read_sequence(tmp_path)
    assert seq.positions[1, :, 2].tolist() == [1, 1, 1]


float32s = st.floats(width=32, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_polygons_round_trip(tmp_path, data):
    n = data.draw(st.integers(4, 12))
    pos = np.array(data.draw(st.lists(st.tuples(float32s, float32s, float32s), min_size=n,
                                      max_size=n)), np.float32)
    faces = data.draw(st.lists(
        st.lists(st.integers(0, n - 1), min_size=3, max_size=7), min_size=1, max_size=8))
    sizes = np.array([len(f) for f in faces], np.int32)
    topo = Topology(n, CellKind.POLYGON, np.concatenate(faces), sizes)
    if (sizes == 3).all():
        topo = Topology(n, CellKind.TRIANGLE, np.array(faces))
    elif (sizes == 4).all():
        topo = Topology(n, CellKind.QUAD, np.array(faces))
    seq = MeshSequence.from_arrays(pos[None], topo)
    fmt = data.draw(st.sampled_from(["obj", "ply", "off", "npz"]))
    out = tmp_path / f"r{data.draw(st.integers(0, 10**9))}.{fmt}"
    write_sequence(seq, out)
    same(seq, read_mesh(out))


@settings(max_examples=200, deadline=None)
@given(st.lists(float32s, min_size=3, max_size=60).filter(lambda v: len(v) % 3 == 0))
def test_obj_float32_text_is_exact(values):
    pos = np.array(values, np.float32).reshape(-1, 3)
    n = len(pos)
    topo = Topology(n, CellKind.EDGE, np.array([[0, n - 1]]))
    data = obj_format.make_encoder(topo)(pos, {})
    back = obj_format.parse(data, "x.obj").positions
    assert np.array_equal(back.view(np.uint32), pos.view(np.uint32))


# --------------------------------------------------------------------------- ordering/laziness
def test_natural_sort(tmp_path):
    assert natural_sorted(["10.obj", "2.obj", "1.obj", "a10b2", "a10b10", "a2b1"]) == [
        "1.obj", "2.obj", "10.obj", "a2b1", "a10b2", "a10b10"]
    for i in (10, 2, 1, 11):
        write_obj(tmp_path / f"{i}.obj", TRI_POS + i, TRI_FACES)
    shell_order = sorted(str(p) for p in tmp_path.glob("*.obj"))  # 1, 10, 11, 2
    seq = read_sequence(shell_order)
    assert [Path(n).name for n in seq.frame_names] == ["1.obj", "2.obj", "10.obj", "11.obj"]
    assert seq.positions[:, 0, 0].tolist() == [1, 2, 10, 11]
    # A directory and a quoted glob give the same order.
    assert read_sequence(tmp_path).frame_names == seq.frame_names
    assert read_sequence([str(tmp_path / "*.obj")]).frame_names == seq.frame_names


def test_bad_later_frame_raises_only_when_read(tmp_path):
    for i in range(1, 5):
        write_obj(tmp_path / f"{i}.obj", TRI_POS, TRI_FACES)
    write_obj(tmp_path / "5.obj", TRI_POS[:3], [[0, 1, 2]])
    seq = read_sequence(tmp_path)
    assert isinstance(seq.source, FileListSource)
    assert seq.read(0, 4).shape == (4, 4, 3)
    with pytest.raises(InputError) as err:
        seq.read(3, 5)
    assert str(err.value) == f"{tmp_path / '5.obj'}: has 3 vertices, {tmp_path / '1.obj'} has 4"


@pytest.mark.parametrize("budget", [0, None])
def test_archive_read_in_any_order(tmp_path, polygon_sequence, monkeypatch, budget):
    from vcm.formats import tar_frames

    if budget is not None:
        monkeypatch.setattr(tar_frames, "CACHE_BUDGET", budget)  # every chunk re-scans
    long = MeshSequence.from_arrays(np.concatenate([polygon_sequence.positions] * 5),
                                    polygon_sequence.topology)
    out = write_sequence(long, tmp_path / "a.tar.xz")[0]
    seq = read_sequence(out)
    assert isinstance(seq.source, tar_frames.ArchiveSource)
    want = long.positions
    for start, stop in ((10, 15), (0, 3), (14, 15), (2, 12)):
        assert np.array_equal(seq.read(start, stop), want[start:stop])
    assert np.array_equal(np.concatenate([b for _, b in seq.chunks(4)]), want)


def test_archive_is_decompressed_once(tmp_path, polygon_sequence, monkeypatch):
    """The opening scan passes every member anyway: within the budget it keeps their bytes,
    so reading every frame opens (and decompresses) the archive no second time."""
    from vcm.formats import tar_frames

    long = MeshSequence.from_arrays(np.concatenate([polygon_sequence.positions] * 3),
                                    polygon_sequence.topology)
    out = write_sequence(long, tmp_path / "a.tar.xz")[0]
    seq = read_sequence(out)
    opened = []
    real_open = tarfile.open
    monkeypatch.setattr(tar_frames.tarfile, "open", lambda *a, **k: opened.append(a) or real_open(*a, **k))
    assert np.array_equal(seq.positions, long.positions)
    assert opened == []


def test_archive_bad_member_raises_only_when_read(tmp_path):
    good = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    bad = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 3 2\n"
    path = tmp_path / "a.tar.gz"
    with tarfile.open(path, "w:gz") as tar:
        # Lexicographic member order (1, 10, 11, 2, ...) as `tar` of a shell glob stores it.
        for name in sorted(f"frames/{i}.obj" for i in range(1, 13)):
            data = bad if name == "frames/11.obj" else good
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    seq = read_sequence(path)
    assert seq.n_frames == 12 and seq.frame_names[1].endswith("[frames/2.obj]")
    assert seq.read(0, 10).shape == (10, 3, 3)
    with pytest.raises(InputError, match=r"frames/11\.obj\]: faces differ from frames/1\.obj "
                                         r"\(first at face 0\)"):
        seq.read(10, 12)


# --------------------------------------------------------------------------- validation
def raises(match: str, fn, *args, path=None, **kw) -> InputError:
    with pytest.raises(InputError, match=match) as err:
        fn(*args, **kw)
    if path is not None:
        assert str(err.value).startswith(os.fspath(path)), str(err.value)
    assert "\n" not in str(err.value)
    return err.value


def test_missing_empty_and_unknown(tmp_path):
    raises("no such file", read_sequence, [tmp_path / "nope.obj"], path=tmp_path / "nope.obj")
    (tmp_path / "e.obj").write_bytes(b"")
    raises("empty file", read_sequence, [tmp_path / "e.obj"], path=tmp_path / "e.obj")
    (tmp_path / "x.stl").write_text("solid")
    err = raises("unknown file extension .stl", read_sequence, [tmp_path / "x.stl"],
                 path=tmp_path / "x.stl")
    assert all(ext in str(err) for ext in (".obj", ".npz", ".pc2", ".tar.xz"))
    raises("pattern matches no files", read_sequence, [str(tmp_path / "*.ply")])
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01garbage")
    raises("not a PLY file", read_sequence, [tmp_path / "junk.ply"], path=tmp_path / "junk.ply")
    (tmp_path / "bad.obj").write_text("v 0 0 zero\nf 1 1 1\n")
    raises("malformed vertex value 'zero'", read_sequence, [tmp_path / "bad.obj"],
           path=tmp_path / "bad.obj")
    (tmp_path / "junk.npz").write_text("not a zip")
    raises("not an NPZ", read_sequence, [tmp_path / "junk.npz"], path=tmp_path / "junk.npz")
    (tmp_path / "junk.tar.xz").write_text("not xz")
    raises("cannot read archive", read_sequence, [tmp_path / "junk.tar.xz"],
           path=tmp_path / "junk.tar.xz")


def test_frames_disagree(tmp_path):
    write_obj(tmp_path / "1.obj", TRI_POS, TRI_FACES)
    write_obj(tmp_path / "2.obj", TRI_POS, [[0, 1, 2], [1, 2, 3]])
    write_obj(tmp_path / "3.obj", TRI_POS, [[0, 1, 2]])
    seq = read_sequence([tmp_path / "1.obj", tmp_path / "2.obj"])
    raises(f"faces differ from {tmp_path / '1.obj'} \\(first at face 1\\)", seq.read,
           path=tmp_path / "2.obj")
    seq = read_sequence([tmp_path / "1.obj", tmp_path / "3.obj"])
    raises("has 1 faces", seq.read, path=tmp_path / "3.obj")


def test_nan_names_the_file(tmp_path, tri_sequence):
    write_obj(tmp_path / "1.obj", TRI_POS, TRI_FACES)
    (tmp_path / "2.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    seq = read_sequence(tmp_path)
    raises("non-finite position .* at vertex 1", seq.read, path=tmp_path / "2.obj")
    bad = tri_sequence.positions.copy()
    bad[4, 2, 1] = np.inf
    np.savez(tmp_path / "c.npz", positions=bad, faces=tri_sequence.topology.cells)
    raises("non-finite", read_sequence(tmp_path / "c.npz").read,
           path=f"{tmp_path / 'c.npz'} (frame 4)")


def test_cache_sizes_and_topology(tmp_path, tri_sequence):
    cache, side = write_sequence(tri_sequence, tmp_path / "a.pc2")
    raises("pass --topology FILE", read_sequence, [cache], path=cache)
    (tmp_path / "short.pc2").write_bytes(cache.read_bytes()[:-4])
    expected = len(cache.read_bytes())
    raises(f"size {expected - 4} bytes does not match header \\(expected {expected}",
           read_sequence, [tmp_path / "short.pc2"], topology=side, path=tmp_path / "short.pc2")
    mdd, side2 = write_sequence(tri_sequence, tmp_path / "m.mdd")
    (tmp_path / "long.mdd").write_bytes(mdd.read_bytes() + b"\0" * 8)
    raises("does not match header", read_sequence, [tmp_path / "long.mdd"], topology=side2,
           path=tmp_path / "long.mdd")
    raises("pass --topology FILE", read_sequence, [mdd], path=mdd)
    write_obj(tmp_path / "other.obj", TRI_POS, TRI_FACES)
    raises("has 20 points but the topology file has 4 vertices", read_sequence, [cache],
           topology=tmp_path / "other.obj", path=cache)
    raises("stores no cells", load_topology, cache, path=cache)


def test_cell_index_out_of_range(tmp_path, tri_sequence):
    write_obj(tmp_path / "a.obj", TRI_POS, [[0, 1, 4]])
    raises("face 0 refers to vertex 5 but there are 4 vertices", read_mesh, tmp_path / "a.obj",
           path=tmp_path / "a.obj")
    (tmp_path / "z.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    raises("refers to vertex 0", read_mesh, tmp_path / "z.obj", path=tmp_path / "z.obj")
    np.savez(tmp_path / "a.npz", positions=tri_sequence.positions, faces=[[0, 1, 99]])
    raises("cell index out of range", read_mesh, tmp_path / "a.npz", path=tmp_path / "a.npz")
    (tmp_path / "a.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n")
    raises("cell index out of range", read_mesh, tmp_path / "a.off", path=tmp_path / "a.off")
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    raises("cell index out of range", read_mesh, tmp_path / "a.ply", path=tmp_path / "a.ply")


def test_mixed_inputs_rejected(tmp_path, tri_sequence):
    write_obj(tmp_path / "1.obj", TRI_POS, TRI_FACES)
    cache = write_sequence(tri_sequence, tmp_path / "s.npz")[0]
    raises("holds a whole sequence", read_sequence, [tmp_path / "1.obj", cache], path=cache)
    write_sequence(MeshSequence.from_arrays(TRI_POS, Topology(4, "triangle", TRI_FACES)),
                   tmp_path / "2.ply")
    raises("frames mix formats", read_sequence, [tmp_path / "1.obj", tmp_path / "2.ply"])


def test_write_errors_leave_nothing(tmp_path, tri_sequence):
    raises("6 frames cannot go in one .obj file", write_sequence, tri_sequence,
           tmp_path / "x.obj", path=tmp_path / "x.obj")
    raises("unknown file extension .stl", write_sequence, tri_sequence, tmp_path / "x.stl")
    bad = tri_sequence.positions.copy()
    bad[5, 0, 0] = np.nan
    seq = MeshSequence.from_arrays(bad, tri_sequence.topology)
    for out in ("d", "c.npz", "c.pc2", "c.tar.xz"):
        with pytest.raises(InputError, match="non-finite"):
            write_sequence(seq, tmp_path / "w" / out)
    assert sorted(os.listdir(tmp_path / "w")) == []  # no partial output, no temp files


def test_rewriting_a_directory_never_deletes_other_files(tmp_path, tri_sequence):
    # Issue 9.7: a write into a folder replaces the files it writes and deletes nothing else
    # (the CLI refuses a non-empty folder unless --force).
    write_sequence(tri_sequence, tmp_path / "d/")
    (tmp_path / "d" / "notes.txt").write_text("mine")
    short = MeshSequence.from_arrays(tri_sequence.read(0, 2) + 1, tri_sequence.topology)
    write_sequence(short, tmp_path / "d/")
    assert len([n for n in os.listdir(tmp_path / "d") if n.endswith(".obj")]) == 6
    assert (tmp_path / "d" / "notes.txt").read_text() == "mine"
    again = read_sequence([tmp_path / "d" / "frame_00001.obj"])
    np.testing.assert_allclose(again.read(0, 1), short.read(0, 1), atol=1e-5)


# --------------------------------------------------------------------------- topology hash
def test_topology_hash_across_sets(shared_data):
    hashes = {}
    for folder in (HORSE, "horse-poses", "cat-poses", "lion-poses"):
        seq = read_sequence(shared_data / folder / "frames.tar.xz")
        hashes[folder] = seq.topology.hash()
    assert hashes[HORSE] == hashes["horse-poses"]
    assert len({hashes[HORSE], hashes["cat-poses"], hashes["lion-poses"]}) == 3


def test_topology_hash_ignores_positions(tmp_path, tri_sequence):
    a = write_obj(tmp_path / "a.obj", TRI_POS, TRI_FACES)
    b = write_obj(tmp_path / "b.obj", TRI_POS * 3 + 1, TRI_FACES)
    c = write_obj(tmp_path / "c.obj", TRI_POS, [[0, 2, 1], [1, 3, 2]])
    ha, hb, hc = (load_topology(p).hash() for p in (a, b, c))
    assert ha == hb != hc


# --------------------------------------------------------------------------- shared data
def test_shared_warp_and_tet_files(shared_data):
    cloth = read_sequence(shared_data / "warp-cloth-bunny" / "cloth_euler_300.npz")
    assert (cloth.n_frames, cloth.n_vertices, cloth.topology.n_cells) == (301, 2145, 4096)
    soft = read_sequence(shared_data / "warp-softbody-twist" / "softgrid_150.npz")
    assert soft.topology.kind is CellKind.TETRA and soft.topology.n_cells == 16875
    vtu = read_mesh(shared_data / "warp-softbody-twist" / "frame0.vtu")
    assert vtu.topology.same_as(soft.topology)
    assert np.allclose(vtu.positions[0], soft.read(0, 1)[0], atol=1e-6)
    # Every Gmsh mesh against the counts its SOURCE.txt lists ("bunny.msh  4670 / 19379").
    tets = shared_data / "ipc-tetmeshes"
    rows = re.findall(r"^(\S+\.msh)\s+(\d+) / (\d+)", (tets / "SOURCE.txt").read_text(), re.M)
    assert len(rows) == 16
    for name, n_vertices, n_tets in rows:
        mesh = read_mesh(tets / name)
        assert mesh.topology.kind is CellKind.TETRA, name
        assert (mesh.n_vertices, mesh.topology.n_cells) == (int(n_vertices), int(n_tets)), name


@pytest.mark.slow  # opens every shared frame archive: ~10 s
def test_shared_sets_match_check_json(shared_data):
    """Every shared frame set opens, its first frames read, and vertex/face counts agree with
    the folder's check.json."""
    checked = 0
    for check in sorted(shared_data.glob("*/check.json")):
        info = json.loads(check.read_text())
        seq = read_sequence(check.parent / "frames.tar.xz")
        assert (seq.n_frames, seq.n_vertices, seq.topology.n_cells) == (
            info["frames"], info["verts"], info["faces"]), check.parent.name
        assert seq.read(0, 2).shape == (2, info["verts"], 3)
        assert seq.frame_names[0].endswith(info["first"] + "]")
        checked += 1
    assert checked >= 10
    cat = read_sequence(shared_data / CAT / "frames")
    assert (cat.n_frames, cat.n_vertices, cat.topology.n_cells) == (36, 398, 482)


def test_known_extensions():
    assert {".obj", ".ply", ".off", ".npz", ".pc2", ".mdd", ".msh", ".vtu", ".vtk", ".tar",
            ".tar.xz", ".tar.gz"} <= set(known_extensions())


def test_obj_interleaved_layout_and_edge_frames(tmp_path):
    # v and vn lines alternate (no contiguous v block): the line-by-line path, every frame.
    for i in (1, 2):
        rows = []
        for x, y, z in (TRI_POS + i).tolist():
            rows += [f"v {x} {y} {z}", "vn 0 0 1"]
        rows += ["f 1//1 2//2 3//3", "f 2//2 4//4 3//3"]
        (tmp_path / f"{i}.obj").write_text("\n".join(rows) + "\n")
    seq = read_sequence(tmp_path)
    assert np.array_equal(seq.positions, np.stack([TRI_POS + 1, TRI_POS + 2]))
    assert seq.topology.cells.tolist() == [[0, 1, 2], [1, 3, 2]]
    # Meshes of lines: a later frame's l lines are checked too.
    edges = tmp_path / "e"
    edges.mkdir()
    write_obj(edges / "1.obj", TRI_POS, [], extra="l 1 2 3\n")
    write_obj(edges / "2.obj", TRI_POS, [], extra="l 1 2 4\n")
    seq = read_sequence(edges)
    assert seq.topology.kind is CellKind.EDGE
    raises("cells differ from .*1.obj \\(first at cell 1\\)", seq.read, path=edges / "2.obj")


def test_outputs_get_normal_permissions_and_progress(tmp_path, tri_sequence, capsys):
    umask = os.umask(0o022)
    try:
        out = write_sequence(tri_sequence, tmp_path / "p.npz", progress=True)[0]
    finally:
        os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600
    assert "6/6" in capsys.readouterr().err  # the tqdm bar reached the end


def test_topology_argument_checks_frame_sets(tmp_path):
    write_obj(tmp_path / "1.obj", TRI_POS, TRI_FACES)
    (tmp_path / "t").mkdir()
    other = write_obj(tmp_path / "t" / "o.obj", TRI_POS, [[0, 2, 1], [1, 3, 2]])
    raises("cells differ from the --topology file's", read_sequence, [tmp_path / "1.obj"],
           topology=other, path=tmp_path / "1.obj")
    same_cells = write_obj(tmp_path / "t" / "s.obj", TRI_POS * 2, TRI_FACES)
    assert read_sequence([tmp_path / "1.obj"], topology=same_cells).n_frames == 1


# --------------------------------------------------------------------------- %.9g text
def _g9(table: np.ndarray, prefix: str = "") -> bytes:
    n, k = table.shape
    return (((prefix + " ".join(["%.9g"] * k) + "\n") * n) % tuple(table.ravel().tolist())).encode()


def test_rows_text_is_percent_9g_byte_for_byte():
    """The vectorised writer's text is exactly Python's "%.9g": random float32 bit patterns
    (every exponent, subnormals included), and the edges of each case (powers of ten, the
    fixed/scientific switch at 1e-4 and 1e9, values that round up to the next power, zeros)."""
    from vcm.formats.numtext import frames_text, rows_text

    rng = np.random.default_rng(7)
    x = rng.integers(0, 2**32, 300_000, dtype=np.uint64).astype(np.uint32).view(np.float32)
    x = x[np.isfinite(x)][:99_999].reshape(-1, 3)
    assert rows_text(x, b"v ") == _g9(x, "v ")
    edges = [m * 10.0**e for e in range(-45, 39)
             for m in (1.0, 9.99999999, 9.9999995, 9.999999, 1.0000001, 5.0, 9.5, 1.23456789, 4.99999995)]
    edges += [0.0, -0.0, 1e-4, 9.99999e-5, 999999936.0, 1e8, 123456789.0, 0.1, 0.5, 1.5, 2.5, 3.4e38,
              1.17549435e-38, 1.4e-45]
    with np.errstate(over="ignore"):
        v = np.array(edges, np.float64).astype(np.float32)
    v = v[np.isfinite(v)]
    v = np.concatenate([v, -v, np.nextafter(v, np.float32(np.inf)), np.nextafter(v, np.float32(-np.inf))])
    v = v[np.isfinite(v)]
    v = v[: len(v) // 3 * 3].reshape(-1, 3)
    assert rows_text(v) == _g9(v)
    six = rng.standard_normal((500, 6)).astype(np.float32)  # positions + colours
    assert rows_text(six, b"v ") == _g9(six, "v ")
    odd = np.array([[np.inf, -np.inf, np.nan], [1, 2, 3]], np.float32)  # Python's own spelling
    assert rows_text(odd, b"v ") == _g9(odd, "v ")
    assert rows_text(np.zeros((0, 3), np.float32)) == b""
    block = rng.standard_normal((7, 50, 3)).astype(np.float32) * 1000
    assert frames_text(block, b"v ") == [_g9(f, "v ") for f in block]


def test_rows_text_in_slices(monkeypatch):
    """A frame larger than ROWS_PER_CALL is formatted in slices; frames are grouped up to it."""
    from vcm.formats import numtext

    rng = np.random.default_rng(8)
    block = (rng.standard_normal((5, 23, 3)) * 10.0 ** rng.integers(-6, 10, (5, 23, 3))).astype(np.float32)
    for rows in (1, 7, 23, 50, 1000):
        monkeypatch.setattr(numtext, "ROWS_PER_CALL", rows)
        assert numtext.rows_text(block[0], b"v ") == _g9(block[0], "v ")
        assert numtext.frames_text(block, b"v ") == [_g9(f, "v ") for f in block]


def test_obj_and_off_frames_as_written_by_percent_9g(tmp_path, polygon_sequence):
    """Frame files from the batched writer hold the bytes the per-frame writer gives."""
    from vcm.formats import obj, off

    seq = polygon_sequence
    for fmt in (obj, off):
        encode = fmt.make_encoder(seq.topology)
        assert encode.frames(seq.positions) == [encode(f) for f in seq.positions]
    text = obj.make_encoder(seq.topology)(seq.positions[0])
    vlines = b"".join(ln + b"\n" for ln in text.split(b"\n") if ln.startswith(b"v "))
    assert vlines == _g9(seq.positions[0], "v ")


@pytest.mark.parametrize("keep", [True, False])
def test_bbox_then_chunks_parse_each_frame_once(tmp_path, polygon_sequence, monkeypatch, keep):
    """Compressing a frame set at the default bound reads it twice (bounding box, then coding):
    within KEEP_PARSED_BYTES the box's pass keeps what it parsed; beyond it, frames stream."""
    from vcm.formats import sequence

    if not keep:
        monkeypatch.setattr(sequence, "KEEP_PARSED_BYTES", 0)
    folder = tmp_path / "frames"
    write_sequence(polygon_sequence, folder)
    seq = read_sequence(folder)
    assert seq.source.parses
    parsed = []
    real = seq.source._load
    monkeypatch.setattr(seq.source, "_load", lambda p: parsed.append(p) or real(p))
    lo, hi = seq.bbox()
    frames = np.concatenate([b for _, b in seq.chunks(2)])
    np.testing.assert_array_equal(frames, polygon_sequence.positions)
    np.testing.assert_array_equal(lo, polygon_sequence.positions.reshape(-1, 3).min(0))
    np.testing.assert_array_equal(hi, polygon_sequence.positions.reshape(-1, 3).max(0))
    later = seq.n_frames - 1  # the first frame was parsed when the set was opened
    assert len(parsed) == (later if keep else 2 * later)
    assert seq.frame_names[-1].endswith(".obj")
