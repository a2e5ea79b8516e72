"""Shared fixtures: the real data folder and small synthetic sequences."""

from __future__ import annotations

import tarfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers import SHARED_DATA, animate, grid, shared_path

from vcm.formats.registry import natural_sorted
from vcm.formats.sequence import MeshSequence
from vcm.formats.topology import CellKind, Topology


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared real-data folder; skips the test when it is not there."""
    shared_path("README.md")
    return SHARED_DATA


@pytest.fixture(scope="session")
def shared_frames(shared_data: Path, tmp_path_factory) -> Callable[[str, int], list[Path]]:
    """``get(folder, n)``: the first ``n`` frames (naturally sorted) of a shared set's
    ``frames.tar.xz`` (or ``frames/`` folder), as files in a temporary directory."""
    cache: dict[tuple[str, int], list[Path]] = {}

    def get(folder: str, n: int) -> list[Path]:
        if (folder, n) in cache:
            return cache[folder, n]
        src = shared_data / folder
        out = tmp_path_factory.mktemp(folder)
        if (src / "frames.tar.xz").is_file():
            with tarfile.open(src / "frames.tar.xz", "r:xz") as tar:
                members = {m.name: m for m in tar.getmembers()
                           if m.isfile() and m.name.endswith(".obj")}
                paths = []
                for name in natural_sorted(members)[:n]:
                    dest = out / Path(name).name
                    dest.write_bytes(tar.extractfile(members[name]).read())
                    paths.append(dest)
        else:
            paths = []
            for p in natural_sorted(str(p) for p in (src / "frames").glob("*.obj"))[:n]:
                dest = out / Path(p).name
                dest.write_bytes(Path(p).read_bytes())
                paths.append(dest)
        if len(paths) < n:
            pytest.skip(f"{folder} has fewer than {n} frames")
        cache[folder, n] = paths
        return paths

    return get


@pytest.fixture
def tri_sequence() -> MeshSequence:
    pos, quads = grid()
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    topo = Topology(len(pos), CellKind.TRIANGLE, tris)
    return MeshSequence.from_arrays(animate(pos, 6), topo, name="tri")


@pytest.fixture
def quad_sequence() -> MeshSequence:
    pos, quads = grid()
    return MeshSequence.from_arrays(animate(pos, 4, 1), Topology(len(pos), CellKind.QUAD, quads),
                                    name="quad")


@pytest.fixture
def polygon_sequence() -> MeshSequence:
    """Mixed triangles, quads and one pentagon; colours as attribute ``rgb``."""
    pos, quads = grid()
    faces = [list(q) for q in quads[2:]]
    faces.append([int(quads[0][0]), int(quads[0][1]), int(quads[1][1]), int(quads[1][2]),
                  int(quads[0][2])])
    faces.append([int(quads[0][0]), int(quads[0][2]), int(quads[0][3])])
    sizes = np.array([len(f) for f in faces], np.int32)
    topo = Topology(len(pos), CellKind.POLYGON, np.concatenate(faces), sizes)
    frames = animate(pos, 3, 2)
    rgb = np.random.default_rng(3).integers(0, 256, (len(pos), 3)) / np.float32(255)
    attrs = {"rgb": np.broadcast_to(rgb.astype(np.float32)[None], (3, len(pos), 3))}
    return MeshSequence.from_arrays(frames, topo, attributes=attrs, name="poly")


@pytest.fixture
def tet_sequence() -> MeshSequence:
    """Two tetrahedra sharing a face, 3 frames."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], np.float32)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    return MeshSequence.from_arrays(animate(pos, 3, 4), Topology(5, CellKind.TETRA, tets),
                                    name="tet")
