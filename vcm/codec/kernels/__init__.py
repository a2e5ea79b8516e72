"""The chunk kernel of stream versions 3-4: compiled (``_ckernel``) or its pure-Python reference.

Both give the same bytes and the same decoded values (docs/kernels.md). The compiled module
is built by ``pip install`` (setup.py); where it is missing, or with ``VCM_KERNELS=python`` in
the environment, the pure-Python reference (:mod:`vcm.codec.kernels.reference`) is used, which
is slow (a Python loop per value) and warns once.

Errors: ``OverflowError`` when an encoder input cannot be coded (residual beyond 2^49),
``ValueError`` for corrupt coded data or invalid tables (callers turn these into
:class:`vcm.errors.InputError` / :class:`vcm.errors.StreamError`).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

from vcm.codec.kernels import reference

try:
    from vcm.codec.kernels import _ckernel
except ImportError:  # no compiler when vcm was installed
    _ckernel = None

_warned = False


def backend() -> str:
    """``"c"`` (compiled) or ``"python"`` (reference), as chosen for this call."""
    global _warned
    if os.environ.get("VCM_KERNELS", "").lower() == "python":
        return "python"
    if _ckernel is None:
        if not _warned:
            _warned = True
            warnings.warn("vcm's compiled kernel is not built (no C compiler at install?): using the slow "
                          "pure-Python path", RuntimeWarning, stacklevel=3)
        return "python"
    return "c"


@dataclass(frozen=True)
class KernelTables:
    """Traversal of one mesh as compact int32 arrays (all O(V)).

    ``order[i]`` is the i-th vertex decoded; ``midx[mptr[i]:mptr[i+1]]`` its neighbours decoded
    before it (the mean predictor); ``pidx[3*pptr[i]:3*pptr[i+1]]`` its parallelogram rules as
    ``(a, b, o)`` triples (prediction ``y[a] + y[b] - y[o]``), all decoded before it.
    """

    order: np.ndarray
    mptr: np.ndarray
    midx: np.ndarray
    pptr: np.ndarray
    pidx: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.order)

    def astuple(self) -> tuple[np.ndarray, ...]:
        return (self.order, self.mptr, self.midx, self.pptr, self.pidx)

    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.astuple())

    def ctuple(self) -> tuple:
        """The tables for a compiled call: :meth:`astuple` and, as a sixth item, their merged
        parallelogram rules (``_ckernel.merged_rules``, built on the first call and kept: a
        tetrahedral mesh's were rebuilt in every call, 0.4 ms each on warp-softbody-twist), or
        None where the mesh has none. The five arrays are still checked in every call."""
        if not hasattr(_ckernel, "merged_rules"):  # an older build: the five arrays only
            return self.astuple()
        held = self.__dict__.get("_merged")
        if held is None:
            held = (_ckernel.merged_rules(self.astuple()),)
            object.__setattr__(self, "_merged", held)  # a cache, not a field (frozen dataclass)
        return self.astuple() + held

    def __getstate__(self) -> dict:
        """The five arrays only: the merged rules' capsule is not picklable (remade on use)."""
        return {k: v for k, v in self.__dict__.items() if k != "_merged"}


def _i64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.int64)


_axis_threads: int | None = None


def set_axis_threads(n: int | None) -> int | None:
    """Cores a version-4 chunk call may count on for its three axis substreams (``None``: the
    default, every core this process may use; 1: the calling thread only). A call codes its
    axes on three threads only while at most ``(n + 1) // 3`` kernel calls run (on 2 cores: one
    call, e.g. a one-chunk sequence or the last chunk), since chunk threads already keep the
    cores busy otherwise. The bytes and decoded values do not depend on it. Returns the
    setting it replaces, to restore."""
    global _axis_threads
    if n is not None and n < 1:
        raise ValueError("axis threads must be at least 1")
    before, _axis_threads = _axis_threads, n
    return before


def axis_threads() -> int:
    """The core count :func:`set_axis_threads` chose (``VCM_AXIS_THREADS`` in the environment
    overrides the default)."""
    if _axis_threads is not None:
        return _axis_threads
    env = os.environ.get("VCM_AXIS_THREADS", "")
    if env.isdigit() and int(env) >= 1:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def encode_grid(y: np.ndarray, tables: KernelTables, w0: int, w1: int, *, split: bool = False) -> bytes:
    """Grid-first block: integer field ``y`` [n, V, 3] predicted in space and range coded
    (``split``: stream version 4's three axis substreams; else version 3's one coder)."""
    y = _i64(y)
    if backend() == "python":
        return reference.encode_grid(y, tables.astuple(), w0, w1, split)
    return _ckernel.code_chunk(True, y, y.shape[0], tables.ctuple(), 0, w0, w1, None, split, axis_threads())


def encode_grid_first_len(y: np.ndarray, tables: KernelTables, w0: int, w1: int, *,
                          split: bool = False) -> tuple[bytes, int]:
    """:func:`encode_grid` of ``y`` and ``len(encode_grid(y[:1], ...))``, from one coding: the
    compiled coder's state after frame 0, flushed in a count (the same frame-0 coding)."""
    y = _i64(y)
    if backend() == "python":
        return encode_grid(y, tables, w0, w1, split=split), len(encode_grid(y[:1], tables, w0, w1, split=split))
    return _ckernel.code_chunk(True, y, y.shape[0], tables.ctuple(), 0, w0, w1, None, split, axis_threads(),
                               True)


def decode_grid(data: bytes, n: int, tables: KernelTables, w0: int, w1: int, *,
                split: bool = False) -> np.ndarray:
    """Inverse of :func:`encode_grid` (``n`` frames; the caller has validated ``n x V``)."""
    if backend() == "python":
        return reference.decode_grid(data, n, tables.astuple(), w0, w1, split)
    out = np.empty((n, tables.n_vertices, 3), np.int64)
    _ckernel.code_chunk(False, data, n, tables.ctuple(), 0, w0, w1, out, split, axis_threads())
    return out


def encode_loop(X: np.ndarray, tables: KernelTables, fine: int, w0: int, w1: int, *,
                split: bool = False) -> tuple[bytes, np.ndarray]:
    """Closed-loop block from targets ``X`` [n, V, 3] (float64, fine-grid units): (bytes, decoded)."""
    X = np.ascontiguousarray(X, np.float64)
    if backend() == "python":
        return reference.encode_loop(X, tables.astuple(), fine, w0, w1, split)
    xh = np.empty(X.shape, np.int64)
    blob = _ckernel.code_chunk(True, X, X.shape[0], tables.ctuple(), fine, w0, w1, xh, split, axis_threads())
    return blob, xh


def encode_loop_first_len(X: np.ndarray, tables: KernelTables, fine: int, w0: int, w1: int, *,
                          split: bool = False) -> tuple[bytes, np.ndarray, int]:
    """:func:`encode_loop` of ``X`` and ``len(encode_loop(X[:1], ...)[0])`` (frame 0's decoded
    values are those of ``X[:1]``'s coding), from one coding as in :func:`encode_grid_first_len`."""
    X = np.ascontiguousarray(X, np.float64)
    if backend() == "python":
        blob, xh = encode_loop(X, tables, fine, w0, w1, split=split)
        return blob, xh, len(encode_loop(X[:1], tables, fine, w0, w1, split=split)[0])
    xh = np.empty(X.shape, np.int64)
    blob, first = _ckernel.code_chunk(True, X, X.shape[0], tables.ctuple(), fine, w0, w1, xh, split,
                                      axis_threads(), True)
    return blob, xh, first


def decode_loop(data: bytes, n: int, tables: KernelTables, fine: int, w0: int, w1: int, *,
                split: bool = False) -> np.ndarray:
    """Inverse of :func:`encode_loop`: the decoded fine-grid values [n, V, 3] int64."""
    if backend() == "python":
        return reference.decode_loop(data, n, tables.astuple(), fine, w0, w1, split)
    out = np.empty((n, tables.n_vertices, 3), np.int64)
    _ckernel.code_chunk(False, data, n, tables.ctuple(), fine, w0, w1, out, split, axis_threads())
    return out


def _plus_rec(xh: np.ndarray, unit: float, rec: np.ndarray) -> np.ndarray:
    """``float32(xh * unit + rec)`` in float64 (residual.apply's operations)."""
    d = xh.astype(np.float64)
    d *= unit
    d += rec
    return d.astype(np.float32)


def encode_loop_f32(x: np.ndarray, unit: float, tables: KernelTables, fine: int, w0: int, w1: int, *,
                    split: bool = False, rec: np.ndarray | None = None) -> tuple[bytes, np.ndarray, int, float]:
    """:func:`encode_loop_first_len` of the target ``x / unit`` (float32 ``x`` [n, V, 3], the
    division in float64) with the output in float32: (bytes, ``float32(decoded * unit)``, the
    frame-0 length, the largest ``|output - x|``). The compiled kernel divides and scales as it
    codes (no float64 target, no int64 decoded array); the same bytes and values as
    ``encode_loop(x.astype(float64) / unit)`` followed by :func:`scale_f32`. With a float32
    base reconstruction ``rec`` of ``x``'s shape: the target ``(x - rec) / unit`` and the output
    ``float32(decoded * unit + rec)``, in float64."""
    x = np.ascontiguousarray(x, np.float32)
    r = None if rec is None else np.ascontiguousarray(rec, np.float32)
    if backend() == "python" or not _has_f32(r is not None):
        target = x.astype(np.float64) if r is None else np.subtract(x, r, dtype=np.float64)
        target /= unit
        blob, xh, first = encode_loop_first_len(target, tables, fine, w0, w1, split=split)
        if r is None:
            out, err = scale_f32(xh, unit, x)
        else:
            out = _plus_rec(xh, unit, r)
            err = float(np.abs(np.subtract(out, x, dtype=np.float64)).max(initial=0.0))
        return blob, out, first, err
    out = np.empty(x.shape, np.float32)
    blob, first, err = _ckernel.code_chunk(True, x, x.shape[0], tables.ctuple(), fine, w0, w1, out, split,
                                           axis_threads(), True, float(unit), r)
    return blob, out, first, err


def decode_loop_f32(data: bytes, n: int, tables: KernelTables, fine: int, w0: int, w1: int, unit: float, *,
                    split: bool = False, rec: np.ndarray | None = None) -> np.ndarray:
    """``scale_f32(decode_loop(...), unit)``: the decoded closed-loop block as float32 [n, V, 3],
    written by the compiled kernel as it decodes (``unit`` > 0); with a float32 ``rec`` of that
    shape, ``float32(decoded * unit + rec)`` in float64."""
    r = None if rec is None else np.ascontiguousarray(rec, np.float32)
    if backend() == "python" or not _has_f32(r is not None):
        xh = decode_loop(data, n, tables, fine, w0, w1, split=split)
        return scale_f32(xh, unit)[0] if r is None else _plus_rec(xh, unit, r)
    out = np.empty((n, tables.n_vertices, 3), np.float32)
    _ckernel.code_chunk(False, data, n, tables.ctuple(), fine, w0, w1, out, split, axis_threads(), False,
                        float(unit), r)
    return out


#: Whether the compiled module takes the closed loop's float32 ends (one built before them
#: does not; its code_chunk docstring says so).
_F32_ENDS = _ckernel is not None and "float32" in (_ckernel.code_chunk.__doc__ or "")


#: Whether it also takes their base reconstruction (the ``rec`` argument; same docstring test).
_F32_REC = _F32_ENDS and "reconstruction" in (_ckernel.code_chunk.__doc__ or "")


def _has_f32(rec: bool = False) -> bool:
    return _F32_REC if rec else _F32_ENDS


def temporal_rows(q: np.ndarray, tmode: int, frames: np.ndarray) -> np.ndarray | None:
    """``predict(q, tmode)[frames]`` (int64 [k, V, 3]) of frames >= 1 of a chunk's grid ``q``
    (int64 [n, V, 3], C-contiguous), one compiled pass per row; None on the pure path or for
    other arrays (the caller's numpy code, :func:`vcm.codec.residual._temporal_rows`)."""
    if backend() == "python" or not hasattr(_ckernel, "temporal_rows"):
        return None
    if q.dtype != np.int64 or not q.flags.c_contiguous or q.ndim < 2 or not len(q):
        return None
    f = np.ascontiguousarray(frames, np.int64)
    out = np.empty((len(f),) + q.shape[1:], np.int64)
    if _ckernel.temporal_rows(q, len(q), f, int(tmode), out) != 0:
        raise ValueError("temporal_rows: frame or order out of range")
    return out


def temporal_field(q: np.ndarray, tmode: int) -> np.ndarray | None:
    """``quantize.predict(q, tmode)`` (int64 [n, V, 3]) of a chunk's grid ``q`` (int64, C-contiguous)
    for the kernel's temporal modes 1-3: frame 0 copied, frames 1.. by :func:`temporal_rows`'
    compiled pass into the same array (the same modular sums as predict's numpy expressions, no
    temporaries). None on the pure path or for other arrays or modes: the caller uses predict."""
    if backend() == "python" or not hasattr(_ckernel, "temporal_rows") or tmode not in (1, 2, 3):
        return None
    if q.dtype != np.int64 or not q.flags.c_contiguous or q.ndim < 2 or not len(q):
        return None
    out = np.empty(q.shape, np.int64)
    out[0] = q[0]
    if len(q) > 1:
        later = np.arange(1, len(q), dtype=np.int64)
        if _ckernel.temporal_rows(q, len(q), later, int(tmode), out[1:]) != 0:
            raise ValueError("temporal_field: order out of range")
    return out


def error_stats(out: np.ndarray, x: np.ndarray,
                norms: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
    """One compiled pass over a decoded chunk ``out`` and its input ``x`` (float32, C-contiguous,
    one shape [..., 3]): writes each vertex's Euclidean error into ``norms`` (float64, one per
    vertex; the same IEEE operations in numpy's order, so their numpy sum is the numpy code's)
    and returns the largest coordinate error with ``x``'s per-axis (min, max) as float32 arrays.
    None on the pure path or where the arrays do not fit: the caller's numpy code does it."""
    if backend() == "python" or not hasattr(_ckernel, "error_stats"):
        return None
    ok = (out.dtype == np.float32 and x.dtype == np.float32 and out.shape == x.shape and x.size
          and x.shape[-1] == 3 and out.flags.c_contiguous and x.flags.c_contiguous
          and norms.dtype == np.float64 and norms.flags.c_contiguous and norms.size * 3 == x.size)
    if not ok:
        return None
    err, *b = _ckernel.error_stats(out, x, norms)
    return err, np.array(b[:3], np.float32), np.array(b[3:], np.float32)


def quantise_f32(x: np.ndarray, s: float, max_error: float, q: np.ndarray | None = None,
                 out: np.ndarray | None = None,
                 rec: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Grid indices ``q = rint(x / s)`` (int64), the output ``float32(q * s)`` and the number of
    values no index brings within ``max_error`` (after the +-1 fix-ups), in one compiled pass
    over float32 ``x``; -1 for indices beyond 2^46. None on the pure path, where the caller's
    numpy code (:func:`vcm.codec.residual.quantise_residual`, the reference) does it (also
    with a compiled module built before these passes existed). ``q`` / ``out``: C-contiguous
    int64 / float32 arrays of ``x``'s shape to write into (e.g. rows of a chunk's grid: no new
    array, no copy); new ones where None. ``rec``: a float32 base of ``x``'s shape (a reference
    chunk's): ``q = rint((x - rec) / s)``, ``out = float32(q * s + rec)`` in float64."""
    if backend() == "python" or not hasattr(_ckernel, "quantise_f32"):
        return None
    if rec is not None and (rec.dtype != np.float32 or rec.shape != np.shape(x)):
        return None
    x = np.ascontiguousarray(x, np.float32)
    for given, dtype in ((q, np.int64), (out, np.float32)):
        if given is not None and (given.dtype != dtype or given.shape != x.shape
                                  or not given.flags.c_contiguous):
            raise ValueError("quantise_f32: an output array must be C-contiguous, of x's shape and dtype")
    q = np.empty(x.shape, np.int64) if q is None else q
    out = np.empty(x.shape, np.float32) if out is None else out
    if rec is None:
        bad = _ckernel.quantise_f32(x, float(s), float(max_error), q, out)
    else:
        bad = _ckernel.quantise_f32(x, float(s), float(max_error), q, out, np.ascontiguousarray(rec))
    return q, out, int(bad)


def scale_f32(v: np.ndarray, unit: float, x: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """``float32(v * unit)`` of int64 ``v`` and, with float32 ``x``, the largest ``|out - x|``
    (0.0 without), in one pass (numpy on the pure path: the same operations)."""
    if backend() == "python" or not hasattr(_ckernel, "scale_f32"):
        out = (v.astype(np.float64) * unit).astype(np.float32)
        err = float(np.abs(np.subtract(out, x, dtype=np.float64)).max(initial=0.0)) if x is not None else 0.0
        return out, err
    v = np.ascontiguousarray(v, np.int64)
    out = np.empty(v.shape, np.float32)
    err = _ckernel.scale_f32(v, float(unit), out, None if x is None else np.ascontiguousarray(x, np.float32))
    return out, float(err)


def unpredict_f32(y: np.ndarray, tmode: int, s: float, rec: np.ndarray | None = None,
                  limit: int = 0) -> tuple[np.ndarray, bool] | None:
    """The grid-first decoder's passes after the kernel, in one compiled loop over int64 ``y``
    [n, V, 3]: ``k = unpredict(y, tmode)`` (0 none, 1 delta, 2 order 2, 3 order 3; int64 sums
    that wrap as numpy's), the check ``|k| < limit`` (0: none) and ``float32(k * s [+ rec])``
    in float64. Returns ``(out, in_range)``; ``y`` is overwritten (the caller's scratch). None
    on the pure path, or for a ``rec`` that is not float32 of ``y``'s shape, where the caller's numpy code
    (:func:`vcm.codec.quantize.unpredict`, :func:`vcm.codec.residual.apply`, the reference)
    does it."""
    if backend() == "python" or not hasattr(_ckernel, "unpredict_f32"):
        return None
    if rec is not None and (rec.dtype != np.float32 or rec.shape != y.shape):
        return None
    if y.dtype != np.int64 or not y.flags.c_contiguous or not y.flags.writeable:
        y = np.array(y, np.int64)
    out = np.empty(y.shape, np.float32)
    r = None if rec is None else np.ascontiguousarray(rec)
    ok = _ckernel.unpredict_f32(y, y.shape[0] if y.ndim else 0, int(tmode), float(s), r, int(limit), out) == 0
    return out, ok


#: Predictor weights of the kernel: 0 mean, 1 average, 2 parallelogram, 3 none (predicts 0).
WEIGHTS = (0, 1, 2, 3)


#: Traversal positions per block of :func:`grid_cost`'s vertex sample (``stride``).
COST_BLOCK = 64


def grid_cost(y: np.ndarray, tables: KernelTables, stride: int = 1) -> tuple[int, int, int, int]:
    """Exp-Golomb size proxy (bits) of ``y``'s spatial residuals for weights 0, 1, 2, 3; with
    ``stride`` k > 1, over the traversal positions of blocks 0, k, 2k, ... of :data:`COST_BLOCK`
    only (each position's term is exact: a residual reads only the field's values)."""
    y = _i64(y)
    if stride < 1:
        raise ValueError("grid_cost: stride must be >= 1")
    if backend() == "python":
        return reference.grid_cost(y, tables.astuple(), stride, COST_BLOCK)
    return _ckernel.grid_cost(y, y.shape[0], tables.ctuple(), axis_threads(), stride)


def greedy_colours(ptr: np.ndarray, idx: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Greedy colouring of each breadth-first level in vertex order (int32 [V])."""
    ptr, idx, level = (np.ascontiguousarray(a, np.int32) for a in (ptr, idx, level))
    if backend() == "python":
        return reference.greedy_colours(ptr, idx, level)
    out = np.empty(len(level), np.int32)
    _ckernel.greedy_colours(ptr, idx, level, out)
    return out


def parallelogram_rules(triangles: np.ndarray, key: np.ndarray) -> np.ndarray | None:
    """Parallelogram rules ``[R, 4]`` (v, a, b, o) of the triangles under decoding key ``key``
    (compiled; None on the pure path, where :func:`vcm.codec.spatial` computes them in numpy;
    the row order differs, which the format does not see)."""
    if backend() == "python":
        return None
    tri = np.ascontiguousarray(triangles, np.int32).reshape(-1)
    raw = _ckernel.parallelogram_rules(tri, np.ascontiguousarray(key, np.int64))
    return np.frombuffer(raw, np.int32).reshape(-1, 4).astype(np.int64)


def bfs(ptr: np.ndarray, idx: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Hop distance of every vertex to the nearest of ``sources`` (-1: unreachable), int32 [V]."""
    ptr, idx, sources = (np.ascontiguousarray(a, np.int32) for a in (ptr, idx, sources))
    if backend() == "python":
        return reference.bfs(ptr, idx, sources)
    out = np.empty(len(ptr) - 1, np.int32)
    _ckernel.bfs(ptr, idx, sources, out)
    return out


def components(ptr: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Connected-component labels, numbered in the order of each component's smallest vertex."""
    ptr, idx = (np.ascontiguousarray(a, np.int32) for a in (ptr, idx))
    if backend() == "python":
        return reference.components(ptr, idx)
    out = np.empty(len(ptr) - 1, np.int32)
    _ckernel.components(ptr, idx, out)
    return out
