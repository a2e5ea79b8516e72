"""docs/format.md §3.3.4 is exact for lossless streams too: the reader written from the spec
alone (tests/spec_reader.py) decodes vcm's lossless and short-chunk streams bit for bit: version 4
(what vcm writes) here, 0.3.0's version-3 streams too."""

from __future__ import annotations

import numpy as np
import pytest
from spec_reader import read_stream
from test_kernels import MESHES, _frames

from vcm.codec import CodecParams, compress, open_stream


@pytest.mark.parametrize("e", [0.0, 2e-3])
@pytest.mark.parametrize("chunk", [1, 2, 5])
@pytest.mark.parametrize("mesh", ["parts", "tetra", "isolated"])
def test_spec_reader_decodes_version_4_streams(mesh, chunk, e, tmp_path):
    topo = MESHES[mesh]
    x = _frames(topo, 5, seed=7)
    p = tmp_path / "s.vcm"
    compress(x, None, p, CodecParams(max_error=e, chunk_frames=chunk), topology=topo)
    ours = open_stream(p).read()
    # 6: lossless v2 (format.md 3.3.6); 8: its rigid pose predictor (3.3.8), still mode 6 blocks
    assert open_stream(p).header.version in ((4,) if e else (4, 6, 8))
    theirs, kind_code, flat, _ = read_stream(p.read_bytes())
    assert theirs.tobytes() == ours.tobytes()
    assert set(read_stream.modes) <= ({6} if e == 0 else {4, 5})
    if e == 0:
        assert theirs.tobytes() == x.tobytes()
    assert kind_code == topo.kind.code and np.array_equal(flat, topo.cells.reshape(-1))


def test_spec_reader_decodes_the_version_3_streams_of_0_3_0():
    import base64
    import hashlib
    import zlib

    from test_kernels_v4 import V3_STREAMS

    for blob, want, _ in V3_STREAMS.values():
        data = zlib.decompress(base64.b64decode(blob))
        theirs = read_stream(data)[0]
        assert hashlib.sha256(theirs.tobytes()).hexdigest() == want
