"""The one model loader: a ``.vcmm`` file (or its bytes) of any kind, the autoencoder
(:class:`~vcm.models.bundle.ModelBundle`), PCA (:class:`~vcm.models.pca_bundle.PCABundle`) or
piecewise-rigid (:class:`~vcm.models.prigid_bundle.PiecewiseRigidBundle`), told apart by the
``kind`` of its ``meta`` section; the file is read and checked once.

``vcm.pipeline.load_model`` re-exports :func:`load_model`; torch is never imported.
"""

from __future__ import annotations

import json
import os

from vcm.errors import StreamError
from vcm.models.bundle import ModelBundle
from vcm.models.container import MAX_META_BYTES, REQUIRED, read_bundle_file, unpack_sections
from vcm.models.pca_bundle import KIND as PCA_KIND
from vcm.models.pca_bundle import REQUIRED as PCA_REQUIRED
from vcm.models.pca_bundle import PCABundle
from vcm.models.prigid_bundle import CONTAINER_VERSION as PRIGID_VERSION
from vcm.models.prigid_bundle import KIND as PRIGID_KIND
from vcm.models.prigid_bundle import REQUIRED as PRIGID_REQUIRED
from vcm.models.prigid_bundle import PiecewiseRigidBundle

__all__ = ["Model", "load_model", "model_kind"]

#: What :func:`load_model` returns.
Model = ModelBundle | PCABundle | PiecewiseRigidBundle

_REQUIRED = {PCA_KIND: PCA_REQUIRED, PRIGID_KIND: PRIGID_REQUIRED, "ae": REQUIRED}
_WHAT = {PCA_KIND: "PCA model bundle", PRIGID_KIND: "piecewise-rigid model bundle", "ae": "model bundle"}


def model_kind(meta: bytes) -> str:
    """``"pca"``, ``"piecewise-rigid"`` or ``"ae"`` from a bundle's ``meta`` section
    (autoencoder bundles, the first kind, record no ``kind``; anything unparsable is left for
    the kind's own parser to refuse)."""
    try:
        kind = json.loads(meta[:MAX_META_BYTES].decode("utf-8")).get("kind")
    except (ValueError, UnicodeDecodeError, AttributeError):
        kind = None
    return kind if kind in (PCA_KIND, PRIGID_KIND) else "ae"


def load_model(source: str | os.PathLike[str] | bytes, path: str | None = None) -> Model:
    """A ``.vcmm`` model of any kind from a path or from bytes (``path`` then names it in errors).

    Raises:
        InputError: the file cannot be read or exceeds the size cap.
        StreamError: not a bundle, damaged, a newer format, or missing sections of its kind.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        data, where = bytes(source), path or "<bytes>"
    else:
        data, where = read_bundle_file(source), os.fspath(source)
    version, flags, sections = unpack_sections(data, where, required=("meta",))
    kind = model_kind(sections["meta"])
    missing = [name for name in _REQUIRED[kind] if name not in sections]
    if missing:
        raise StreamError(f"{_WHAT[kind]} lacks section(s) {', '.join(missing)}", where)
    # Container version 2 exists for the piecewise-rigid kind alone (docs/format-bundle.md §4).
    if (version == PRIGID_VERSION) != (kind == PRIGID_KIND):
        raise StreamError(f"{_WHAT[kind]} in a container of format version {version}", where)
    if kind == PCA_KIND:
        return PCABundle.from_sections(sections, where)
    if kind == PRIGID_KIND:
        return PiecewiseRigidBundle.from_sections(sections, where, flags)
    return ModelBundle(sections, flags, path=where, data=data)
