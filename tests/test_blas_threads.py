"""The codec's products run on one BLAS thread, and the process's own count comes back after."""

from __future__ import annotations

import io
import threading

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from vcm.pipeline.blas import one_blas_thread


def _blas_threads() -> list[int]:
    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


def test_limit_inside_and_restored_after() -> None:
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        with one_blas_thread():
            assert all(n == 1 for n in _blas_threads())
            with one_blas_thread():  # nested: still one, and the inner exit does not restore
                pass
            assert all(n == 1 for n in _blas_threads())
        assert _blas_threads() == before


def test_overlapping_threads_restore_only_at_the_last_exit() -> None:
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        first_in, second_in, first_out = threading.Event(), threading.Event(), threading.Event()
        seen: list[list[int]] = []

        def first() -> None:
            with one_blas_thread():
                first_in.set()
                second_in.wait(10)
            first_out.set()

        def second() -> None:
            first_in.wait(10)
            with one_blas_thread():
                second_in.set()
                first_out.wait(10)
                seen.append(_blas_threads())  # the first caller left: still one thread
                np.ones((64, 64)) @ np.ones((64, 64))

        a, b = threading.Thread(target=first), threading.Thread(target=second)
        a.start(), b.start()
        a.join(20), b.join(20)
        assert seen and all(n == 1 for n in seen[0])
        assert _blas_threads() == before
    # and a later caller in yet another thread is still obeyed
    inside: list[list[int]] = []

    def third() -> None:
        with one_blas_thread():
            inside.append(_blas_threads())

    c = threading.Thread(target=third)
    c.start(), c.join(20)
    assert inside and all(n == 1 for n in inside[0])


def test_compress_sequence_runs_inside_the_limit(monkeypatch) -> None:
    import vcm.pipeline.compressing as compressing
    from vcm.formats import MeshSequence
    from vcm.formats.topology import CellKind, Topology

    seen: list[list[int]] = []
    real = compressing.compress

    def spy(*args, **kwargs):
        seen.append(_blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(compressing, "compress", spy)
    rng = np.random.default_rng(0)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    x = (np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
         + 0.01 * rng.standard_normal((6, 4, 3)).astype(np.float32))
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        seq = MeshSequence.from_arrays(x, Topology(4, CellKind.TRIANGLE, faces))
        compressing.compress_sequence(seq, io.BytesIO(), model_kind="none")
        assert _blas_threads() == before
    assert seen and all(n == 1 for n in seen[0])
