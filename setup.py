"""Build of vcm's optional compiled kernels (everything else is in pyproject.toml).

Three extensions, plain C against the CPython API (no numpy headers): ``_ckernel`` (the chunk
coder of stream version 3), ``_crigid`` (the rigid pose predictor of stream version 8) and
``_cconnect`` (the adaptive connectivity coding of the topology section, method 3). Flags are
fixed so that the one generic build gives the same bits on every x86 / ARM machine: no
``-march``, no fused multiply-add contraction, no fast-math.
``optional=True``: a machine without a compiler installs vcm anyway and falls back to the
pure-Python references (vcm/codec/kernels/reference.py, vcm/codec/lossless_rigid.py,
vcm/codec/connectivity_adaptive.py).
"""

import os
import sys

from setuptools import Extension, setup

if sys.platform == "win32":
    _FLAGS = ["/O2", "/fp:strict"]
else:
    _FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=c11"]
_LINK = [] if sys.platform == "win32" else ["-pthread"]  # the kernel's axis threads (POSIX)

_KERNELS = os.path.join("vcm", "codec", "kernels")

setup(
    ext_modules=[
        Extension(
            "vcm.codec.kernels._ckernel",
            sources=[os.path.join(_KERNELS, "_ckernel.c")],
            depends=[os.path.join(_KERNELS, h) for h in (
                "rangecoder.h", "traversal.h", "axisloop.h", "mergedrules.h", "gridpass.h")],
            extra_compile_args=_FLAGS,
            extra_link_args=_LINK,
            optional=True,
        ),
        Extension(
            "vcm.codec.kernels._crigid",
            sources=[os.path.join(_KERNELS, "_crigid.c")],
            extra_compile_args=_FLAGS,
            optional=True,
        ),
        Extension(
            "vcm.codec.kernels._cconnect",
            sources=[os.path.join(_KERNELS, "_cconnect.c")],
            depends=[os.path.join(_KERNELS, "_cconnect_coder.h")],
            extra_compile_args=_FLAGS,
            optional=True,
        ),
    ]
)
