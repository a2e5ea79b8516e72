"""The ``.vcmm`` model bundle: one file with the ONNX encoder/decoder, topology, normalisation,
config and training metadata, plus :class:`ModelBundle`, its torch-free onnxruntime runner.

The container (header, section table, checksums) is :mod:`vcm.models.container`, the weight
conversions :mod:`vcm.models.onnx_weights`; both are re-exported here for older imports.

Normalisation (what encode/decode wrap around the networks; :mod:`vcm.models.normalisation`):
the network sees ``x_t = (aligned_t - template) / scale`` where ``aligned_t`` is frame ``t`` with
its centroid ``c_t`` and best-fit rotation ``R_t`` removed; ``c_t`` and ``R_t`` are carried per
frame in an extra *global* latent row ``[(c_t - centroid_mean) / scale, rotvec(R_t), 0, ...]``
after the ``n_latent_vertices`` vertex rows.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vcm.errors import InputError, StreamError, TopologyMismatchError, VcmError
from vcm.formats.atomic import atomic_write
from vcm.formats.safe_npy import NpyError, read_npz
from vcm.formats.topology import CellKind, Topology
from vcm.models.container import (
    BASIS_MESH,
    COMPRESSED_SECTIONS,
    FLAG_COMPACT,
    FLAG_DECODER_ONLY,
    FLAG_FLOAT16,
    FLAG_PACKED,
    FORMAT_VERSION,
    KNOWN_FLAGS,
    MAGIC,
    MAX_BUNDLE_BYTES,
    MAX_INFLATE_RATIO,
    MAX_LZMA_RATIO,
    MAX_META_BYTES,
    REQUIRED,
    MeshOrder,
    inflate,
    lzma_unpack,
    pack_sections,
    read_bundle_file,
    unpack_basis,
    unpack_cells,
    unpack_grid,
    unpack_sections,
)
from vcm.models.inference import DEFAULT_CHUNK, default_threads, make_session, run_chunked
from vcm.models.normalisation import SCHEMES, Normalisation
from vcm.models.onnx_check import TensorSpec, check_graph
from vcm.models.onnx_weights import onnx_float16, onnx_quantise

__all__ = [
    "COMPRESSED_SECTIONS", "FLAG_COMPACT", "FLAG_DECODER_ONLY", "FLAG_FLOAT16", "FORMAT_VERSION",
    "KNOWN_FLAGS", "MAGIC", "MAX_BUNDLE_BYTES", "MAX_INFLATE_RATIO", "MAX_META_BYTES", "REQUIRED",
    "ModelBundle", "onnx_float16", "onnx_quantise", "pack_sections", "read_bundle_file", "read_npz",
    "unpack_sections",
]

#: Default rounding of the linear basis in :meth:`ModelBundle.compact` (vcm.models.compact).
BASIS_STEP = 0.05

# Caps on what a bundle may claim (docs/security.md, "Models"); each count is also checked
# against the bytes its section actually holds before anything sized by it is allocated.
#: Vertex and cell counts: cell indices are int32.
MAX_VERTICES = 2**31 - 1
MAX_CELLS = 2**31 - 1
#: Channels per latent vertex (the paper uses 9): bounds the ``[T, 1, C]`` global rows.
MAX_LATENT_CHANNELS = 4096
#: Longest latent-vertex name.
MAX_NAME_CHARS = 256
#: The ``hierarchy`` NPZ: at most this many members, and at most
#: ``HIERARCHY_BYTES_PER_VERTEX * V + 1 MiB`` bytes once decompressed (real tables take
#: about 2 KB per vertex), whatever the zip headers or ``.npy`` headers claim.
MAX_HIERARCHY_MEMBERS = 4096
HIERARCHY_BYTES_PER_VERTEX = 8192

#: Sections a decoder-only bundle drops (not needed to turn latents into meshes).
ENCODER_ONLY = ("encoder", "hierarchy")


def _count(value: Any, name: str, lo: int, hi: int) -> int:
    """A JSON integer in ``[lo, hi]`` (``ValueError`` otherwise: floats, bools, strings too)."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in {lo}..{hi}, got {value!r:.40}")
    return value


def _obj(meta: Mapping[str, Any], key: str) -> dict[str, Any]:
    value = meta[key]
    if not isinstance(value, dict):
        raise ValueError(f"{key} must be a JSON object")
    return value

def _arr(data: bytes, dtype: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype)
    return a.reshape(shape) if shape is not None else a

#: A packed bundle's LZMA2 sections may inflate to at most this many times their size (real
#: graphs: 10-20x; the cap bounds what a hostile section can make this reader allocate).
MAX_PACKED_INFLATE_RATIO = 256
_CORNERS = {"triangle": 3, "quad": 4, "tetra": 4, "edge": 2}
#: Most rows a packed ``lin_basis`` section may claim (latent vertices x channels: the caps).
MAX_BASIS_ROWS = 1 << 20


def _unpacked(sections: Mapping[str, bytes], flags: int, where: str) -> dict[str, bytes]:
    """The sections of a packed compact bundle (docs/format-bundle.md §5) in the forms
    :meth:`ModelBundle._parse` reads: the template as float32 ``[V, 3]``, the cells as int32,
    the graphs and other coded sections inflated. Every size comes from ``meta`` counts that
    are checked first, and each stream must inflate to exactly that size."""
    if not flags & FLAG_COMPACT:
        raise ValueError("a packed bundle must be compact (flag bit 2)")
    meta_bytes = sections["meta"]
    if len(meta_bytes) > MAX_META_BYTES:
        raise ValueError(f"meta section of {len(meta_bytes)} bytes exceeds the {MAX_META_BYTES}-byte cap")
    meta = json.loads(meta_bytes.decode("utf-8"))
    if not isinstance(meta, dict):
        raise ValueError("meta is not a JSON object")
    topo = _obj(meta, "topology")
    kind = CellKind(topo["kind"])
    v = _count(topo["n_vertices"], "topology.n_vertices", 1, MAX_VERTICES)
    n_cells = _count(topo.get("n_cells"), "topology.n_cells", 0, MAX_CELLS)
    out = dict(sections)
    # The decoder graph holds the zeroed range lin_basis fills (LZMA2 squeezes it to nothing):
    # its cap grows by that range, which the lin_basis stream itself must be able to hold.
    lifted = _basis_header(sections["lin_basis"]) if "lin_basis" in sections else None
    if lifted is not None and lifted[1] * lifted[2] * 2 > MAX_LZMA_RATIO * len(sections["lin_basis"]) + 4096:
        raise ValueError("lin_basis claims more values than its section can hold")
    for name in COMPRESSED_SECTIONS:
        if name in sections and name not in ("template", "cells"):
            blob = sections[name]
            extra = lifted[1] * lifted[2] * lifted[3] if lifted is not None and name == "decoder" else 0
            out[name] = lzma_unpack(blob, None, name, where,
                                    cap=MAX_PACKED_INFLATE_RATIO * max(len(blob), 1) + extra)
    t = sections["template"]
    if len(t) < 8:
        raise ValueError("packed template section is too short")
    step = float(np.frombuffer(t, "<f8", 1)[0])
    grid = unpack_grid(t[8:], v, "template", where)
    if step > 0 and np.isfinite(step):
        template = (grid * step).astype("<f4")
    elif step == 0:  # the float32 bits themselves
        template = grid.astype("<i4").view("<f4")
    else:
        raise ValueError("invalid template grid step")
    out["template"] = np.ascontiguousarray(template).tobytes()
    corners = _CORNERS.get(kind.value)
    if corners is None:
        if "sizes" not in out:
            raise ValueError("a polygon mesh needs the sizes section")
        sizes = _arr(out["sizes"], "int32")
        if sizes.size != n_cells or (sizes.size and int(sizes.min()) < 3):
            raise ValueError("the sizes section does not hold topology.n_cells polygons")
        count = int(sizes.astype(np.int64).sum())
    else:
        count = corners * n_cells
    cells = unpack_cells(sections["cells"], count, corners, "cells", where)
    out["cells"] = cells.tobytes()
    if "lin_basis" in sections:
        mesh = None
        if sections["lin_basis"][17:18] == bytes([BASIS_MESH]):
            # The mesh layout predicts each vertex from its neighbours in the cells just read.
            mesh = MeshOrder(cells, corners, v, sizes if corners is None else None, where)
        out["decoder"] = _restore_basis(out["decoder"], sections["lin_basis"], where, mesh)
        del out["lin_basis"]
    return out


def _basis_header(section: bytes) -> tuple[int, int, int, int]:
    """``(at, K, D, bytes per value)`` of a ``lin_basis`` section, checked against the caps."""
    if len(section) < 17:
        raise ValueError("lin_basis section is too short")
    at, k, d, width = struct.unpack_from("<QIIB", section, 0)
    if width not in (1, 2) or not 1 <= k <= MAX_BASIS_ROWS or not 1 <= d <= 3 * MAX_VERTICES:
        raise ValueError("lin_basis header is invalid")
    return at, k, d, width


def _restore_basis(graph: bytes, section: bytes, where: str, mesh: MeshOrder | None = None) -> bytes:
    """The decoder graph with its linear basis put back from the ``lin_basis`` section
    (docs/format-bundle.md §5): the byte range it names must lie inside the graph and hold
    zeros only; the graph is then checked like any other."""
    at, k, d, width = _basis_header(section)
    size = k * d * width
    if at + size > len(graph) or graph.count(b"\0", at, at + size) != size:
        raise ValueError("lin_basis does not fit the decoder graph's zeroed range")
    q = unpack_basis(section[17:], k, d, "lin_basis", where, mesh)
    if width == 1:
        if q.size and (int(q.min()) < -128 or int(q.max()) > 127):
            raise ValueError("lin_basis holds a value outside int8")
        raw = q.astype("<i1").tobytes()
    else:
        raw = q.astype("<i2").tobytes()
    return graph[:at] + raw + graph[at + size:]


# --------------------------------------------------------------------------- the bundle
class ModelBundle:
    """A trained autoencoder for one mesh topology, runnable with onnxruntime only.

    Build one with :meth:`create` (training does) or :meth:`load` / :meth:`from_bytes`.
    Latents are ``[T, L, C]`` float32; ``L = n_latent_vertices + 1`` when the bundle carries the
    per-frame centroid/rotation in a trailing global row (``has_global_row``), else
    ``n_latent_vertices``. ``threads`` (default: all cores) and ``chunk`` (frames per
    onnxruntime call, default 64) may be set before the first encode/decode: the encoder uses
    ``threads`` intra-op threads; the decoder always runs single-threaded sessions, ``threads``
    chunks at a time, so its output is bit-identical for any thread or core count (it is what
    error-bounded streams CRC-check).
    """

    def __init__(self, sections: Mapping[str, bytes], flags: int = 0,
                 path: str | os.PathLike[str] | None = None, data: bytes | None = None) -> None:
        self._sections = dict(sections)
        self._flags = int(flags)
        self.path = None if path is None else os.fspath(path)
        where = self.path or "<bytes>"
        # Compact bundles keep their zlib-compressed graph sections as stored (the model hash
        # covers those bytes); the inflated graphs are what is checked and run.
        try:
            if self._flags & FLAG_PACKED:
                view = _unpacked(self._sections, self._flags, where)
            else:
                view = {k: (inflate(v, k, where) if self._flags & FLAG_COMPACT and k in COMPRESSED_SECTIONS
                            else v) for k, v in self._sections.items()}
            self._graphs = {w: view[w] for w in ("encoder", "decoder") if w in view}
            self._parse(view)
        except VcmError as exc:  # e.g. Topology's cell-range check: name the bundle
            raise StreamError(f"model bundle is invalid ({exc.message})", where) from None
        except (KeyError, ValueError, TypeError, UnicodeDecodeError, OverflowError,
                RecursionError) as exc:
            raise StreamError(f"model bundle metadata is invalid ({exc})", where) from None
        if self.topology.hash() != self.metadata["topology"].get("hash", self.topology.hash()):
            raise StreamError("model bundle topology does not match its recorded hash", where)
        # Every graph is checked (external data, operators, signature) before any
        # onnxruntime session can be made from it; make_session checks again.
        for which in ("encoder", "decoder"):
            if which in self._sections:
                check_graph(self._graphs[which], which, where, *self._signature(which))
        self._data = data
        self._enc = None
        self._dec = None
        self.threads: int | None = None
        self.chunk = DEFAULT_CHUNK

    def _parse(self, sections: Mapping[str, bytes]) -> None:
        """Metadata and arrays, every count checked against the section sizes and the caps
        (docs/security.md) before anything sized by it is allocated."""
        meta_bytes = sections["meta"]
        if len(meta_bytes) > MAX_META_BYTES:
            raise ValueError(f"meta section of {len(meta_bytes)} bytes exceeds the "
                             f"{MAX_META_BYTES}-byte cap")
        self.metadata: dict[str, Any] = json.loads(meta_bytes.decode("utf-8"))
        if not isinstance(self.metadata, dict):
            raise ValueError("meta is not a JSON object")
        topo = _obj(self.metadata, "topology")
        kind = CellKind(topo["kind"])
        # The template holds 3 float32 per vertex: the vertex count cannot exceed what it holds.
        v = _count(topo["n_vertices"], "topology.n_vertices", 1, MAX_VERTICES)
        if len(sections["template"]) != 12 * v:
            raise ValueError(f"template section has {len(sections['template'])} bytes, "
                             f"{v} vertices need {12 * v}")
        cells = _arr(sections["cells"], "int32")
        sizes = None
        if kind is CellKind.POLYGON:
            if "sizes" not in sections:
                raise ValueError("a polygon mesh needs the sizes section")
            sizes = _arr(sections["sizes"], "int32")
            if sizes.size and int(sizes.min()) < 3:
                raise ValueError("a polygon has fewer than 3 corners")
        elif cells.size % kind.corners:
            raise ValueError(f"cells section does not hold whole {kind.value} cells")
        n_cells = sizes.size if sizes is not None else cells.size // kind.corners
        if "n_cells" in topo and _count(topo["n_cells"], "topology.n_cells", 0,
                                        MAX_CELLS) != n_cells:
            raise ValueError(f"topology.n_cells is {topo['n_cells']}, the cells section "
                             f"holds {n_cells}")
        self.topology = Topology(v, kind, cells, sizes)
        self.template = _arr(sections["template"], "float32", (v, 3))
        if not np.isfinite(self.template).all():
            raise ValueError("template has non-finite values")
        lat = _obj(self.metadata, "latent")
        # Latent vertices are mesh vertices: at most one per vertex.
        self.n_latent_vertices = _count(lat["n_latent_vertices"], "latent.n_latent_vertices", 1,
                                        v)
        self.latent_channels = _count(lat["channels"], "latent.channels", 1,
                                      MAX_LATENT_CHANNELS)
        if not isinstance(lat["global_row"], bool):
            raise ValueError("latent.global_row must be true or false")
        self.has_global_row = lat["global_row"]
        if "latent_vertices" in sections:
            raw = sections["latent_vertices"]
            if len(raw) != 8 * self.n_latent_vertices:
                raise ValueError(f"latent_vertices section has {len(raw)} bytes, "
                                 f"{self.n_latent_vertices} latent vertices need "
                                 f"{8 * self.n_latent_vertices}")
            self.latent_vertices = _arr(raw, "int64")
        else:
            listed = lat.get("vertices", [])
            if not isinstance(listed, list) or len(listed) not in (0, self.n_latent_vertices):
                raise ValueError("latent.vertices must list one vertex per latent vertex")
            self.latent_vertices = np.asarray(
                [_count(i, "latent.vertices", 0, v - 1) for i in listed], np.int64)
        if self.latent_vertices.size and (self.latent_vertices.min() < 0
                                          or self.latent_vertices.max() >= v):
            raise ValueError("a latent vertex index is outside the mesh")
        names = lat.get("names")
        if names is not None and (
                not isinstance(names, list) or len(names) != self.n_latent_vertices
                or not all(n is None or (isinstance(n, str) and len(n) <= MAX_NAME_CHARS)
                           for n in names)):
            raise ValueError("latent.names must list one name (or null, at most "
                             f"{MAX_NAME_CHARS} characters) per latent vertex")
        #: Optional user-given name of each latent row (``None`` where unnamed).
        self.latent_names: list[str | None] = (list(names) if names is not None
                                               else [None] * self.n_latent_vertices)
        norm = _obj(self.metadata, "normalisation")
        if norm["scheme"] not in SCHEMES:
            raise ValueError(f"unknown normalisation {norm['scheme']!r}")
        scale = float(norm["scale"])
        centroid = np.asarray(norm["centroid_mean"], np.float64)
        if not (np.isfinite(scale) and scale > 0) or centroid.shape != (3,) or \
                not np.isfinite(centroid).all():
            raise ValueError("normalisation needs a positive scale and 3 finite centroid values")
        self.normalisation = Normalisation(norm["scheme"], self.template.astype(np.float64),
                                           scale, centroid)
        if self.has_global_row != self.normalisation.has_global_row or (
                self.latent_channels < self.normalisation.global_values):
            raise ValueError("latent layout does not fit the normalisation")

    def _signature(self, which: str) -> tuple[list[TensorSpec], list[TensorSpec]]:
        """``(inputs, outputs)`` the ``encoder``/``decoder`` graph must have (docs/format.md)."""
        offsets = TensorSpec("offsets", (None, self.n_vertices, 3))
        latents = TensorSpec("latents", (None, self.n_latent_vertices, self.latent_channels))
        return ([offsets], [latents]) if which == "encoder" else ([latents], [offsets])

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, *, encoder: bytes | None, decoder: bytes, topology: Topology,
               normalisation: Normalisation, n_latent_vertices: int, latent_channels: int,
               latent_vertices: np.ndarray,
               config: Mapping[str, Any], training: Mapping[str, Any] | None = None,
               hierarchy: Mapping[str, np.ndarray] | None = None,
               float16: bool = False,
               latent_names: Sequence[str | None] | None = None) -> ModelBundle:
        """Assemble a bundle in memory from exported ONNX bytes and arrays.

        ``latent_names``: optional name per latent row (e.g. ``"head"``), ``None`` where unnamed.
        """
        import onnxruntime

        import vcm

        global_row = normalisation.has_global_row
        meta = {
            "format": "vcmm",
            "format_version": 1,  # autoencoder bundles are container version 1 (version 2: §4)
            "topology": {"kind": topology.kind.value, "n_vertices": topology.n_vertices,
                         "n_cells": topology.n_cells, "hash": topology.hash()},
            "latent": {"n_latent_vertices": int(n_latent_vertices),
                       "channels": int(latent_channels), "global_row": global_row,
                       "L": int(n_latent_vertices) + int(global_row)},
            "normalisation": {
                "scheme": normalisation.scheme,
                "scale": float(normalisation.scale),
                "centroid_mean": [float(c) for c in normalisation.centroid_mean],
            },
            "config": dict(config),
            "training": dict(training or {}),
            "weights_dtype": "float16" if float16 else "float32",
            "versions": {"vcm": vcm.__version__, "onnxruntime": onnxruntime.__version__,
                         "numpy": np.__version__},
        }
        if latent_names is not None and any(n is not None for n in latent_names):
            if len(latent_names) != int(n_latent_vertices):
                raise ValueError(f"{len(latent_names)} latent names for {n_latent_vertices} "
                                 "latent vertices")
            meta["latent"]["names"] = [None if n is None else str(n) for n in latent_names]
        if float16:
            encoder = None if encoder is None else onnx_float16(encoder)
            decoder = onnx_float16(decoder)
        secs: dict[str, bytes] = {"meta": json.dumps(meta, sort_keys=True).encode()}
        if encoder is not None:
            secs["encoder"] = encoder
        secs["decoder"] = decoder
        secs["template"] = np.ascontiguousarray(normalisation.template, "<f4").tobytes()
        secs["cells"] = np.ascontiguousarray(topology.cells, "<i4").tobytes()
        if topology.sizes is not None:
            secs["sizes"] = np.ascontiguousarray(topology.sizes, "<i4").tobytes()
        secs["latent_vertices"] = np.ascontiguousarray(latent_vertices, "<i8").tobytes()
        if hierarchy is not None:
            buf = io.BytesIO()
            np.savez_compressed(buf, **{k: np.asarray(v) for k, v in hierarchy.items()})
            secs["hierarchy"] = buf.getvalue()
        flags = (0 if encoder is not None else FLAG_DECODER_ONLY) | (FLAG_FLOAT16 * float16)
        return cls(secs, flags)

    @classmethod
    def from_bytes(cls, data: bytes, path: str | os.PathLike[str] | None = None) -> ModelBundle:
        """Parse a bundle (full or decoder-only) from bytes; see :func:`unpack_sections`."""
        data = bytes(data)
        _, flags, sections = unpack_sections(data, path)
        return cls(sections, flags, path=path, data=data)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ModelBundle:
        """Read a ``.vcmm`` file (``InputError`` if unreadable, ``StreamError`` if corrupt)."""
        return cls.from_bytes(read_bundle_file(path), path)

    def to_bytes(self) -> bytes:
        """The container bytes of this bundle."""
        if self._data is None:
            self._data = pack_sections(self._sections, self._flags)
        return self._data

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the bundle atomically."""
        with atomic_write(path) as f:
            f.write(self.to_bytes())
        self.path = os.fspath(path)

    def decoder_only_bytes(self) -> bytes:
        """A valid ``.vcmm`` without the encoder (and the sampling tables), for embedding in a
        stream; :meth:`from_bytes` loads it and :meth:`decode` works, :meth:`encode` refuses."""
        secs = {k: v for k, v in self._sections.items() if k not in ENCODER_ONLY}
        return pack_sections(secs, self._flags | FLAG_DECODER_ONLY)

    def compact(self, bits: int = 8, basis_step: float | None = BASIS_STEP,
                max_decoder_bytes: int | None = None, components: int | None = None) -> ModelBundle:
        """This bundle with ``bits``-bit weights (per-tensor scales) and zlib-compressed graph
        sections (flag ``FLAG_COMPACT``; docs/format-bundle.md), the linear path's basis
        rounded row by row by latent energy (``basis_step``; ``None`` uses ``bits``) and, with
        ``max_decoder_bytes``, a linear-only model cut to the components that fit, or to exactly
        ``components`` of them (:func:`vcm.models.compact.compact_bundle`). Needs ``onnx``."""
        if self._flags & FLAG_COMPACT:
            raise InputError("the model bundle is already compact", self.path)
        from vcm.models.compact import compact_bundle

        return compact_bundle(self._sections, self._graphs, self._flags, self.metadata, self.scale,
                              lambda secs, flags: ModelBundle(secs, flags, path=self.path),
                              bits=bits, basis_step=basis_step, max_decoder_bytes=max_decoder_bytes,
                              components=components)

    def without_timings(self) -> ModelBundle:
        """This bundle with the wall-clock figures of its training record removed (total
        seconds, per-epoch times), so that seeded training for a fixed number of epochs gives
        the same bytes, hence the same model hash, on any machine and run."""
        meta = json.loads(self._sections["meta"].decode("utf-8"))
        training = meta.get("training", {})
        training.pop("seconds", None)
        if isinstance(training.get("history"), list):
            training["history"] = [[row[0], *row[2:]] if isinstance(row, list) and len(row) > 2 else row
                                   for row in training["history"]]
        secs = {**self._sections, "meta": json.dumps(meta, sort_keys=True).encode("utf-8")}
        return ModelBundle(secs, self._flags, path=self.path)

    @property
    def compact_weights(self) -> bool:
        return bool(self._flags & FLAG_COMPACT)


    # ------------------------------------------------------------------ identity
    @property
    def bundle_hash(self) -> str:
        """SHA-256 hex of the file bytes."""
        return hashlib.sha256(self.to_bytes()).hexdigest()

    @property
    def topology_hash(self) -> str:
        return self.topology.hash()

    @property
    def decoder_hash(self) -> str:
        """SHA-256 hex of :meth:`decoder_only_bytes`: the model identity a stream records.

        Equal for a full bundle and for its decoder-only copy (embedded in a stream), so a
        stream made with either decodes with either, and with nothing else.
        """
        if getattr(self, "_decoder_hash", None) is None:
            self._decoder_hash = hashlib.sha256(self.decoder_only_bytes()).hexdigest()
        return self._decoder_hash

    @property
    def decoder_only(self) -> bool:
        return "encoder" not in self._sections

    @property
    def float16(self) -> bool:
        return bool(self._flags & FLAG_FLOAT16)

    @property
    def latent_shape(self) -> tuple[int, int]:
        """``(L, C)`` of the latents :meth:`encode` returns and :meth:`decode` takes."""
        return (self.n_latent_vertices + int(self.has_global_row), self.latent_channels)

    @property
    def n_vertices(self) -> int:
        return self.topology.n_vertices

    def section(self, name: str) -> bytes:
        return self._sections[name]

    def section_names(self) -> list[str]:
        return list(self._sections)

    def hierarchy_arrays(self) -> dict[str, np.ndarray] | None:
        """The graph-sampling tables (``Hierarchy.from_arrays`` input), if the bundle has them."""
        if "hierarchy" not in self._sections:
            return None
        cap = HIERARCHY_BYTES_PER_VERTEX * self.n_vertices + (1 << 20)
        try:
            return read_npz(self._sections["hierarchy"], cap, MAX_HIERARCHY_MEMBERS)
        except NpyError as exc:
            raise StreamError(f"model bundle hierarchy section is invalid ({exc})",
                              self.path or "<bytes>") from None

    def latent_row(self, key: str | int) -> int:
        """The latent row a name (see :attr:`latent_names`) or a row index refers to."""
        if isinstance(key, str) and not key.lstrip("-").isdigit():
            if key in self.latent_names:
                return self.latent_names.index(key)
            known = ", ".join(n for n in self.latent_names if n) or "none"
            raise InputError(f"no latent vertex is named {key!r} (names: {known})", self.path)
        row = int(key)
        if not 0 <= row < self.n_latent_vertices:
            raise InputError(f"latent vertex {row} does not exist (the model has "
                             f"{self.n_latent_vertices}: 0..{self.n_latent_vertices - 1})",
                             self.path)
        return row

    def check_topology(self, topology: Topology, what: str | None = None) -> None:
        """Raise :class:`TopologyMismatchError` unless ``topology`` is the bundle's mesh.

        ``what`` names the input in the message (e.g. the frames' path).
        """
        if topology.hash() != self.topology_hash:
            got = f"{what} has" if what else "got"
            raise TopologyMismatchError(
                f"model was trained for another mesh (topology {self.topology_hash[:12]}, "
                f"{self.topology.n_vertices} vertices; {got} {topology.hash()[:12]}, "
                f"{topology.n_vertices} vertices)", self.path)

    def info(self) -> dict[str, Any]:
        """Summary for ``vcm info MODEL.vcmm``."""
        meta = self.metadata
        training = meta.get("training", {})
        return {
            "path": self.path,
            "format": f"vcmm v{meta.get('format_version')}",
            "decoder_only": self.decoder_only,
            "bytes": len(self.to_bytes()),
            "decoder_only_bytes": len(self.decoder_only_bytes()),
            "weights": meta.get("weights_dtype"),
            "vertices": self.n_vertices,
            "cells": self.topology.n_cells,
            "cell_kind": self.topology.kind.value,
            "topology_hash": self.topology_hash,
            "model_hash": self.decoder_hash,
            "latent_shape": list(self.latent_shape),
            "latent_vertices": [int(v) for v in self.latent_vertices],
            **({"latent_names": [n or "" for n in self.latent_names]}
               if any(self.latent_names) else {}),
            "normalisation": meta.get("normalisation", {}).get("scheme"),
            # Region-restricted decoder (localized latents): unrestricted finest levels.
            "decoder": ("unrestricted" if training.get("seam_levels") is None
                        else f"region-restricted, {training['seam_levels']} free level"
                        + ("" if training["seam_levels"] == 1 else "s")),
            **{f"training_{k}": v for k, v in training.items()
               if isinstance(v, (int, float, str)) and not isinstance(v, bool)},
        }

    # ------------------------------------------------------------------ running
    def _session(self, which: str):
        if which == "encoder":
            if self._enc is None:
                self._enc = self._make_session("encoder", self.threads)
            return self._enc
        if self._dec is None:
            # One intra-op thread: the decoder's output is CRC-checked by error-bounded
            # streams and must be bit-identical on every machine and core count (a
            # multi-threaded reduction splits sums differently); ``threads`` only speeds up
            # encoding.
            self._dec = self._make_session("decoder", 1)
        return self._dec

    def _make_session(self, which: str, threads: int | None):
        return make_session(self._graphs[which], threads, what=which,
                            path=self.path or "<bytes>", signature=self._signature(which))

    @property
    def scale(self) -> float:
        return self.normalisation.scale

    def normalise(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``[T, V, 3]`` -> (network input ``[T, V, 3]``, global rows ``[T, g, C]``
        with ``g`` = 1 or 0)."""
        return self.normalisation.forward(positions, self.latent_channels)

    def denormalise(self, offsets: np.ndarray, latents: np.ndarray) -> np.ndarray:
        """Network output ``[T, V, 3]`` + the latents (for the global row) -> positions."""
        g = latents[:, self.n_latent_vertices:] if self.has_global_row else None
        return self.normalisation.inverse(offsets, g)

    def encode(self, positions: np.ndarray) -> np.ndarray:
        """Positions ``[T, V, 3]`` -> latents ``[T, L, C]`` float32 (chunks of ``self.chunk``)."""
        if self.decoder_only:
            raise VcmError("this model bundle holds only the decoder; encoding needs the full "
                           ".vcmm", self.path)
        positions = np.asarray(positions)
        if positions.ndim == 2:
            positions = positions[None]
        if positions.ndim != 3 or positions.shape[1:] != (self.n_vertices, 3):
            raise TopologyMismatchError(
                f"positions have shape {tuple(positions.shape)}, the model expects "
                f"[T, {self.n_vertices}, 3]", self.path)
        if not np.isfinite(positions).all():
            t = int(np.argwhere(~np.isfinite(positions))[0, 0])
            raise InputError(f"non-finite position (NaN or Inf) in frame {t}", self.path)
        out = np.empty((positions.shape[0], *self.latent_shape), np.float32)
        sess = self._session("encoder")
        for s in range(0, positions.shape[0], self.chunk):
            x, g = self.normalise(positions[s:s + self.chunk])
            z = run_chunked(sess, x, self.chunk, out_shape=(self.n_latent_vertices,
                                                            self.latent_channels),
                            what="encoder", path=self.path)
            out[s:s + len(x), :self.n_latent_vertices] = z
            if self.has_global_row:  # "none" has no global row (its g is [T, 1, 0])
                out[s:s + len(x), self.n_latent_vertices:] = g
        return out

    def decode(self, latents: np.ndarray) -> np.ndarray:
        """Latents ``[T, L, C]`` -> positions ``[T, V, 3]`` float32 (chunks of ``self.chunk``).

        Rows may be edited independently (one row per latent vertex, then the global row).
        """
        latents = np.asarray(latents, np.float32)
        if latents.ndim == 2:
            latents = latents[None]
        if latents.ndim != 3 or latents.shape[1:] != self.latent_shape:
            raise InputError(f"latents have shape {tuple(latents.shape)}, the model expects "
                             f"[T, {self.latent_shape[0]}, {self.latent_shape[1]}]", self.path)
        out = np.empty((latents.shape[0], self.n_vertices, 3), np.float32)
        sess = self._session("decoder")
        # Chunks run concurrently on single-threaded sessions: chunk boundaries (multiples of
        # self.chunk) and so the result do not depend on the worker count.
        workers = self.threads or default_threads()
        block = self.chunk * workers
        for s in range(0, latents.shape[0], block):
            z = latents[s:s + block]
            y = run_chunked(sess, np.ascontiguousarray(z[:, :self.n_latent_vertices]),
                            self.chunk, workers=workers, out_shape=(self.n_vertices, 3),
                            what="decoder", path=self.path)
            out[s:s + len(z)] = self.denormalise(y, z)
        return out

    def __repr__(self) -> str:
        kind = "decoder-only " if self.decoder_only else ""
        return (f"ModelBundle({kind}{self.n_vertices} vertices, latent {self.latent_shape}, "
                f"{self.metadata['weights_dtype']}, {len(self.to_bytes())} bytes)")
