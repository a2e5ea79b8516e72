"""The latent-code file as untrusted input: read through the safe NPY reader (no pickles, no
allocation sized by a header the bytes do not back)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from vcm.errors import InputError
from vcm.formats.latent_file import is_latent_file, read_latents, write_latents


def _codes(tmp_path: Path) -> Path:
    path = tmp_path / "codes.npz"
    z = np.random.default_rng(0).standard_normal((5, 4, 9)).astype(np.float32)
    write_latents(path, z, [3, 7, 11], True, "ab" * 32, [f"{i}.obj" for i in range(5)])
    return path


def test_round_trip(tmp_path: Path) -> None:
    path = _codes(tmp_path)
    assert is_latent_file(path)
    lat = read_latents(path)
    assert lat.latents.shape == (5, 4, 9) and lat.global_row and lat.model_hash == "ab" * 32
    assert lat.latent_vertices.tolist() == [3, 7, 11] and lat.frame_names[4] == "4.obj"


def _replace_member(path: Path, name: str, raw: bytes, out: Path) -> Path:
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, raw if info.filename == name else src.read(info))
    return out


def test_a_header_larger_than_its_bytes_is_refused(tmp_path: Path) -> None:
    path = _codes(tmp_path)
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False,
                                               "shape": (10**6, 10**4, 9)})
    hostile = _replace_member(path, "latents.npy", buf.getvalue() + bytes(64), tmp_path / "huge.npz")
    with pytest.raises(InputError, match="huge.npz.*truncated or oversized"):
        read_latents(hostile)


def test_pickles_and_damage_are_refused(tmp_path: Path) -> None:
    path = _codes(tmp_path)
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    pickled = _replace_member(path, "latent_vertices.npy", buf.getvalue(), tmp_path / "p.npz")
    with pytest.raises(InputError, match="pickle"):
        read_latents(pickled)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[:300])
    assert not is_latent_file(cut)
    with pytest.raises(InputError, match="cannot read"):
        read_latents(cut)
    other = tmp_path / "seq.npz"
    np.savez(other, positions=np.zeros((2, 3, 3), np.float32))
    assert not is_latent_file(other)
    with pytest.raises(InputError, match="missing"):
        read_latents(other)
