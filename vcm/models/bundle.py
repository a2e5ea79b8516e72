"""The ``.vcmm`` model bundle: one file with the ONNX encoder/decoder, topology, normalisation,
config and training metadata, plus :class:`ModelBundle`, its torch-free onnxruntime runner.

Byte layout (all little-endian; ``docs/format.md`` section 2 is the normative description)::

    0   4  magic b"VCMM"
    4   2  u16 format version (FORMAT_VERSION)
    6   2  u16 flags (bit 0: decoder only, bit 1: float16 weights)
    8   4  u32 section count n
    12  4  u32 CRC32 of bytes 0..11 followed by the section table
    16  72*n section table: name (24 bytes ASCII, NUL padded), u64 offset, u64 length,
           32-byte SHA-256 of the section bytes
    ... section bytes, each starting on an 8-byte boundary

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
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vcm.errors import InputError, StreamError, TopologyMismatchError, VcmError
from vcm.formats.atomic import atomic_write
from vcm.formats.topology import CellKind, Topology
from vcm.models.inference import DEFAULT_CHUNK, make_session, run_chunked
from vcm.models.normalisation import SCHEMES, Normalisation

MAGIC = b"VCMM"
FORMAT_VERSION = 1
FLAG_DECODER_ONLY = 1
FLAG_FLOAT16 = 2
_HEAD = struct.Struct("<4sHHII")
_ENTRY = struct.Struct("<24sQQ32s")
_ALIGN = 8

#: Sections every bundle has; the others are optional.
REQUIRED = ("meta", "decoder", "template", "cells")
#: Sections a decoder-only bundle drops (not needed to turn latents into meshes).
ENCODER_ONLY = ("encoder", "hierarchy")


# --------------------------------------------------------------------------- container
def pack_sections(sections: Mapping[str, bytes], flags: int = 0) -> bytes:
    """Serialise named sections into the container layout (order preserved)."""
    names = list(sections)
    table_end = _HEAD.size + _ENTRY.size * len(names)
    offset = -(-table_end // _ALIGN) * _ALIGN
    entries, chunks = [], []
    for name in names:
        raw = name.encode("ascii")
        if not raw or len(raw) > 24:
            raise ValueError(f"section name {name!r} must be 1..24 ASCII bytes")
        data = bytes(sections[name])
        entries.append(_ENTRY.pack(raw, offset, len(data), hashlib.sha256(data).digest()))
        pad = -len(data) % _ALIGN
        chunks.append(data + b"\0" * pad)
        offset += len(data) + pad
    table = b"".join(entries)
    head = struct.pack("<4sHHI", MAGIC, FORMAT_VERSION, flags, len(names))
    crc = zlib.crc32(head + table)
    out = head + struct.pack("<I", crc) + table
    out += b"\0" * (-len(out) % _ALIGN)
    return out + b"".join(chunks)


def unpack_sections(data: bytes, path: str | os.PathLike[str] | None = None
                    ) -> tuple[int, int, dict[str, bytes]]:
    """Parse and verify a container: ``(version, flags, {name: bytes})``.

    Raises:
        StreamError: bad magic, a format version newer than this reader, a damaged header or
            section (checksum), a truncated file.
    """
    where = "<bytes>" if path is None else path
    if len(data) < _HEAD.size:
        raise StreamError("not a vcm model bundle (file too short)", where)
    magic, version, flags, n, crc = _HEAD.unpack_from(data, 0)
    if magic != MAGIC:
        raise StreamError(f"not a vcm model bundle (magic {magic!r}, expected {MAGIC!r})", where)
    if version > FORMAT_VERSION:
        raise StreamError(f"model bundle format version {version} is newer than this vcm "
                          f"supports ({FORMAT_VERSION}); upgrade vcm", where)
    if version < 1:
        raise StreamError(f"invalid model bundle format version {version}", where)
    table_end = _HEAD.size + _ENTRY.size * n
    if len(data) < table_end:
        raise StreamError("model bundle is truncated (section table)", where)
    if zlib.crc32(data[:12] + data[_HEAD.size:table_end]) != crc:
        raise StreamError("model bundle header is damaged (CRC mismatch)", where)
    sections: dict[str, bytes] = {}
    for i in range(n):
        raw, off, length, digest = _ENTRY.unpack_from(data, _HEAD.size + i * _ENTRY.size)
        name = raw.rstrip(b"\0").decode("ascii", "replace")
        if off + length > len(data):
            raise StreamError(f"model bundle is truncated (section {name!r})", where)
        body = data[off:off + length]
        if hashlib.sha256(body).digest() != digest:
            raise StreamError(f"model bundle section {name!r} is damaged (SHA-256 mismatch)",
                              where)
        if name in sections:
            raise StreamError(f"model bundle has a duplicate section {name!r}", where)
        sections[name] = body
    missing = [s for s in REQUIRED if s not in sections]
    if missing:
        raise StreamError(f"model bundle lacks section(s) {', '.join(missing)}", where)
    return version, flags, sections


def _arr(data: bytes, dtype: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype)
    return a.reshape(shape) if shape is not None else a


def onnx_float16(model: bytes, min_elements: int = 256) -> bytes:
    """Store the large float32 initializers of an ONNX model as float16 and its int64 index
    tables as int32 (halves the file).

    Each converted initializer gets a ``Cast`` back to its type, which onnxruntime folds when the
    session is created, so inference still runs in float32 on the rounded weights. Needs the
    ``onnx`` package (a training-time dependency), not torch.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m = onnx.load_from_string(model)
    g = m.graph
    casts, keep = [], []
    for init in g.initializer:
        big = int(np.prod(init.dims)) >= min_elements
        if init.data_type == TensorProto.FLOAT and big:
            arr = numpy_helper.to_array(init).astype(np.float16)
            to = TensorProto.FLOAT
        elif init.data_type == TensorProto.INT64 and big:
            # Neighbour tables: int32 is exact for any mesh vertex count.
            arr = numpy_helper.to_array(init)
            if arr.size and (arr.min() < -2**31 or arr.max() >= 2**31):
                keep.append(init)
                continue
            arr = arr.astype(np.int32)
            to = TensorProto.INT64
        else:
            keep.append(init)
            continue
        h = numpy_helper.from_array(arr, init.name + "__small")
        keep.append(h)
        casts.append(helper.make_node("Cast", [h.name], [init.name], to=to,
                                      name=init.name + "__cast"))
    del g.initializer[:]
    g.initializer.extend(keep)
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(casts + nodes)
    return m.SerializeToString()


# --------------------------------------------------------------------------- the bundle
class ModelBundle:
    """A trained autoencoder for one mesh topology, runnable with onnxruntime only.

    Build one with :meth:`create` (training does) or :meth:`load` / :meth:`from_bytes`.
    Latents are ``[T, L, C]`` float32; ``L = n_latent_vertices + 1`` when the bundle carries the
    per-frame centroid/rotation in a trailing global row (``has_global_row``), else
    ``n_latent_vertices``. ``threads`` (onnxruntime intra-op threads, default: all cores) and
    ``chunk`` (frames per call, default 64) may be set before the first encode/decode.
    """

    def __init__(self, sections: Mapping[str, bytes], flags: int = 0,
                 path: str | os.PathLike[str] | None = None, data: bytes | None = None) -> None:
        self._sections = dict(sections)
        self._flags = int(flags)
        self.path = None if path is None else os.fspath(path)
        where = self.path or "<bytes>"
        try:
            self.metadata: dict[str, Any] = json.loads(self._sections["meta"].decode("utf-8"))
            topo = self.metadata["topology"]
            kind = CellKind(topo["kind"])
            cells = _arr(self._sections["cells"], "int32")
            sizes = _arr(self._sections["sizes"], "int32") if "sizes" in self._sections else None
            self.topology = Topology(int(topo["n_vertices"]), kind, cells, sizes)
            v = self.topology.n_vertices
            self.template = _arr(self._sections["template"], "float32", (v, 3))
            lat = self.metadata["latent"]
            self.n_latent_vertices = int(lat["n_latent_vertices"])
            self.latent_channels = int(lat["channels"])
            self.has_global_row = bool(lat["global_row"])
            self.latent_vertices = (_arr(self._sections["latent_vertices"], "int64")
                                    if "latent_vertices" in self._sections
                                    else np.asarray(lat.get("vertices", []), np.int64))
            names = lat.get("names")
            if names is not None and (
                    not isinstance(names, list) or len(names) != self.n_latent_vertices
                    or not all(n is None or isinstance(n, str) for n in names)):
                raise ValueError("latent.names must list one name (or null) per latent vertex")
            #: Optional user-given name of each latent row (``None`` where unnamed).
            self.latent_names: list[str | None] = (list(names) if names is not None
                                                   else [None] * self.n_latent_vertices)
            norm = self.metadata["normalisation"]
            if norm["scheme"] not in SCHEMES:
                raise ValueError(f"unknown normalisation {norm['scheme']!r}")
            self.normalisation = Normalisation(norm["scheme"], self.template.astype(np.float64),
                                               float(norm["scale"]),
                                               np.asarray(norm["centroid_mean"], np.float64))
            if self.has_global_row != self.normalisation.has_global_row or (
                    self.latent_channels < self.normalisation.global_values):
                raise ValueError("latent layout does not fit the normalisation")
        except (KeyError, ValueError, TypeError, UnicodeDecodeError) as exc:
            raise StreamError(f"model bundle metadata is invalid ({exc})", where) from exc
        if self.topology.hash() != self.metadata["topology"].get("hash", self.topology.hash()):
            raise StreamError("model bundle topology does not match its recorded hash", where)
        self._data = data
        self._enc = None
        self._dec = None
        self.threads: int | None = None
        self.chunk = DEFAULT_CHUNK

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
            "format_version": FORMAT_VERSION,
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
        try:
            with open(path, "rb") as f:
                data = f.read()
        except OSError as exc:
            raise InputError(f"cannot read model bundle ({exc.strerror})", path) from exc
        return cls.from_bytes(data, path)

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

    decoder_bytes = decoder_only_bytes  # the name docs/architecture.md uses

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
        with np.load(io.BytesIO(self._sections["hierarchy"]), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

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
                self._enc = make_session(self._sections["encoder"], self.threads)
            return self._enc
        if self._dec is None:
            self._dec = make_session(self._sections["decoder"], self.threads)
        return self._dec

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
            z = run_chunked(sess, x, self.chunk)
            out[s:s + len(x), :self.n_latent_vertices] = z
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
        for s in range(0, latents.shape[0], self.chunk):
            z = latents[s:s + self.chunk]
            y = run_chunked(sess, np.ascontiguousarray(z[:, :self.n_latent_vertices]), self.chunk)
            out[s:s + len(z)] = self.denormalise(y, z)
        return out

    def __repr__(self) -> str:
        kind = "decoder-only " if self.decoder_only else ""
        return (f"ModelBundle({kind}{self.n_vertices} vertices, latent {self.latent_shape}, "
                f"{self.metadata['weights_dtype']}, {len(self.to_bytes())} bytes)")
