"""docs/format-topology.md is exact: an independent reader written from that page alone (plain
per-cell loops, no pointer jumping, nothing from vcm.codec) decodes vcm's topology sections to
the same cells. Integer blocks are read with tests/spec_reader.py (docs/format.md §3.4)."""

from __future__ import annotations

import itertools
import lzma

import numpy as np
import pytest
from spec_reader import Block, Bytes, topology_cells

from vcm.codec.topology_section import encode_topology_methods
from vcm.formats.topology import CellKind, Topology

W, COPIES = 6, 8
N_MODES = W + 3
CORNERS = {1: 3, 2: 4, 4: 4, 5: 2}
FACETS = {1: [(0, 1), (1, 2), (2, 0)], 2: [(0, 1), (1, 2), (2, 3), (3, 0)],
          4: [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]}


def _uncopy(symbols) -> list[int]:
    out: list[int] = []
    for n, s in enumerate(int(x) for x in symbols):
        assert s >= COPIES or s + 1 <= n
        out.append(out[n - s - 1] if s < COPIES else s - COPIES)
    return out


def _unzigzag(z: int) -> int:
    return z // 2 if z % 2 == 0 else -(z + 1) // 2


class _Bits:
    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def take(self, n: int) -> int:
        v = 0
        for k in range(n):
            byte, bit = divmod(self.pos, 8)
            v |= ((self.data[byte] >> bit) & 1) << k
            self.pos += 1
        return v


def read_section(payload: bytes) -> tuple[int, np.ndarray, np.ndarray | None]:
    """(kind code, flat cells, polygon sizes) of any topology-section payload."""
    if payload[0] < 0x80:
        kind, _, flat, sizes = topology_cells(payload)
        return kind, flat, sizes
    r = Bytes(payload)
    kind, method = r.get("B") & 0x7F, r.get("B")
    _, n_cells, n = r.get("III")
    sizes = None
    if kind == 3:
        sizes = Block(r, 1).segment(np.zeros(n_cells, np.int64))
    size = list(sizes) if sizes is not None else [CORNERS[kind]] * n_cells
    start = list(itertools.accumulate([0] + size[:-1]))
    if method == 2:
        raw = lzma.decompress(r.take(len(payload) - r.p))
        assert len(raw) == 4 * n
        return kind, np.frombuffer(raw, "<i4").astype(np.int64), sizes
    assert method == 1
    layout = r.get("B")
    facets = FACETS.get(kind)
    choice = [0] * n_cells
    fsym: dict[int, int] = {}
    if facets:
        m, nf = len(facets[0]), len(facets)
        perms = list(itertools.permutations(range(m)))
        n_sym = nf * nf * len(perms)
        k = CORNERS[kind]
        if layout == 0:
            choice = _uncopy(Block(r, 1).segment(np.zeros(n_cells, np.int64)))
            att = [i for i in range(n_cells) if choice[i]]
            s = Block(r, 2).segment(np.array([0 if choice[i] == 1 else 1 for i in att], np.int64))
            fsym = dict(zip(att, (int(x) for x in s), strict=True))
        else:
            n_ids = r.get("I")
            ids = list(itertools.accumulate(int(x) for x in Block(r, 1).segment(np.zeros(n_ids, np.int64))))
            cell_modes = []
            for idx in _uncopy(Block(r, 1).segment(np.zeros(n_cells, np.int64))):
                rest, modes = divmod(ids[idx], N_MODES**k)
                c, s1 = divmod(rest, n_sym + 1)
                choice[len(cell_modes)] = c
                if c:
                    fsym[len(cell_modes)] = s1 - 1
                cell_modes.append(modes)
    # covered corners and their sources (cell, corner) once the targets are known
    covered: dict[int, tuple[int, int]] = {}  # corner -> (cell whose target it copies, corner in target)
    first_shared: dict[int, int] = {}
    for i, s in fsym.items():
        pi, fcfp = s % len(perms), s // len(perms)
        fc, fp = divmod(fcfp, nf)
        for q in range(m):
            covered[start[i] + facets[fc][q]] = (i, facets[fp][perms[pi][q]])
        first_shared[i] = start[i] + facets[fc][0]
    cell_of = [i for i in range(n_cells) for _ in range(size[i])]
    uncovered = [p for p in range(n) if p not in covered]

    def ctx(u: int) -> int:
        return 0 if choice[cell_of[u]] else 1 + min(u - start[cell_of[u]], 2)

    if layout == 0:
        mode = _uncopy(Block(r, 4).segment(np.array([ctx(u) for u in uncovered], np.int64)))
    else:
        digit: dict[int, int] = {}
        mode = []
        for u in uncovered:
            c = cell_of[u]
            q = digit.get(c, 0)
            digit[c] = q + 1
            mode.append(cell_modes[c] // N_MODES**q % N_MODES)
    blocks = []
    if facets:
        blocks.append(Block(r, 1).segment(np.zeros(sum(c == 1 for c in choice), np.int64)))
        blocks.append(Block(r, 1).segment(np.zeros(sum(c >= 2 for c in choice), np.int64)))
    by_mode = {0: [], 1: [], 2: [], 3: []}
    for u, md in zip(uncovered, mode, strict=True):
        by_mode[min(md, 3)].append(u)
    blocks.append(Block(r, 4).segment(np.array([ctx(u) for u in by_mode[0]], np.int64)))
    blocks.append(Block(r, 2).segment(np.array([1 if choice[cell_of[u]] else 0 for u in by_mode[1]], np.int64)))
    blocks.append(Block(r, 4).segment(np.array([ctx(u) for u in by_mode[2]], np.int64)))
    blocks.append(Block(r, 4).segment(np.array([ctx(u) for u in by_mode[3]], np.int64)))
    bits = _Bits(r.take(r.get("I")))
    assert r.p == len(payload)

    def value(s: int) -> int:
        if s < 16:
            return s
        b = (s - 16) // 2 + 5
        return (1 << (b - 1)) + ((s - 16) % 2 << (b - 2)) + bits.take(b - 2)

    values = [[value(int(s)) for s in blk] for blk in blocks]
    target = [-1] * n_cells
    if facets:
        explicit, chained = iter(values[0]), iter(values[1])
        for i in range(n_cells):
            if choice[i] == 1:
                target[i] = i - (next(explicit) + 1)
            elif choice[i] >= 2:
                target[i] = target[i - (choice[i] - 1)] + _unzigzag(next(chained))
        values = values[2:]
    delta = {u: v for md in range(4) for u, v in zip(by_mode[md], values[md], strict=True)}
    v = [0] * n
    last_next = None
    for i in range(n_cells):
        corners = range(start[i], start[i] + size[i])
        for p in corners:
            if p in covered:
                v[p] = v[start[target[i]] + covered[p][1]]
        for p in corners:
            if p in covered:
                continue
            md = mode[uncovered.index(p)]
            if md == 0:
                v[p] = v[p - delta[p] - 1]
            elif md == 1:
                v[p] = _unzigzag(delta[p]) + (0 if last_next is None else v[last_next] + 1)
                last_next = p
            elif md == 2:
                if choice[i]:
                    a = first_shared[i]
                elif p > start[i]:
                    a = start[i]
                else:
                    a = start[i - 1] if i > 0 else None
                v[p] = _unzigzag(delta[p]) + (0 if a is None else v[a])
            else:
                v[p] = v[p - (md - 2)] + _unzigzag(delta[p])
    return kind, np.array(v, np.int64), sizes


def _meshes() -> list[Topology]:
    rng = np.random.default_rng(11)
    nx, ny = 14, 10
    quads = np.array([[y * nx + x, y * nx + x + 1, (y + 1) * nx + x + 1, (y + 1) * nx + x]
                      for y in range(ny - 1) for x in range(nx - 1)])
    tris = np.stack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], 1).reshape(-1, 3)
    sizes = rng.integers(3, 7, 50)
    return [
        Topology(nx * ny, CellKind.TRIANGLE, tris),
        Topology(nx * ny, CellKind.TRIANGLE, np.roll(tris, 1, 1)[rng.permutation(len(tris))]),
        Topology(400, CellKind.TRIANGLE, rng.integers(0, 400, (150, 3))),
        Topology(nx * ny, CellKind.QUAD, quads),
        Topology(nx * ny, CellKind.TETRA, np.array([[a, a + 1, a + nx, a + nx + 1] for a in range(100)])),
        Topology(300, CellKind.POLYGON, rng.integers(0, 300, int(sizes.sum())), sizes),
        Topology(nx * ny, CellKind.EDGE, quads[:, :2]),
    ]


@pytest.mark.parametrize("index", range(len(_meshes())))
def test_the_spec_reader_decodes_every_coding(index):
    t = _meshes()[index]
    for name, payload in encode_topology_methods(t, every=True).items():
        if name.startswith("adaptive"):  # methods 5, 4, 3: tests/spec_topology_m5.py, _m4.py, spec_reader.py
            continue
        kind, flat, sizes = read_section(payload)
        assert kind == t.kind.code, name
        assert np.array_equal(flat, t.cells.reshape(-1)), name
        if t.sizes is not None:
            assert np.array_equal(sizes, t.sizes), name


def test_both_layouts_meet_the_spec_reader():
    layouts = set()
    big = Topology(60 * 40, CellKind.TRIANGLE, np.array(
        [[y * 60 + x, y * 60 + x + 1 + dy * 60, (y + 1) * 60 + x + (1 - dy)]
         for y in range(39) for x in range(59) for dy in (0, 1)]))
    for t in [*_meshes(), big]:
        payload = encode_topology_methods(t, every=True)["reference"]
        if t.kind is not CellKind.POLYGON:  # the layout byte follows the 14-byte head
            layouts.add(payload[14])
        assert np.array_equal(read_section(payload)[1], t.cells.reshape(-1))
    assert layouts == {0, 1}
