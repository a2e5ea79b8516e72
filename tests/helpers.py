"""Helpers shared by the test modules (no tests here): the CLI runner, the data paths, small
synthetic grids and sequences, and the codec tests' model-as-callables shortcut. The one
helpers module: fixtures built on these live in ``conftest.py``.

Test modules import it as ``from helpers import ...`` (pytest puts ``tests/`` on the path, as
there is no ``__init__.py``). Fixtures built on these live in ``conftest.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from vcm.cli.main import main
from vcm.formats.topology import CellKind, Topology

ROOT = Path(__file__).resolve().parents[1]
#: The repository's own small demo cache (121 frames, 2145 vertices, 4096 triangles).
DEMO = ROOT / "data" / "warp-cloth-bunny-121.npz"
#: The shared real-data folder, ``../shared/data`` next to the repository (README.md indexes it).
SHARED_DATA = (ROOT / ".." / "shared" / "data").resolve()
#: The name the codec tests use for it.
DATA = SHARED_DATA


# --------------------------------------------------------------------------- data paths
def shared_path(*parts: str) -> Path:
    """``SHARED_DATA / parts``, or skip the calling test (with the path) when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data not found: {path}")
    return path


# --------------------------------------------------------------------------- command line
def run(*args: object) -> tuple[int, str, str]:
    """Run ``vcm ARGS`` in-process: ``(exit code, stdout, stderr)``. Exceptions the CLI does not
    turn into a message propagate, so a traceback fails the test where it happened."""
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.stdout, result.stderr


def assert_user_error(args: Sequence[object], *needles: str) -> str:
    """Run ``vcm ARGS``, expect exit status 2 and one ``vcm: error: ...`` line as the last line
    of stderr (progress bars may precede it), with every needle in it; returns that line."""
    code, out, err = run(*args)
    assert code == 2, (code, out, err)
    lines = [line for line in err.strip().splitlines() if line.startswith("vcm: ")]
    assert len(lines) == 1 and err.strip().endswith(lines[0]), err
    assert lines[0].startswith("vcm: error: ") and "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def write_obj(path: Path, positions: np.ndarray, faces: Sequence[Sequence[int]],
              extra: str = "") -> Path:
    """A minimal OBJ file (``v`` and 1-based ``f`` lines, then ``extra``). Coordinates are
    written with ``repr`` of the float64 value, which reads back to the same float32."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(positions).tolist()]
    lines += ["f " + " ".join(str(int(i) + 1) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


# --------------------------------------------------------------------------- grids
# One vertex numbering for every grid: row-major with x fastest, vertex (row r, column c) is
# r * nx + c. Triangles split each quad (a, b, d, c) along its a-d diagonal.
def _corners(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    idx = np.arange(nx * ny).reshape(ny, nx)
    return (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(),
            idx[1:, 1:].ravel())


def grid_positions(nx: int, ny: int, spacing: float = 1.0, offset: Sequence[float] = (0.0, 0.0),
                   dtype: type = np.float32) -> np.ndarray:
    """``[nx*ny, 3]`` positions of a planar grid in z = 0: column c at x = offset[0] + c*spacing,
    row r at y = offset[1] + r*spacing."""
    x, y = np.meshgrid(np.arange(nx) * spacing + offset[0], np.arange(ny) * spacing + offset[1])
    return np.stack([x.ravel(), y.ravel(), np.zeros(nx * ny)], 1).astype(dtype)


def grid_quads(nx: int, ny: int) -> np.ndarray:
    """``[(nx-1)*(ny-1), 4]`` quads of the grid, counter-clockwise seen from +z."""
    a, b, c, d = _corners(nx, ny)
    return np.stack([a, b, d, c], 1)


def grid_triangles(nx: int, ny: int) -> np.ndarray:
    """``[2*(nx-1)*(ny-1), 3]`` int32 triangles: every quad's (a, b, d) first, then every (a, d, c)."""
    a, b, c, d = _corners(nx, ny)
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def grid_edges(nx: int, ny: int) -> np.ndarray:
    """``[E, 2]`` edges of the triangulated grid: horizontal, then vertical, then diagonal."""
    idx = np.arange(nx * ny).reshape(ny, nx)
    return np.concatenate([np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
                           np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], 1),
                           np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()], 1)])


def grid_topology(nx: int, ny: int, kind: CellKind | str = CellKind.TRIANGLE) -> Topology:
    """The grid's :class:`Topology`: ``grid_triangles`` or, for ``kind="quad"``, ``grid_quads``."""
    kind = CellKind(kind)
    if kind is CellKind.QUAD:
        return Topology(nx * ny, kind, grid_quads(nx, ny))
    if kind is CellKind.TRIANGLE:
        return Topology(nx * ny, kind, grid_triangles(nx, ny))
    raise ValueError(f"no grid of {kind}")


def grid(nx: int = 5, ny: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Vertex positions ``[nx*ny, 3]`` of a planar grid and its quads ``[Q, 4]``."""
    return grid_positions(nx, ny), grid_quads(nx, ny)


def animate(base: np.ndarray, n_frames: int, seed: int = 0) -> np.ndarray:
    """``[T, V, 3]`` float32 frames: ``base`` plus smooth motion plus awkward float32 noise
    (values whose decimal text needs all nine significant digits)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames, dtype=np.float32)[:, None, None]
    noise = rng.standard_normal((n_frames,) + base.shape).astype(np.float32) * np.float32(1e-3)
    return (base[None] + np.sin(0.3 * t) * np.float32(0.1) + noise).astype(np.float32)


# --------------------------------------------------------------------------- the wave sheet
# The codec tests' sequence. Its own vertex numbering: u (nx samples) is the slow index, so
# vertex (i along u, j along v) is i * ny + j; grid_faces triangulates that numbering.
def wave_sequence(n_frames: int = 96, nx: int = 24, ny: int = 16, seed: int = 0) -> np.ndarray:
    """A flag-like sheet [T, nx*ny, 3]: travelling waves plus a little noise (float32)."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    t = np.arange(n_frames)[:, None] / 24.0
    z = 0.1 * np.sin(6 * u - 2.0 * t) * u + 0.05 * np.cos(4 * v + 1.3 * t) * u
    x = u + 0.02 * np.sin(3 * v + t)
    y = v + 0.01 * np.cos(5 * u - 0.7 * t)
    p = np.stack([np.broadcast_to(x, z.shape), np.broadcast_to(y, z.shape), z], axis=-1)
    p = p + rng.normal(0, 2e-4, p.shape)
    return p.astype(np.float32)


def grid_faces(nx: int = 24, ny: int = 16) -> np.ndarray:
    """``[2*(nx-1)*(ny-1), 3]`` int32 triangles of :func:`wave_sequence`'s sheet."""
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    return np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    ).astype(np.int32)


def compress_with(frames, encode, decode, out, *, topology_hash, model_hash, n_vertices, latent_shape,
                  embedded_model=None, keep_reconstruction=False, progress=False, **params):
    """:func:`vcm.codec.compress` with a model given as two callables and its identity (the
    shape most codec tests use); ``params`` are :class:`vcm.codec.CodecParams` fields."""
    from vcm.codec import CallableModel, CodecParams, compress

    model = CallableModel(encode, decode, latent_shape, model_hash, topology_hash, n_vertices=n_vertices)
    return compress(frames, model, out, CodecParams(**params), embedded_model=embedded_model,
                    keep_reconstruction=keep_reconstruction, progress=progress)


def rigid_tube(n_frames: int = 6, nx: int = 16, ny: int = 8, seed: int = 3) -> tuple[np.ndarray, Topology]:
    """A jittered tube (triangles) bent at two joints by random angles each frame: poses whose
    local detail turns with the limb, which the rigid pose predictor (stream versions 8 and 9)
    follows and a delta does not. Used by its tests and benchmarks/fuzz_streams.py's seeds."""
    rng = np.random.default_rng(seed)
    u, a = np.meshgrid(np.linspace(0, 3, nx), np.linspace(0, 2 * np.pi, ny, endpoint=False), indexing="ij")
    u, a = u + rng.uniform(-0.03, 0.03, u.shape), a + rng.uniform(-0.2, 0.2, a.shape)
    r = 0.2 + 0.03 * np.sin(7 * u) + rng.uniform(0, 0.02, u.shape)
    rest = np.stack([u.reshape(-1), (r * np.cos(a)).reshape(-1), (r * np.sin(a)).reshape(-1)], 1)
    frames = []
    for _ in range(n_frames):
        p = rest.copy()
        for joint in (1.0, 2.0):
            ang = rng.uniform(-0.9, 0.9)
            c, s = np.cos(ang), np.sin(ang)
            f = np.clip((rest[:, 0] - joint + 0.1) / 0.2, 0, 1)[:, None]
            rel = p - [joint, 0, 0]
            rot = np.stack([rel[:, 0] * c - rel[:, 1] * s, rel[:, 0] * s + rel[:, 1] * c, rel[:, 2]], 1)
            p = (1 - f) * p + f * (rot + [joint, 0, 0])
        frames.append(p + rng.normal(0, 1e-4, p.shape))
    idx = np.arange(nx * ny).reshape(nx, ny)
    j1 = np.roll(idx, -1, axis=1)
    quads = np.stack([idx[:-1], idx[1:], j1[1:], j1[:-1]], -1).reshape(-1, 4)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return np.asarray(frames, np.float32), Topology(nx * ny, CellKind.TRIANGLE, tris)



def turned_poses(x: np.ndarray, seed: int = 5) -> np.ndarray:
    """Frames ``x`` [T, V, 3] (e.g. :func:`rigid_tube`'s), each also turned as a whole about the x
    axis by a random angle: unrelated poses, which the frame before predicts badly (the encoder tries
    the rigid block only there: residual.RIGID_GRID_MIN_DELTA_SHARE) and the rigid map well."""
    rng = np.random.default_rng(seed)
    out = np.empty_like(x)
    for t, ang in enumerate(rng.uniform(-np.pi, np.pi, len(x))):
        c, s = np.cos(ang), np.sin(ang)
        out[t] = np.stack([x[t, :, 0], c * x[t, :, 1] - s * x[t, :, 2], s * x[t, :, 1] + c * x[t, :, 2]], 1)
    return out

