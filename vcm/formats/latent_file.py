"""Latent-code files: one model's per-frame latents in a NumPy ``.npz`` (spec: docs/format.md §4).

``vcm encode`` writes them and ``vcm decode`` reads them, so latent codes can be edited,
blended or generated with numpy (or anything that reads ``.npy``) between the two. A file is
tied to the decoder that can read it by ``model_hash`` (the bundle's decoder hash, the same
value a ``.vcm`` stream records), so decoding with another model is refused instead of
producing garbage.

Keys:

===================  ======================================================================
``format``           0-d str ``"vcm-latents"``
``version``          0-d int64, 1
``latents``          float32 ``[T, R, C]``: row ``i < L`` belongs to latent vertex
                     ``latent_vertices[i]``; with ``global_row`` the last row is the frame's
                     centroid and rotation
``latent_vertices``  int64 ``[L]`` mesh vertex of each latent row
``global_row``       0-d bool
``model_hash``       0-d str, 64 hex digits
``frame_names``      str ``[T]`` (optional) where each frame came from
===================  ======================================================================

Reading is :mod:`vcm.formats.safe_npy`'s: no pickles, each member's header checked against the
bytes that follow it, members inflated within :data:`MAX_LATENT_BYTES` in all.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vcm.errors import InputError
from vcm.formats.atomic import atomic_write
from vcm.formats.safe_npy import ZIP_ERRORS, NpyError, read_npy, read_npz

__all__ = ["LATENT_FORMAT", "LATENT_VERSION", "LatentFile", "is_latent_file", "read_latents",
           "write_latents"]

LATENT_FORMAT = "vcm-latents"
LATENT_VERSION = 1
_REQUIRED = ("format", "version", "latents", "latent_vertices", "global_row", "model_hash")
#: Cap on a latent file and on its members once inflated (2 GiB: 50 million float32 codes, about
#: 700,000 frames of a 9-channel, 80-row latent).
MAX_LATENT_BYTES = 2 << 30
#: Members a latent file may hold (seven are defined).
MAX_MEMBERS = 16
#: The ``format`` member is a short string: a larger one is not a latent file.
_MAX_FORMAT_MEMBER = 1024


@dataclass
class LatentFile:
    """Contents of a latent-code file (see the module docstring for the meaning of each field)."""

    latents: np.ndarray
    latent_vertices: np.ndarray
    global_row: bool
    model_hash: str
    frame_names: list[str] | None = None

    @property
    def n_frames(self) -> int:
        return int(self.latents.shape[0])

    def info(self) -> dict[str, object]:
        """Summary for ``vcm info``."""
        return {"kind": "vcm latent codes", "frames": self.n_frames,
                "rows": int(self.latents.shape[1]), "channels": int(self.latents.shape[2]),
                "latent_vertices": self.latent_vertices.tolist(), "global_row": self.global_row,
                "model_hash": self.model_hash}


def is_latent_file(path: str | os.PathLike[str]) -> bool:
    """True when ``path`` is an ``.npz`` whose ``format`` member says ``vcm-latents`` (only that
    small member is read)."""
    try:
        with zipfile.ZipFile(path) as z:
            info = z.getinfo("format.npy")
            if info.file_size > _MAX_FORMAT_MEMBER:
                return False
            with z.open(info) as f:
                raw = f.read(_MAX_FORMAT_MEMBER + 1)
        return str(read_npy(raw[:_MAX_FORMAT_MEMBER])) == LATENT_FORMAT
    except (KeyError, NpyError, *ZIP_ERRORS):
        return False


def write_latents(path: str | os.PathLike[str], latents: np.ndarray,
                  latent_vertices: Sequence[int] | np.ndarray, global_row: bool, model_hash: str,
                  frame_names: Sequence[str] | None = None) -> None:
    """Write a latent-code file atomically (nothing is left behind on failure)."""
    z = np.ascontiguousarray(latents, np.float32)
    lv = np.asarray(latent_vertices, np.int64).reshape(-1)
    if z.ndim != 3 or z.shape[1] != lv.size + int(bool(global_row)):
        raise ValueError(f"latents {z.shape} do not fit {lv.size} latent vertices"
                         + (" + a global row" if global_row else ""))
    arrays = {"format": np.asarray(LATENT_FORMAT), "version": np.asarray(LATENT_VERSION, np.int64),
              "latents": z, "latent_vertices": lv, "global_row": np.asarray(bool(global_row)),
              "model_hash": np.asarray(str(model_hash))}
    if frame_names is not None:
        if len(frame_names) != z.shape[0]:
            raise ValueError(f"{len(frame_names)} frame names for {z.shape[0]} frames")
        arrays["frame_names"] = np.asarray([str(n) for n in frame_names])
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with atomic_write(path) as f:
        f.write(buf.getvalue())


def read_latents(path: str | os.PathLike[str]) -> LatentFile:
    """Read and validate a latent-code file; any problem is an :class:`InputError` naming it."""
    if not os.path.isfile(path):
        raise InputError("file not found", path)
    try:
        if os.path.getsize(path) > MAX_LATENT_BYTES:
            raise InputError(f"larger than the {MAX_LATENT_BYTES >> 30} GiB cap on latent files", path)
        with open(path, "rb") as f:
            d = read_npz(f.read(), MAX_LATENT_BYTES, MAX_MEMBERS)
        missing = [k for k in _REQUIRED if k not in d]
        if "format" in d and str(d["format"]) != LATENT_FORMAT:
            raise InputError(f"not a vcm latent file (format {str(d['format'])[:40]!r})", path)
        if missing:
            raise InputError("not a vcm latent file (missing " + ", ".join(missing) + ")", path)
        version = int(d["version"])
        if version != LATENT_VERSION:
            raise InputError(f"latent file version {version} is not supported (this vcm "
                             f"reads version {LATENT_VERSION})", path)
        z = np.asarray(d["latents"], np.float32)
        lv = np.asarray(d["latent_vertices"], np.int64).reshape(-1)
        global_row = bool(d["global_row"])
        model_hash = str(d["model_hash"])
        names = [str(n) for n in d["frame_names"].reshape(-1)] if "frame_names" in d else None
    except InputError:
        raise
    except (OSError, ValueError, TypeError) as exc:  # NpyError is a ValueError
        raise InputError(f"cannot read latent file ({exc})", path) from None
    if z.ndim != 3 or z.shape[1] != lv.size + int(global_row):
        raise InputError(f"latents have shape {z.shape}, expected [T, {lv.size + global_row}, C]",
                         path)
    if not np.isfinite(z).all():
        bad = int(np.nonzero(~np.isfinite(z).reshape(len(z), -1).all(axis=1))[0][0])
        raise InputError(f"latents of frame {bad} contain NaN or Inf", path)
    if names is not None and len(names) != len(z):
        raise InputError(f"{len(names)} frame names for {len(z)} frames", path)
    return LatentFile(z, lv, global_row, model_hash, names)
