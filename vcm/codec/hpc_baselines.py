"""HPC error-bounded float compressors as baselines: SZ3 (``pysz``) and ZFP (``zfpy``).

Both take a per-coordinate absolute max error ``E`` (the same bound as Draco's half
quantisation cell, so the rows compare at equal max error) and compress the whole
``[T, V, 3]`` float32 array as one field. Their predictors see the array in one memory
order, so each codec tries the layouts ``[T,V,3]``, ``[3,T,V]`` and ``[V,3,T]`` (SZ3 also
its ``LORENZO_REG`` and ``INTERP_LORENZO`` predictors), decodes every candidate, keeps the
smallest whose measured max error is within ``E``, and names its choice in ``last_choice``
(shown in the benchmark's setting column). A candidate that exceeds ``E`` (float32 rounding
in the library) is re-encoded at a slightly tighter bound, which ``last_param_scale`` reports.

ZFP's fixed-accuracy mode truncates bit planes below ``2^floor(log2 tolerance)`` and its
error bound is loose, so at ``tolerance = E`` it over-delivers accuracy; ``calibrate=True``
doubles the tolerance while the decoded max error stays within ``E`` (the encoder checks
against the input, so the bound still holds) to show ZFP at its fairest.

Both packages are optional (``pip install vcm[hpc]``); :func:`missing` says which are absent.

Lossless anchors (:class:`LosslessFloatCodec`): fpzip, pcodec, blosc2 (zstd-9 after byte shuffle
and bytedelta) and zstd-19 on the raw float32 bytes, each over the layouts ``[T,V,3]`` and
``[V,3,T]`` (smallest kept), every candidate decoded and compared bit for bit;
:func:`lossless_missing` says which packages are absent. Their container is the one below
with magic ``b"VLLS"`` and the option byte naming the codec (0 fpzip, 1 pcodec, 2 blosc2,
3 zstd; ``param`` 0). fpzip's decoder has no bounds checks (a truncated fpzip stream stops
the process with SIGFPE, seen with fpzip 1.2.5), so payloads are only handed to the libraries
after the header, length and CRC checks, and these containers are for benchmark round trips
in one process, not for files from users.

Stream (benchmark container, little-endian; not a file format vcm reads from users)::

    4  magic         b"VSZ3", b"VZFP" or b"VLLS" (lossless)
    1  u8 version    1
    1  u8 layout     0 [T,V,3], 1 [3,T,V], 2 [V,3,T]
    1  u8 option     SZ3 predictor: 0 LORENZO_REG, 1 INTERP_LORENZO; ZFP: 0; VLLS: the codec
    1  u8 reserved   0
    4  u32 T, 4 u32 V
    8  f64 param     SZ3 absolute bound / ZFP tolerance used for the payload (VLLS: 0)
    8  u64 n         payload length
    4  u32 crc       CRC-32 (zlib) of the 32 bytes above and the payload
    n  payload       SZ3 stream / ZFP stream without its header

Readers check every header field, that the payload length is exactly what is left and the
CRC; only then is the payload decoded by the library. ZFP reads its stream without bounds checks, so the
payload is copied into a zero-padded buffer as long as the largest stream of that shape.
"""

from __future__ import annotations

import importlib.util
import struct
import zlib

import numpy as np

from vcm.errors import StreamError

LAYOUTS = ("[T,V,3]", "[3,T,V]", "[V,3,T]")
_PERMS = ((0, 1, 2), (2, 0, 1), (1, 2, 0))  # [T,V,3] -> layout
_HEAD = struct.Struct("<4sBBBBIId")
_VERSION = 1
_MAX_VALUES = 1 << 31  # T * V * 3 cap, well above any sequence the project handles
_SZ3_PREDICTORS = ("LORENZO_REG", "INTERP_LORENZO")


def missing() -> dict[str, str]:
    """``{codec name: message}`` for each HPC baseline whose package is not installed."""
    out = {}
    for name, module in (("SZ3", "pysz"), ("ZFP", "zfpy")):
        if importlib.util.find_spec(module) is None:
            out[name] = f"{name} skipped: {module} not installed (pip install vcm[hpc])"
    return out


def _max_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max(initial=0.0))


def _pack(magic: bytes, li: int, oi: int, T: int, V: int, param: float, payload: bytes) -> bytes:
    head = _HEAD.pack(magic, _VERSION, li, oi, 0, T, V, param) + struct.pack("<Q", len(payload))
    return head + struct.pack("<I", zlib.crc32(payload, zlib.crc32(head))) + payload


def _unpack(data: bytes, magic: bytes, name: str, n_options: int,
            positive_param: bool) -> tuple[int, int, int, int, float, bytes]:
    """Checked container fields ``(layout, option, T, V, param, payload)``; StreamError otherwise."""
    data = bytes(data)
    n0 = _HEAD.size + 12
    if len(data) < n0:
        raise StreamError(f"{name} stream: truncated header")
    got_magic, version, li, oi, reserved, T, V, param = _HEAD.unpack_from(data, 0)
    n, crc = struct.unpack_from("<QI", data, _HEAD.size)
    if got_magic != magic:
        raise StreamError(f"not a {name} stream")
    if version != _VERSION or reserved != 0:
        raise StreamError(f"{name} stream: unsupported version {version}")
    if li >= len(LAYOUTS) or oi >= n_options:
        raise StreamError(f"{name} stream: unknown layout {li} or option {oi}")
    param_ok = (np.isfinite(param) and param > 0) if positive_param else param == 0
    if T < 1 or V < 1 or T * V * 3 > _MAX_VALUES or not param_ok:
        raise StreamError(f"{name} stream: corrupt header (T={T}, V={V}, param={param})")
    if n != len(data) - n0:
        raise StreamError(f"{name} stream: payload is {len(data) - n0} bytes, header says {n}")
    if zlib.crc32(data[n0:], zlib.crc32(data[: n0 - 4])) != crc:
        raise StreamError(f"{name} stream: checksum mismatch (corrupt stream)")
    return li, oi, T, V, param, data[n0:]


def _checked(positions: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(positions, np.float32)
    if x.ndim != 3 or x.shape[2] != 3 or x.size == 0:
        raise ValueError(f"positions must be [T, V, 3] and non-empty, got {x.shape}")
    return x


def _in_layouts(x: np.ndarray, layouts: tuple[str, ...]):
    """``(layout index, name, contiguous array)`` of checked ``x`` for each of ``layouts``."""
    for li, lname in enumerate(LAYOUTS):
        if lname in layouts:
            yield li, lname, np.ascontiguousarray(x.transpose(_PERMS[li]))


class BoundedFloatCodec:
    """Base of the error-bounded float codecs: layout/option search, bound check, container.

    Subclasses set ``name``, ``magic`` (4 bytes) and ``options`` (labels) and implement
    ``_encode(array, option, param) -> bytes`` / ``_decode(payload, shape, option, param)``
    for one array in a layout's shape; ``param`` starts at ``max_error``.
    """

    side_bytes = 0
    magic = b""
    options: tuple[str, ...] = ("",)

    def __init__(self, max_error: float, layouts: tuple[str, ...] = LAYOUTS,
                 options: tuple[str, ...] | None = None) -> None:
        if not (np.isfinite(max_error) and max_error > 0):
            raise ValueError(f"max_error must be a positive number, got {max_error}")
        unknown = set(layouts) - set(LAYOUTS)
        if unknown or not layouts:
            raise ValueError(f"layouts must be among {LAYOUTS}, got {layouts}")
        if options is not None:
            if not options or set(options) - set(type(self).options):
                raise ValueError(f"options must be among {type(self).options}, got {options}")
            self.options = tuple(options)
        self.max_error = float(max_error)
        self.layouts = tuple(layouts)
        self.last_choice = ""
        self.last_max_error: float | None = None
        self.last_param_scale = 1.0
        self.last_candidates: dict[str, int] = {}

    # Subclasses: payload <-> array in the layout's shape, float32.
    def _encode(self, a: np.ndarray, option: int, param: float) -> bytes:
        raise NotImplementedError

    def _decode(self, payload: bytes, shape: tuple[int, ...], option: int, param: float) -> np.ndarray:
        raise NotImplementedError

    def _loosen(self, param: float) -> float | None:
        """A looser parameter to try once ``param`` meets the bound (None: stop)."""
        return None

    def fit(self, train: np.ndarray):
        return self

    def _meet(self, a: np.ndarray, option: int) -> tuple[bytes, float, float]:
        """Payload, parameter and measured max error of the loosest parameter within bound."""
        param, tries = self.max_error, 0
        while True:
            payload = self._encode(a, option, param)
            err = _max_error(self._decode(payload, a.shape, option, param), a)
            if err <= self.max_error:
                break
            tries += 1
            if tries > 8:
                raise RuntimeError(f"{self.name}: cannot meet max error {self.max_error:g} (got {err:g})")
            # Over by float32 rounding: tighten by twice the excess plus an ulp of the data.
            param -= 2 * (err - self.max_error) + float(np.spacing(np.float32(np.abs(a).max())))
        while (looser := self._loosen(param)) is not None:
            p2 = self._encode(a, option, looser)
            e2 = _max_error(self._decode(p2, a.shape, option, looser), a)
            if e2 > self.max_error:
                break
            payload, param, err = p2, looser, e2
        return payload, param, err

    def compress(self, positions: np.ndarray) -> bytes:
        """Smallest candidate (layout x option) whose decode is within ``max_error``."""
        x = _checked(positions)
        (T, V, _), best = x.shape, None
        self.last_candidates = {}
        for li, lname, a in _in_layouts(x, self.layouts):
            for oi, oname in enumerate(type(self).options):
                if oname not in self.options:
                    continue
                payload, param, err = self._meet(a, oi)
                label = f"{lname} {oname}".strip()
                self.last_candidates[label] = len(payload)
                if best is None or len(payload) < len(best[0]):
                    best = (payload, li, oi, param, err, label)
        payload, li, oi, param, err, label = best
        self.last_choice, self.last_max_error = label, err
        self.last_param_scale = param / self.max_error
        return _pack(self.magic, li, oi, T, V, param, payload)

    def decompress(self, data: bytes) -> np.ndarray:
        """``[T, V, 3]`` float32 frames; :class:`StreamError` on any malformed stream."""
        li, oi, T, V, param, payload = _unpack(data, self.magic, self.name, len(type(self).options), True)
        shape = tuple((T, V, 3)[i] for i in _PERMS[li])
        try:
            a = self._decode(payload, shape, oi, param)
        except (ValueError, IndexError, RuntimeError, TypeError, MemoryError) as e:
            raise StreamError(f"{self.name} stream: {e}") from None
        if a.shape != shape or a.dtype != np.float32:
            raise StreamError(f"{self.name} stream: payload decodes to {a.shape} {a.dtype}, not {shape}")
        return np.ascontiguousarray(a.transpose(np.argsort(_PERMS[li])))


class SZ3Codec(BoundedFloatCodec):
    """SZ3 in absolute-error mode (``pysz``): best of two predictors and three layouts.

    Args:
        max_error: per-coordinate absolute max error E.
        layouts / options: subsets of :data:`LAYOUTS` and ``("LORENZO_REG", "INTERP_LORENZO")``
            to try (default: all).
    """

    magic = b"VSZ3"
    options = _SZ3_PREDICTORS
    name = "SZ3"

    def __init__(self, max_error: float, layouts: tuple[str, ...] = LAYOUTS,
                 options: tuple[str, ...] | None = None) -> None:
        import pysz  # optional dependency: fail at construction, not mid-benchmark

        self._sz = pysz
        super().__init__(max_error, layouts, options)

    def _encode(self, a: np.ndarray, option: int, param: float) -> bytes:
        conf = self._sz.szConfig()
        conf.errorBoundMode = self._sz.szErrorBoundMode.ABS
        conf.absErrorBound = float(param)
        conf.cmprAlgo = getattr(self._sz.szAlgorithm, _SZ3_PREDICTORS[option])
        conf.openmp = False  # the benchmark machine is shared; timings are single-threaded
        comp, _ = self._sz.sz.compress(a, conf)
        return comp.tobytes()

    def _decode(self, payload: bytes, shape: tuple[int, ...], option: int, param: float) -> np.ndarray:
        # pysz checks the SZ3 header's payload size and value count against ``shape``
        # before allocating or decoding.
        out, _ = self._sz.sz.decompress(np.frombuffer(payload, np.uint8), np.float32, shape)
        return out


class ZFPCodec(BoundedFloatCodec):
    """ZFP fixed-accuracy mode (``zfpy``) at tolerance E over three layouts.

    Args:
        max_error: per-coordinate absolute max error E (the tolerance).
        layouts: subset of :data:`LAYOUTS` to try.
        calibrate: raise the tolerance by doublings (up to 64 E) while the decoded max error
            stays within E (ZFP's bound is loose); the row is then named "ZFP (calibrated)".
    """

    magic = b"VZFP"
    options = ("",)

    def __init__(self, max_error: float, layouts: tuple[str, ...] = LAYOUTS, calibrate: bool = False) -> None:
        import zfpy  # optional dependency

        self._zfp = zfpy
        self.calibrate = bool(calibrate)
        self.name = "ZFP (calibrated)" if calibrate else "ZFP"
        super().__init__(max_error, layouts)

    def _loosen(self, param: float) -> float | None:
        return 2 * param if self.calibrate and param < 64 * self.max_error else None

    def _encode(self, a: np.ndarray, option: int, param: float) -> bytes:
        return self._zfp.compress_numpy(a, tolerance=float(param), write_header=False)

    def _decode(self, payload: bytes, shape: tuple[int, ...], option: int, param: float) -> np.ndarray:
        # zfp's bit stream reader has no end check: give it a zero-padded buffer at least as
        # long as the largest stream of this shape (<= 32 bits per value plus per-block
        # headers for float32; 40 bits per value + 16 bytes per 4^3 block is above that).
        blocks = int(np.prod([-(-s // 4) for s in shape]))
        room = blocks * (64 * 5 + 16) + 64
        if len(payload) > room:
            raise StreamError(f"{self.name} stream: payload longer than any stream of shape {shape}")
        buf = bytearray(room)
        buf[: len(payload)] = payload
        return self._zfp._decompress(bytes(buf), self._zfp.type_float, list(shape), tolerance=float(param))


#: Lossless anchors: codec name -> (package to import, option byte of the VLLS container).
LOSSLESS = {"fpzip": ("fpzip", 0), "pcodec": ("pcodec", 1), "blosc2 zstd-9 bytedelta": ("blosc2", 2),
            "zstd-19": ("zstandard", 3)}
#: Layouts the lossless anchors try: time-major as stored, and each coordinate's trajectory contiguous.
LOSSLESS_LAYOUTS = ("[T,V,3]", "[V,3,T]")


def lossless_missing() -> dict[str, str]:
    """``{codec name: message}`` for each lossless anchor whose package is not installed."""
    return {name: f"{name} skipped: {module} not installed (pip install {module})"
            for name, (module, _) in LOSSLESS.items() if importlib.util.find_spec(module) is None}


class LosslessFloatCodec:
    """A general-purpose lossless float codec as an anchor for ``max_error = 0``.

    Codes the float32 array in each layout of ``layouts``, decodes every candidate, keeps the
    smallest that comes back bit for bit (``last_choice`` names it, ``last_candidates`` has
    each candidate's payload bytes) and wraps it in the ``VLLS`` container (module docstring).

    Args:
        name: a key of :data:`LOSSLESS` (``"fpzip"``, ``"pcodec"``, ``"blosc2 zstd-9
            bytedelta"``, ``"zstd-19"``); ImportError when its package is missing.
        layouts: subset of :data:`LOSSLESS_LAYOUTS` (``[3,T,V]`` is accepted too).
        verify: decode every candidate in :meth:`compress` and refuse one that is not bit-exact
            (False: one encode per layout, for timing a single chosen layout).
    """

    side_bytes = 0
    magic = b"VLLS"

    def __init__(self, name: str, layouts: tuple[str, ...] = LOSSLESS_LAYOUTS, verify: bool = True) -> None:
        if name not in LOSSLESS:
            raise ValueError(f"unknown lossless codec {name!r}; known: {', '.join(LOSSLESS)}")
        if not layouts or set(layouts) - set(LAYOUTS):
            raise ValueError(f"layouts must be among {LAYOUTS}, got {layouts}")
        module, self._option = LOSSLESS[name]
        self._lib = importlib.import_module(module)  # optional: fail at construction
        self.name, self.layouts, self.verify = name, tuple(layouts), bool(verify)
        self.last_choice = ""
        self.last_candidates: dict[str, int] = {}

    def fit(self, train: np.ndarray):
        return self

    def _encode(self, a: np.ndarray) -> bytes:
        lib, opt = self._lib, self._option
        if opt == 0:
            return lib.compress(a, precision=0)
        if opt == 1:
            return lib.standalone.simple_compress(a.reshape(-1), lib.ChunkConfig())
        if opt == 2:
            return lib.compress2(a, typesize=4, clevel=9, codec=lib.Codec.ZSTD, nthreads=1,
                                 filters=[lib.Filter.SHUFFLE, lib.Filter.BYTEDELTA], filters_meta=[0, 0])
        return lib.ZstdCompressor(level=19).compress(a.tobytes())

    def _decode(self, payload: bytes, shape: tuple[int, ...]) -> np.ndarray:
        lib, opt, nbytes = self._lib, self._option, 4 * int(np.prod(shape))
        if opt == 0:
            out = lib.decompress(payload)
        elif opt == 1:
            out = lib.standalone.simple_decompress(payload)
        elif opt == 2:
            if lib.get_cbuffer_sizes(payload)[:2] != (nbytes, len(payload)):
                raise ValueError("blosc2 chunk sizes do not match the header")
            out = np.frombuffer(lib.decompress2(payload), np.float32)
        else:  # the frame's own content size decides the allocation: check it first
            if lib.frame_content_size(payload) != nbytes:
                raise ValueError("zstd frame content size does not match the header")
            out = np.frombuffer(lib.ZstdDecompressor().decompress(payload, max_output_size=nbytes), np.float32)
        out = np.asarray(out)
        if out.dtype != np.float32 or out.size != nbytes // 4:
            raise ValueError(f"payload decodes to {out.size} {out.dtype} values, not {nbytes // 4} float32")
        return out.reshape(shape)

    def compress(self, positions: np.ndarray) -> bytes:
        """Smallest bit-exact candidate over the layouts, in the VLLS container."""
        x = _checked(positions)
        (T, V, _), best = x.shape, None
        self.last_candidates = {}
        for li, lname, a in _in_layouts(x, self.layouts):
            payload = bytes(self._encode(a))
            if self.verify and self._decode(payload, a.shape).tobytes() != a.tobytes():
                raise RuntimeError(f"{self.name}: {lname} does not round-trip bit for bit")
            self.last_candidates[lname] = len(payload)
            if best is None or len(payload) < len(best[0]):
                best = (payload, li, lname)
        payload, li, self.last_choice = best
        return _pack(self.magic, li, self._option, T, V, 0.0, payload)

    def decompress(self, data: bytes) -> np.ndarray:
        """``[T, V, 3]`` float32 frames; :class:`StreamError` on any malformed stream."""
        li, oi, T, V, _, payload = _unpack(data, self.magic, self.name, len(LOSSLESS), False)
        if oi != self._option:
            raise StreamError(f"{self.name} stream: holds codec {oi}, not {self._option}")
        shape = tuple((T, V, 3)[i] for i in _PERMS[li])
        lib_errors = tuple(getattr(self._lib, n) for n in ("FpzipError", "ZstdError") if hasattr(self._lib, n))
        try:
            a = self._decode(payload, shape)
        except (ValueError, IndexError, RuntimeError, TypeError, MemoryError, EOFError, *lib_errors) as e:
            raise StreamError(f"{self.name} stream: {e}") from None
        return np.ascontiguousarray(a.transpose(np.argsort(_PERMS[li])))


def lossless_codecs(notes: list[str] | None = None, layouts: tuple[str, ...] = LOSSLESS_LAYOUTS) -> list:
    """One :class:`LosslessFloatCodec` per installed anchor (a message per missing one to ``notes``)."""
    absent = lossless_missing()
    if notes is not None:
        notes.extend(absent.values())
    return [LosslessFloatCodec(name, layouts) for name in LOSSLESS if name not in absent]
