"""Hostile input files: each test crafts its own small file and expects one clean
:class:`~vcm.errors.InputError` naming it (docs/security.md), plus a short seeded fuzz pass
over the readers (benchmarks/fuzz_readers.py runs the long one)."""

from __future__ import annotations

import importlib.util
import io
import struct
import sys
import tarfile
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from vcm.errors import InputError
from vcm.formats import npz as npz_format
from vcm.formats import read_sequence, tar_frames

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def refused(path: Path | str, *words: str, **kw) -> InputError:
    """Read ``path`` (positions too) and return the InputError, checking that it names
    ``path`` and contains ``words``."""
    with pytest.raises(InputError) as info:
        read_sequence(path, **kw).positions  # noqa: B018 - reading is the point
    err = info.value
    assert str(path) in str(err), str(err)
    for w in words:
        assert w in str(err), str(err)
    assert "\n" not in str(err)
    return err


def npy(arr: np.ndarray, shape: tuple[int, ...] | None = None) -> bytes:
    """``.npy`` bytes of ``arr``, its header optionally claiming another ``shape``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": arr.dtype.str, "fortran_order": False,
              "shape": arr.shape if shape is None else shape})
    return buf.getvalue() + arr.tobytes()


def write_zip(path: Path, members: dict[str, bytes], method: int = zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", method) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


POS = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
FACES = np.array([[0, 1, 2]], np.int32)


# ----------------------------------------------------------------------------- NPZ
def test_npz_flipped_byte_in_memory_mapped_positions_is_refused(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, positions=POS, faces=FACES)
    data = bytearray(path.read_bytes())
    at = bytes(data).find(POS[1].tobytes())  # inside the positions member's array bytes
    data[at + 5] ^= 0x40
    path.write_bytes(bytes(data))
    refused(path, "CRC")


def test_npz_header_claiming_an_extra_frame_is_refused(tmp_path):
    # positions first, so a memmap of one frame more would read the faces member's bytes.
    path = write_zip(tmp_path / "a.npz", {"positions.npy": npy(POS, (3, 3, 3)),
                                         "faces.npy": npy(FACES)})
    refused(path, "positions.npy", "declares")


def test_npz_compressed_member_declaring_a_huge_shape_is_refused(tmp_path):
    path = write_zip(tmp_path / "a.npz", {"positions.npy": npy(POS, (2**40, 3, 3)),
                                         "faces.npy": npy(FACES)}, zipfile.ZIP_DEFLATED)
    tracemalloc.start()
    try:
        refused(path, "positions.npy", "declares")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20


def test_npz_small_member_declaring_more_than_it_holds_is_refused(tmp_path):
    path = write_zip(tmp_path / "a.npz", {"positions.npy": npy(POS),
                                         "faces.npy": npy(FACES, (2**30, 3))},
                     zipfile.ZIP_DEFLATED)
    refused(path, "faces.npy", "declares")


def test_npz_compressed_member_over_the_inflate_cap_is_refused(tmp_path, monkeypatch):
    path = tmp_path / "a.npz"
    np.savez_compressed(path, positions=POS, faces=FACES)
    assert read_sequence(path).n_frames == 2
    monkeypatch.setattr(npz_format, "MAX_INFLATED_BYTES", 100)
    refused(path, "positions.npy", "inflates")


def test_npz_object_arrays_are_refused_without_unpickling(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, positions=POS, faces=np.array([object()] * 3, dtype=object))
    refused(path, "faces.npy", "pickle")


def test_npz_float_or_wrapping_cell_indices_are_refused(tmp_path):
    # 2^32 would wrap to vertex 0 in the int32 cells.
    np.savez(tmp_path / "w.npz", positions=POS, faces=np.array([[0, 1, 2**32]], np.int64))
    refused(tmp_path / "w.npz", "out of range")
    np.savez(tmp_path / "f.npz", positions=POS, faces=np.array([[0, 1, 1.5]]))
    refused(tmp_path / "f.npz", "integers")


def test_npz_member_stored_past_the_end_of_the_file_is_refused(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, faces=FACES, positions=POS)  # positions last: cut into its bytes
    data = path.read_bytes()
    at = data.find(POS[1].tobytes())
    # Keep the central directory (zipfile needs it) but drop the member's tail.
    cd = data.rfind(b"PK\x01\x02", 0, data.rfind(b"PK\x01\x02"))
    path.write_bytes(data[:at] + data[cd:])
    with pytest.raises(InputError) as info:
        read_sequence(path).positions  # noqa: B018
    assert str(path) in str(info.value)


# ------------------------------------------------------------------ later frames
SHIFTED_OBJ = "v 0.1 0 0\nv 1 0.1 0 9\nv 0 1\nf 1 2 3\n"


def test_obj_later_frame_is_parsed_as_strictly_as_the_first(tmp_path):
    (tmp_path / "1.obj").write_text(TRI)
    (tmp_path / "2.obj").write_text(SHIFTED_OBJ)
    refused(tmp_path / "2.obj", "vertex 3")  # on its own
    with pytest.raises(InputError, match="vertex 3") as info:
        read_sequence([tmp_path / "1.obj", tmp_path / "2.obj"]).positions  # noqa: B018
    assert info.value.path == str(tmp_path / "2.obj")


def test_obj_later_frame_with_negative_indices_is_checked_like_the_first(tmp_path):
    # Same face bytes, but the v lines come after them: -3 then points before vertex 1.
    (tmp_path / "1.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")
    (tmp_path / "2.obj").write_text("f -3 -2 -1\nv 0 0 0\nv 1 0 0\nv 0 1 0\n")
    refused(tmp_path / "2.obj", "refers to vertex")
    with pytest.raises(InputError, match="refers to vertex"):
        read_sequence([tmp_path / "1.obj", tmp_path / "2.obj"]).positions  # noqa: B018


def test_obj_letters_inside_numbers_are_refused(tmp_path):
    (tmp_path / "v.obj").write_text("v 0 0 0\nv 1 0v 0\nv 0 1 0\nf 1 2 3\n")
    refused(tmp_path / "v.obj", "malformed")
    (tmp_path / "f.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2f 3\n")
    refused(tmp_path / "f.obj", "malformed")
    (tmp_path / "l.obj").write_text("v 0 0 0\nv 1 0 0\nl 1 x\n")
    refused(tmp_path / "l.obj", "malformed line")


def test_off_rows_are_counted_one_by_one_in_every_frame(tmp_path):
    (tmp_path / "1.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    (tmp_path / "2.off").write_text("OFF\n3 1 0\n0.1 0 0\n1 0.1 0 9\n0 1\n3 0 1 2\n")
    refused(tmp_path / "2.off", "vertex 2")
    with pytest.raises(InputError, match="vertex 2"):
        read_sequence([tmp_path / "1.off", tmp_path / "2.off"]).positions  # noqa: B018


def test_off_bad_counts_and_indices_are_refused(tmp_path):
    (tmp_path / "n.off").write_text("OFF\n-1 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    refused(tmp_path / "n.off", "negative")
    (tmp_path / "w.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 4294967296\n")
    refused(tmp_path / "w.off", "out of range")
    (tmp_path / "f.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 1.5\n")
    refused(tmp_path / "f.off", "out of range")


def ply_ascii(vertex_rows: str, face_rows: str = "3 0 1 2\n", n_faces: int = 1) -> str:
    return ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {n_faces}\nproperty list uchar int "
            f"vertex_indices\nend_header\n{vertex_rows}{face_rows}")


def test_ply_ascii_rows_are_counted_one_by_one_in_every_frame(tmp_path):
    (tmp_path / "1.ply").write_text(ply_ascii("0 0 0\n1 0 0\n0 1 0\n"))
    (tmp_path / "2.ply").write_text(ply_ascii("0.1 0 0\n1 0.1 0 9\n0 1\n"))
    refused(tmp_path / "2.ply", "wrong length")
    with pytest.raises(InputError, match="wrong length"):
        read_sequence([tmp_path / "1.ply", tmp_path / "2.ply"]).positions  # noqa: B018


def test_ply_wrapping_or_fractional_indices_are_refused(tmp_path):
    (tmp_path / "w.ply").write_text(ply_ascii("0 0 0\n1 0 0\n0 1 0\n", "3 0 1 4294967296\n"))
    refused(tmp_path / "w.ply", "out of range")
    (tmp_path / "f.ply").write_text(ply_ascii("0 0 0\n1 0 0\n0 1 0\n", "3 0 1 1.5\n"))
    refused(tmp_path / "f.ply", "out of range")


def binary_ply(n_vertices: int, n_faces: int, count_type: str, body: bytes) -> bytes:
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n_vertices}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {n_faces}\nproperty list {count_type} int vertex_indices\n"
            "end_header\n")
    return head.encode() + body


VERTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()


def test_ply_negative_list_length_is_refused(tmp_path):
    face = struct.pack("<b3i", -1, 0, 1, 2)
    (tmp_path / "a.ply").write_bytes(binary_ply(3, 1, "char", VERTS + face))
    refused(tmp_path / "a.ply")


def test_ply_header_counts_larger_than_the_file_are_refused_without_a_loop(tmp_path):
    face = struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<B4i", 4, 0, 1, 2, 0)
    (tmp_path / "a.ply").write_bytes(binary_ply(3, 2**31 - 1, "uchar", VERTS + face))
    t = time.perf_counter()
    refused(tmp_path / "a.ply", "truncated")
    assert time.perf_counter() - t < 5
    (tmp_path / "n.ply").write_bytes(binary_ply(-1, 1, "uchar", VERTS + face))
    refused(tmp_path / "n.ply", "malformed PLY header")


def test_ply_header_ending_the_file_and_off_without_faces_are_refused(tmp_path):
    # Both were ValueErrors from the fuzz (no newline after end_header; F = 0).
    (tmp_path / "a.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header")
    refused(tmp_path / "a.ply", "vertex element")
    (tmp_path / "a.off").write_text("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n")
    refused(tmp_path / "a.off", "no faces")


def test_ply_repeated_property_is_refused(tmp_path):
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
            "property float y\nproperty float y\nend_header\n")
    (tmp_path / "a.ply").write_bytes(head.encode() + VERTS)
    refused(tmp_path / "a.ply", "twice")


# ------------------------------------------------------------------- PC2 / MDD
def test_cache_headers_claiming_2_to_the_31_points_are_refused_before_allocating(tmp_path):
    (tmp_path / "t.obj").write_text(TRI)
    pc2 = tmp_path / "a.pc2"
    pc2.write_bytes(struct.pack("<12siiffi", b"POINTCACHE2\0", 1, 2**31 - 1, 0, 1, 2**31 - 1)
                    + bytes(64))
    mdd = tmp_path / "a.mdd"
    mdd.write_bytes(struct.pack(">ii", 2**31 - 1, 2**31 - 1) + bytes(64))
    tracemalloc.start()
    try:
        refused(pc2, "does not match header", topology=tmp_path / "t.obj")
        refused(mdd, "does not match header", topology=tmp_path / "t.obj")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20


# ------------------------------------------------------------------------- meshio
def test_broken_vtu_is_one_input_error_not_an_exit(tmp_path, capfd):
    path = tmp_path / "a.vtu"
    path.write_text("<VTKFile type='UnstructuredGrid'><garbage")
    refused(path, "cannot read vtu file")
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # meshio's own prints do not reach the terminal


# ----------------------------------------------------------------------------- tar
def tar_with(path: Path, *members: tarfile.TarInfo, mode: str = "w") -> Path:
    data = TRI.encode()
    with tarfile.open(path, mode) as tar:
        ok = tarfile.TarInfo("frames/1.obj")
        ok.size = len(data)
        tar.addfile(ok, io.BytesIO(data))
        for m in members:
            if m.isfile():
                m.size = len(data)
                tar.addfile(m, io.BytesIO(data))
            else:
                tar.addfile(m)
    return path


def member(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    m = tarfile.TarInfo(name)
    m.type = kind
    m.linkname = link
    return m


@pytest.mark.parametrize("bad, words", [
    (member("../x.obj"), "'..'"),
    (member("/abs/x.obj"), "absolute"),
    (member("frames/2.obj", tarfile.SYMTYPE, "/etc/passwd"), "symbolic link"),
    (member("frames/2.obj", tarfile.LNKTYPE, "frames/1.obj"), "hard link"),
    (member("frames/2.obj", tarfile.CHRTYPE), "device"),
    (member("frames/fifo", tarfile.FIFOTYPE), "device"),
])
def test_unsafe_tar_members_are_refused_by_name(tmp_path, bad, words):
    path = tar_with(tmp_path / "a.tar", bad)
    err = refused(path, words)
    assert bad.name in str(err)


def test_tar_member_claiming_more_than_the_cap_is_refused_at_its_header(tmp_path):
    # A header claiming 2 GiB in front of a few bytes (no bomb needs to be built to test it).
    big = tarfile.TarInfo("frames/2.obj")
    big.size = 2 * 2**30
    path = tmp_path / "a.tar"
    tar_with(path)
    data = path.read_bytes().rstrip(b"\0")
    data = data + bytes(-len(data) % 512)
    path.write_bytes(data + big.tobuf() + bytes(1024))
    refused(path, "frames/2.obj", "claims")


def test_tar_xz_bomb_is_refused_before_inflating(tmp_path, monkeypatch):
    blob = b" " * (4 * 2**20)  # 4 MiB of spaces: a few hundred bytes of xz
    path = tmp_path / "a.tar.xz"
    with tarfile.open(path, "w:xz") as tar:
        m = tarfile.TarInfo("frames/1.obj")
        m.size = len(TRI) + len(blob)
        tar.addfile(m, io.BytesIO(TRI.encode() + blob))
    assert path.stat().st_size < 64 * 1024
    assert read_sequence(path).n_vertices == 3  # under the default cap: read
    monkeypatch.setattr(tar_frames, "MAX_MEMBER_BYTES", 2**20)
    refused(path, "frames/1.obj", "claims")


# ---------------------------------------------------------------------------- fuzz
def _fuzz_module():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_readers.py"
    spec = importlib.util.spec_from_file_location("fuzz_readers", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while it executes
    spec.loader.exec_module(mod)
    return mod


def test_fuzzed_files_are_read_or_refused_cleanly(tmp_path):
    fuzz = _fuzz_module()
    tallies = fuzz.fuzz(inputs=40, seed=1234, time_limit=10.0, memory_cap=64 * 2**20,
                        workdir=tmp_path)
    failures = [f for t in tallies.values() for f in t.failures]
    assert not failures, "\n".join(failures)
    for kind, t in tallies.items():
        assert t.tried == 40
        assert t.refused > 0, kind  # the mutations do reach the checks
    # Some mutants (a flipped coordinate bit, a cut after the last face) are still valid.
    assert sum(t.ok for t in tallies.values()) > 0


# ---------------------------------------------------------------------------- USD crate files
def _crate(tmp_path: Path) -> bytes:
    pytest.importorskip("pxr")
    from vcm.formats import MeshSequence, Topology, write_sequence
    from vcm.formats.topology import CellKind

    g = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1).reshape(-1, 2)
    pos = np.stack([np.concatenate([g, np.full((16, 1), 0.1 * t)], 1) for t in range(3)]).astype(np.float32)
    quads = [[i * 4 + j, i * 4 + j + 1, (i + 1) * 4 + j + 1, (i + 1) * 4 + j]
             for i in range(3) for j in range(3)]
    seq = MeshSequence.from_arrays(pos, Topology(16, CellKind.QUAD, np.array(quads)))
    return write_sequence(seq, tmp_path / "seed.usdc")[0].read_bytes()


def test_usd_crate_tables_outside_the_file_are_refused_before_pxr_reads(tmp_path: Path) -> None:
    # Found by fuzz_readers' usdc kind: three bytes inserted before the table of contents made
    # pxr read it shifted, size a buffer by a section claiming 4 GB and allocate 3.7 GB (8 s)
    # before its own out-of-bounds error. The table is now checked against the file first.
    import resource

    data = _crate(tmp_path)
    assert read_sequence(tmp_path / "seed.usdc").positions.shape == (3, 16, 3)
    (toc,) = struct.unpack_from("<q", data, 16)
    (n,) = struct.unpack_from("<Q", data, toc)
    first = toc + 8  # the first section's name, start, size

    def patched(at: int, fmt: str, value: int) -> bytes:
        b = bytearray(data)
        struct.pack_into(fmt, b, at, value)
        return bytes(b)

    cases = {
        "shifted": data[:toc - 200] + b"\0\0\0" + data[toc - 200:],  # what the fuzz found
        "toc past the end": patched(16, "<q", len(data)),
        "toc negative": patched(16, "<q", -8),
        "sections": patched(toc, "<Q", 1 << 40),
        "section past the end": patched(first + 24, "<q", len(data)),
        "section start": patched(first + 16, "<q", -1),
        "bootstrap": data[:40],
    }
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for name, bad in cases.items():
        p = tmp_path / f"{name.replace(' ', '-')}.usdc"
        p.write_bytes(bad)
        t = time.process_time()
        with pytest.raises(InputError) as e:
            read_sequence(p)
        assert time.process_time() - t < 2.0, name
        assert "\n" not in str(e.value) and str(p) in str(e.value), name
        assert "crate" in str(e.value), (name, str(e.value))
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024 < 200  # MiB
    assert n >= 1
    from helpers import assert_user_error

    p = tmp_path / "shifted.usdc"
    assert_user_error(["info", p], "cannot read USD: corrupt crate file", str(p))


def test_usd_values_pxr_cannot_convert_print_nothing(tmp_path: Path, capfd) -> None:
    # Found by fuzz_readers: a crate value of a type the bindings cannot convert made pxr's
    # Attribute.Get print "TypeError: No to_python (by-value) converter found ..." on stderr
    # beside the one-line error. Byte edits of the fuzz seed (offset, new bytes) that did.
    pytest.importorskip("pxr")
    from helpers import assert_user_error

    seed = _fuzz_module().make_seeds(tmp_path)["usdc"][0]
    data = seed.read_bytes()
    for k, edits in enumerate(([(1045, b"\x03\x00\x00\x00")], [(727, b"\x01\x00\x00\x00")])):
        b = bytearray(data)
        for at, new in edits:
            b[at : at + len(new)] = new
        p = tmp_path / f"bad{k}.usdc"
        p.write_bytes(bytes(b))
        capfd.readouterr()
        with pytest.raises(InputError) as e:
            read_sequence(p).positions  # noqa: B018 - every frame read
        assert "\n" not in str(e.value)
        out, err = capfd.readouterr()
        assert out == "" and err == "", err
        assert_user_error(["info", p], str(p))
