"""Batch archival of mesh-sequence caches: a model per topology only where it pays, one
verified stream per cache.

This is the application layer behind ``vcm archive``: it composes :mod:`vcm.formats` (reading
caches) and the pipeline layer (:mod:`vcm.pipeline`: compression and model loading;
:mod:`vcm.model_choice`: whether a topology gets no model, PCA or an autoencoder, by the
estimated total of streams + model), and keeps a manifest so that a rerun only does what
is missing. It imports neither :mod:`vcm.models` nor :mod:`vcm.codec`. Guarantees, in order of
importance:

- **nothing is lost**: sources are only read; a stream is recorded in the manifest only after
  it was decoded again and every coordinate compared with the source (within the bound), and
  it replaces an older stream only then; the manifest is merged with what is on disk before
  every write, and one run at a time holds the folder (``.lock``, ``fcntl.flock``);
- **bounded error**: every stream is error-bounded (``max_error``, or a share of each cache's
  bounding-box diagonal), so the archive is usable whatever the model's quality;
- **restartable**: the manifest is rewritten (atomically) after every cache, a cache whose
  source is unchanged (same size and modification time) and whose stream is in place is
  skipped, and a model trained by a run that died (even ``kill -9``) is reused;
- **one bad cache does not stop the batch**: its error (a reader that calls ``sys.exit``
  included) is recorded in the manifest's ``failed`` and the others go on.

- **never larger than plain streams by choice**: a model is stored only when the estimate says
  it makes the topology's total smaller than self-contained model-free streams.

The work is split into tasks (:mod:`vcm.archive.tasks`: open a source, choose the model of a
new topology, compress + verify one cache) that run in this process or on a dask.distributed
cluster (:mod:`vcm.archive.dask_pool`); only this process writes the manifest.

Layout of an archive directory (``manifest.json`` is specified in docs/format-archive.md)::

    ARCHIVE/manifest.json
    ARCHIVE/.lock                           held by the run working on the archive
    ARCHIVE/models/<model hash[:16]>.vcmm   one per topology where a model pays
    ARCHIVE/<name>.vcm                      one per cache
"""

from vcm.archive.batch import (
    DEFAULT_MAX_ERROR_PERCENT,
    GENERIC_STEMS,
    ArchiveResult,
    archive,
    archive_name,
)
from vcm.archive.manifest import (
    MANIFEST,
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    ArchiveEntry,
    FailedEntry,
    archive_lock,
    load_manifest,
    source_signature,
)
from vcm.archive.tasks import CHUNK
from vcm.model_choice import MODEL_KINDS, TRAIN_BYTES_CAP

__all__ = [
    "CHUNK", "DEFAULT_MAX_ERROR_PERCENT", "GENERIC_STEMS", "MANIFEST", "MODEL_KINDS",
    "MANIFEST_FORMAT", "MANIFEST_VERSION", "TRAIN_BYTES_CAP", "ArchiveEntry", "ArchiveResult",
    "FailedEntry", "archive", "archive_lock", "archive_name", "load_manifest",
    "source_signature",
]
