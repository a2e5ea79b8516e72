"""The Python API on the bundled cloth cache: files in and out, bytes in and out, lossless.

    .venv/bin/python examples/python_api.py [OUT_DIR]     # default demo-out/

Prints what each call gave; every check below is an assertion, so a wrong result stops it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import vcm

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "demo-out"
OUT.mkdir(parents=True, exist_ok=True)
with np.load(ROOT / "data" / "warp-cloth-bunny-121.npz") as cache:
    positions, faces = cache["positions"].astype(np.float32), cache["faces"]

# Files: a stream on disk, bounded at Draco-11's error by default, or a share of the diagonal.
report = vcm.compress(positions, OUT / "api.vcm", cells=faces, max_error="0.01%")
print(f"api.vcm: {report.bytes} bytes, {report.bpvf:.3f} bits/vertex/frame, max error {report.max_error:.3g}")
part, cells = vcm.decompress(OUT / "api.vcm", frames=(100, 121))  # only the chunks it needs
assert part.shape == (21, positions.shape[1], 3) and np.array_equal(cells, faces)
assert np.abs(part - positions[100:121]).max() <= report.max_error_bound * (1 + 1e-6)

# Bytes: no file at all, for a database column or a network message.
data = vcm.encode(positions, faces, max_error=0.001)
mesh = vcm.decode(data)
print(f"encode: {len(data)} bytes; decode: positions {mesh.positions.shape}, cells {mesh.cells.shape}, "
      f"sizes {mesh.sizes}")
assert np.abs(mesh.positions - positions).max() <= 0.001 * (1 + 1e-6)

# Lossless: max_error=0 (or lossless=True) gives back every float32 bit.
exact = vcm.encode(positions, faces, max_error=0)
assert vcm.decode(exact).positions.tobytes() == positions.tobytes()
print(f"lossless: {len(exact)} bytes for {positions.nbytes} bytes of float32 "
      f"({positions.nbytes / len(exact):.2f}x)")
