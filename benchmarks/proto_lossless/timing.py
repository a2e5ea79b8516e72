"""CPU seconds of today's lossless vcm on the pose sets (compress to a file, then read), min of 3
after a warm-up, one thread: the yardstick for the prototype's figures (lossless-study.md §4).

    VCM_THREADS=1 PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/timing.py
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from common import load

from vcm.codec import CodecParams, compress, open_stream


def main() -> None:
    print("load average", os.getloadavg())
    for name in ("horse-poses", "cat-poses", "lion-poses"):
        x, _, topo = load(name)
        enc, dec = [], []
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "s.vcm"
            for _ in range(4):
                c0 = time.process_time()
                compress(x, None, path, CodecParams(max_error=0.0), topology=topo)
                c1 = time.process_time()
                y = open_stream(path).read()
                c2 = time.process_time()
                assert y.tobytes() == x.tobytes()
                enc.append(c1 - c0)
                dec.append(c2 - c1)
        print(f"{name}: encode {min(enc[1:]):.3f} s, decode {min(dec[1:]):.3f} s (CPU, min of 3, warm)")
    print("load average", os.getloadavg())


if __name__ == "__main__":
    main()
