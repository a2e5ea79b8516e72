"""Running a batch's tasks on a dask.distributed cluster (``vcm archive --scheduler/--workers``).

Imported only when one of those options is given, so the in-process path never imports Dask.
The client (this process) submits the tasks and writes the manifest; workers only write
their own stream and model files. A task whose worker dies is run once more elsewhere (the
scheduler's ``allowed-failures``, 1 on the cluster ``--workers`` starts) and then recorded as
failed; ``retries=1`` does the same for an exception raised outside the task's own handling.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from vcm.archive.tasks import failure_reason, probe_worker
from vcm.errors import VcmError

#: Dask runs higher priorities first: training is the long pole, so it starts first.
_PRIORITY = {"inspect": 20, "choose": 10, "compress": 0}
#: How long to wait for a scheduler to answer and to have at least one worker.
CONNECT_TIMEOUT = 60


def worker_threads(workers: int) -> int:
    """Threads each of ``workers`` local worker processes trains with: the cores shared out
    between them, within the ``OMP_NUM_THREADS`` limit set for this process if any."""
    threads = max(1, (os.cpu_count() or 1) // workers)
    if os.environ.get("OMP_NUM_THREADS", "").isdigit():
        threads = max(1, min(threads, int(os.environ["OMP_NUM_THREADS"])))
    return threads


def _dask():
    try:
        import dask
        import distributed
    except ImportError:
        raise VcmError("--scheduler and --workers need dask.distributed (pip install "
                       "'vcm[dask]')") from None
    return dask, distributed


class DaskPool:
    """A :class:`~vcm.archive.pools.Pool` on a running cluster (``scheduler``, an address such
    as ``tcp://host:8786``) or on a ``LocalCluster`` of ``workers`` processes it starts."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None,
                 log: Callable[[str], None] = lambda msg: None) -> None:
        dask, distributed = _dask()
        self.log = log
        self.cluster = None
        #: torch threads per worker for training (None: the worker's own setting).
        self.torch_threads: int | None = None
        if workers is not None:
            self.torch_threads = worker_threads(workers)
            environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
            environ.update({k: self.torch_threads for k in
                            ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")})
            with dask.config.set({"distributed.scheduler.allowed-failures": 1,
                                  "distributed.nanny.pre-spawn-environ": environ}):
                self.cluster = distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True,
                    dashboard_address=None)
            self.client = distributed.Client(self.cluster)
            where = f"a local cluster of {workers} worker process(es)"
        else:
            try:
                self.client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError, ValueError) as err:
                msg = str(err).splitlines()[0] if str(err) else type(err).__name__
                raise VcmError(f"cannot reach the Dask scheduler at {scheduler}: {msg}") from None
            try:
                self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
            except TimeoutError:
                self.client.close()
                raise VcmError(f"the Dask scheduler at {scheduler} has no workers (waited "
                               f"{CONNECT_TIMEOUT} s)") from None
            where = f"the Dask cluster at {scheduler}"
        workers_info = self.client.scheduler_info(n_workers=-1).get("workers", {})
        # Ask for a GPU for training only where some worker advertises one (--resources GPU=1):
        # a resource nobody has would leave the task waiting for ever.
        self.gpu = any((w.get("resources") or {}).get("GPU") for w in workers_info.values())
        log(f"running on {where}: {len(workers_info)} worker(s)"
            + (", training on the GPU workers" if self.gpu else ""))
        self._ac = distributed.as_completed()
        self._tags: dict[str, Any] = {}
        self._killed = distributed.KilledWorker

    def probe(self, paths: Sequence[str], directory: str) -> None:
        """Check that every worker reads ``paths`` and sees and writes ``directory``; raise a
        :class:`VcmError` saying which cannot."""
        token = uuid.uuid4().hex
        token_file = f".probe-{token[:12]}"
        token_path = os.path.join(directory, token_file)
        with open(token_path, "w") as f:
            f.write(token)
        try:
            answers = self.client.run(probe_worker, list(paths), directory, token_file, token)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(token_path)
        problems = [f"worker {addr}: {p}" for addr, ps in sorted(answers.items()) for p in ps]
        if problems:
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            raise VcmError("the Dask workers cannot use this batch's files: sources, models and "
                           "the archive must be on a filesystem every worker sees at the same "
                           "paths; " + "; ".join(problems[:3]) + more)

    def submit(self, kind: str, tag: Any, fn: Callable[..., dict], *args: Any) -> None:
        resources = {"GPU": 1} if kind == "choose" and self.gpu else None
        fut = self.client.submit(fn, *args, key=f"vcm-{kind}-{uuid.uuid4().hex}", pure=False,
                                 retries=1, priority=_PRIORITY[kind], resources=resources)
        self._tags[fut.key] = tag
        self._ac.add(fut)

    def results(self) -> Iterator[tuple[Any, dict]]:
        for fut in self._ac:
            tag = self._tags.pop(fut.key)
            try:
                result = fut.result()
            except self._killed:
                result = {"ok": False, "reason": "its worker died while running it, and again "
                          "on the retry (out of memory? see the worker logs)"}
            except Exception as err:
                result = {"ok": False, "reason": f"task failed on its worker: {failure_reason(err)}"}
            fut.release()
            yield tag, result

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()
