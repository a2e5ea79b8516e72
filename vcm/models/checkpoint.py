"""Training checkpoints without pickle: a ZIP of raw ``.npy`` arrays plus one JSON document.

A checkpoint is untrusted input (``vcm train --resume`` takes any path), and unpickling runs
arbitrary code, so neither ``torch.load`` nor ``np.load(allow_pickle=True)`` ever sees one.

Layout (docs/models.md, "Training checkpoints"): an uncompressed (``ZIP_STORED``) ZIP archive
whose first member is ``checkpoint.json``; every other member is ``arrays/<n>.npy`` (NumPy
``.npy`` format 1.0/2.0, C order, one of :data:`DTYPES`). The JSON holds ``format`` (=
:data:`FORMAT`), ``version`` (= :data:`VERSION`) and ``state``: a JSON tree in which an array
is ``{"$array": "<n>"}`` (``"$tensor"`` when it was a torch tensor), a tuple is
``{"$tuple": [...]}`` and a dict with integer keys is ``{"$intdict": {"<k>": ...}}``.

Reading refuses, with one :class:`~vcm.errors.InputError` line and before any array is built:
anything that is not such a ZIP (a pickle, ``torch.save`` output), compressed or unexpected
members, unknown versions, object or unlisted dtypes, and ``.npy`` headers whose shape does not
match the member's byte count (so nothing is allocated from a header's claim).

Torch-free: the trainer converts tensors on both sides (``to_numpy``/``from_numpy`` hooks).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np

from vcm.errors import InputError
from vcm.formats.safe_npy import NpyError, read_npy

FORMAT = "vcm-train-checkpoint"
VERSION = 2
META = "checkpoint.json"
#: Array dtypes a checkpoint may hold (never object: those need pickle).
DTYPES = frozenset({"<f4", "<f8", "<f2", "<i8", "<i4", "|u1", "|b1", "|i1"})
#: Largest JSON document accepted (the state tree is a few hundred kB at most).
MAX_META_BYTES = 64 << 20

_PICKLE_HINT = ("a pickle-based checkpoint (older vcm or torch.save); refused because "
                "unpickling can run code; restart training without --resume")


def save(path: str | os.PathLike[str], state: Any,
         to_numpy: Callable[[Any], np.ndarray | None]) -> bytes:
    """Serialise ``state`` (dicts, lists, tuples, scalars, arrays) into checkpoint bytes.

    ``to_numpy(obj)`` returns an array for a tensor-like ``obj`` (tagged ``$tensor``) or
    ``None``. ``path`` is unused except for error messages; the caller writes the bytes
    (atomically)."""
    arrays: list[np.ndarray] = []

    def enc(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            arrays.append(np.array(obj, order="C", copy=True))
            return {"$array": str(len(arrays) - 1)}
        arr = to_numpy(obj)
        if arr is not None:
            arrays.append(np.array(arr, order="C", copy=True))
            return {"$tensor": str(len(arrays) - 1)}
        if isinstance(obj, dict):
            if all(isinstance(k, str) for k in obj):
                return {k: enc(v) for k, v in obj.items()}
            if all(isinstance(k, int) for k in obj):
                return {"$intdict": {str(k): enc(v) for k, v in obj.items()}}
            raise TypeError(f"{path}: checkpoint dict keys must be all str or all int")
        if isinstance(obj, tuple):
            return {"$tuple": [enc(v) for v in obj]}
        if isinstance(obj, list):
            return [enc(v) for v in obj]
        if isinstance(obj, (np.integer, np.floating, np.bool_)):
            return obj.item()
        if obj is None or isinstance(obj, (bool, int, float, str)):
            return obj
        raise TypeError(f"{path}: cannot store {type(obj).__name__} in a checkpoint")

    tree = enc(state)
    for a in arrays:
        if a.dtype.str not in DTYPES:
            raise TypeError(f"{path}: cannot store dtype {a.dtype} in a checkpoint")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(META, json.dumps({"format": FORMAT, "version": VERSION, "state": tree}))
        for i, a in enumerate(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, a, allow_pickle=False)
            zf.writestr(f"arrays/{i}.npy", member.getvalue())
    return buf.getvalue()


def _read_npy(data: bytes, path: str, name: str) -> np.ndarray:
    """One checkpoint array (:func:`vcm.formats.safe_npy.read_npy`: C order, the dtypes
    :data:`DTYPES`), an ``InputError`` naming the checkpoint and the member otherwise."""
    try:
        return read_npy(data, DTYPES, allow_fortran=False)
    except NpyError as exc:
        raise InputError(f"bad checkpoint array {name} ({exc})", path) from None


def load(path: str | os.PathLike[str], from_numpy: Callable[[np.ndarray], Any]) -> Any:
    """Read a checkpoint written by :func:`save`; ``from_numpy`` rebuilds ``$tensor`` arrays.

    Raises :class:`~vcm.errors.InputError` (one line, naming ``path``) on anything else."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(4)
            if head[:1] == b"\x80":
                raise InputError(_PICKLE_HINT, p)
            if head != b"PK\x03\x04":
                raise InputError("not a vcm training checkpoint", p)
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(0)
            try:
                zf = zipfile.ZipFile(fh)
            except zipfile.BadZipFile as exc:
                raise InputError(f"not a vcm training checkpoint ({exc})", p) from None
            with zf:
                infos = zf.infolist()
                names = [i.filename for i in infos]
                if any(n.endswith(".pkl") for n in names):
                    raise InputError(_PICKLE_HINT, p)
                if not infos or names[0] != META or len(set(names)) != len(names):
                    raise InputError("not a vcm training checkpoint", p)
                for info in infos:
                    if info.compress_type != zipfile.ZIP_STORED or info.file_size > size:
                        raise InputError(f"unexpected checkpoint member {info.filename}", p)
                if infos[0].file_size > MAX_META_BYTES:
                    raise InputError("checkpoint metadata too large", p)
                try:
                    meta = json.loads(zf.read(META))
                except (ValueError, UnicodeDecodeError, RecursionError) as exc:
                    raise InputError(f"bad checkpoint metadata ({exc})", p) from None
                if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                    raise InputError("not a vcm training checkpoint", p)
                if meta.get("version") != VERSION:
                    raise InputError(f"unsupported checkpoint version {meta.get('version')!r}",
                                     p)
                wanted = {f"arrays/{i}.npy" for i in range(len(names) - 1)}
                if set(names[1:]) != wanted:
                    raise InputError("unexpected checkpoint members", p)
                arrays = {n[len("arrays/"):-len(".npy")]: _read_npy(zf.read(n), p, n)
                          for n in names[1:]}
    except OSError as exc:
        raise InputError(f"cannot read training checkpoint ({exc.strerror or exc})", p) from None
    except zipfile.BadZipFile as exc:
        raise InputError(f"corrupt training checkpoint ({exc})", p) from None

    def dec(obj: Any) -> Any:
        if isinstance(obj, list):
            return [dec(v) for v in obj]
        if not isinstance(obj, dict):
            return obj
        if len(obj) == 1:
            (k, v), = obj.items()
            if k in ("$array", "$tensor"):
                if not isinstance(v, str) or v not in arrays:
                    raise InputError(f"checkpoint refers to a missing array {v!r}", p)
                return arrays[v] if k == "$array" else from_numpy(arrays[v])
            if k == "$tuple" and isinstance(v, list):
                return tuple(dec(x) for x in v)
            if k == "$intdict" and isinstance(v, dict):
                try:
                    return {int(kk): dec(vv) for kk, vv in v.items()}
                except ValueError:
                    raise InputError("bad checkpoint metadata (integer key)", p) from None
        return {k: dec(v) for k, v in obj.items()}

    try:
        return dec(meta.get("state"))
    except RecursionError:
        raise InputError("bad checkpoint metadata (nested too deeply)", p) from None
