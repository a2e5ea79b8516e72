"""The independent reader's entry for the topology section's method 5 (docs/format-topology.md
§4.7): method 4 (§4.6) with each candidate bit's probability also keyed by the candidate's
liveness and age. The decoding loop is tests/spec_topology_m4.py's (written from the page alone,
importing nothing from vcm), whose ``adaptive_cells`` reads §4.7's key where ``method`` is 5;
tests/spec_reader.py hands a method-5 body to ``method5_cells`` here.
"""

from __future__ import annotations

import numpy as np
from spec_topology_m4 import adaptive_cells


def method5_cells(data: bytes, nv: int, sizes: list[int], tetra: bool) -> np.ndarray:
    """§4.7: a method-5 body (the bytes after the head and, for polygons, the sizes block) to the
    flat corner array."""
    return adaptive_cells(data, nv, sizes, tetra, method=5)
