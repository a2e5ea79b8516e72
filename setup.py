"""Build of vcm's optional compiled kernel (everything else is in pyproject.toml).

The extension is plain C against the CPython API (no numpy headers). Flags are fixed so that
the one generic build gives the same bits on every x86 / ARM machine: no ``-march``, no fused
multiply-add contraction, no fast-math. ``optional=True``: a machine without a compiler
installs vcm anyway and falls back to the pure-Python kernel (vcm/codec/kernels/reference.py)
with a one-time warning.
"""

import os
import sys

from setuptools import Extension, setup

if sys.platform == "win32":
    _FLAGS = ["/O2", "/fp:strict"]
else:
    _FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=c11"]

setup(
    ext_modules=[
        Extension(
            "vcm.codec.kernels._ckernel",
            sources=[os.path.join("vcm", "codec", "kernels", "_ckernel.c")],
            depends=[os.path.join("vcm", "codec", "kernels", h) for h in ("rangecoder.h", "traversal.h")],
            extra_compile_args=_FLAGS,
            optional=True,
        )
    ]
)
