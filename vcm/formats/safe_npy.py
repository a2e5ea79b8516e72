"""One reader of NumPy ``.npy`` / ``.npz`` bytes for untrusted files: no pickles, and no
allocation sized by a header before the header is checked against the bytes that follow it.

Used by the model bundle (its ``hierarchy`` section), the training checkpoint and the NPZ
sequence reader's header checks. Errors are :class:`NpyError` (a ``ValueError``) with a short
reason; callers turn them into an error naming their file.
"""

from __future__ import annotations

import io
import math
import struct
import tokenize
import zipfile
import zlib
from collections.abc import Collection
from typing import BinaryIO

import numpy as np

__all__ = ["NPY_VERSIONS", "NpyError", "NpyHeader", "read_npy", "read_npy_header", "read_npz"]

#: ``.npy`` format versions understood (3.0 differs from 2.0 only in the header's encoding).
NPY_VERSIONS = ((1, 0), (2, 0), (3, 0))

#: What zipfile / zlib raise on a damaged archive (unknown method: NotImplementedError,
#: encrypted member: RuntimeError).
ZIP_ERRORS = (zipfile.BadZipFile, OSError, EOFError, zlib.error, NotImplementedError, RuntimeError)


class NpyError(ValueError):
    """A ``.npy`` member that this reader refuses (malformed, a pickle, sizes that disagree)."""


class NpyHeader:
    """A checked ``.npy`` header: ``shape``, ``dtype``, ``fortran`` order, ``header_bytes``
    (offset of the array data) and ``data_bytes`` (what the shape and dtype need)."""

    __slots__ = ("shape", "dtype", "fortran", "header_bytes", "data_bytes")

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype, fortran: bool, header_bytes: int) -> None:
        self.shape = shape
        self.dtype = dtype
        self.fortran = fortran
        self.header_bytes = header_bytes
        # Python ints: a hostile shape cannot overflow the product.
        self.data_bytes = math.prod(shape) * dtype.itemsize


def read_npy_header(f: BinaryIO, dtypes: Collection[str] | None = None) -> NpyHeader:
    """Parse and check the header at the start of ``f`` (left just past it).

    Refuses unknown versions, malformed headers, object dtypes (pickles), negative dimensions
    and, when ``dtypes`` is given, any dtype whose ``dtype.str`` is not in it.
    """
    start = f.tell()
    try:
        version = np.lib.format.read_magic(f)
    except ValueError as exc:
        raise NpyError(f"not a .npy array ({exc})") from None
    if version not in NPY_VERSIONS:
        raise NpyError(f"unsupported .npy version {version[0]}.{version[1]}")
    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
            else np.lib.format.read_array_header_2_0)
    try:
        shape, fortran, dtype = read(f)
    except (ValueError, OSError, SyntaxError, tokenize.TokenError, TypeError) as exc:
        raise NpyError(f"malformed .npy header ({type(exc).__name__})") from None
    if dtype.hasobject:
        raise NpyError("object dtype (Python objects: a pickle); vcm never unpickles")
    if dtypes is not None and dtype.str not in dtypes:
        raise NpyError(f"unsupported dtype {dtype}")
    if any(int(s) < 0 for s in shape):
        raise NpyError(f"negative shape {list(shape)}")
    return NpyHeader(tuple(int(s) for s in shape), dtype, bool(fortran), f.tell() - start)


def read_npy(data: bytes, dtypes: Collection[str] | None = None, allow_fortran: bool = True) -> np.ndarray:
    """The array held by ``.npy`` bytes ``data`` (a copy), refused unless the header's shape and
    dtype account for exactly the bytes after it."""
    f = io.BytesIO(data)
    head = read_npy_header(f, dtypes)
    if head.fortran and not allow_fortran:
        raise NpyError("Fortran-ordered arrays are not accepted here")
    body = memoryview(data)[head.header_bytes:]
    if head.data_bytes != len(body):
        raise NpyError(f"truncated or oversized: shape {list(head.shape)} {head.dtype} needs "
                       f"{head.data_bytes} bytes, the member holds {len(body)}")
    arr = np.frombuffer(body, head.dtype)
    order = "F" if head.fortran else "C"
    return arr.reshape(head.shape, order=order).copy(order="K")


def read_npz(data: bytes, max_bytes: int, max_members: int,
             dtypes: Collection[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays of NPZ ``data``: at most ``max_members`` ``.npy`` members holding at most
    ``max_bytes`` once decompressed (each member is inflated with that limit, whatever its zip
    header says), each checked by :func:`read_npy`.

    Raises :class:`NpyError` (also for a damaged zip archive).
    """
    out: dict[str, np.ndarray] = {}
    left = max_bytes
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            infos = z.infolist()
            if len(infos) > max_members:
                raise NpyError(f"{len(infos)} members (cap {max_members})")
            for info in infos:
                if not info.filename.endswith(".npy") or info.file_size > left:
                    raise NpyError(f"member {info.filename[:40]!r} is not a .npy within the "
                                   f"{max_bytes}-byte cap")
                with z.open(info) as f:
                    raw = f.read(left + 1)
                if len(raw) > left:
                    raise NpyError(f"members exceed the {max_bytes}-byte cap")
                left -= len(raw)
                try:
                    out[info.filename[:-4]] = read_npy(raw, dtypes)
                except NpyError as exc:
                    raise NpyError(f"member {info.filename[:40]!r}: {exc}") from None
    except NpyError:
        raise
    except (*ZIP_ERRORS, ValueError, struct.error, OverflowError) as exc:  # zipfile's own, on damage
        raise NpyError(f"damaged archive ({type(exc).__name__}: {exc})") from None
    return out
