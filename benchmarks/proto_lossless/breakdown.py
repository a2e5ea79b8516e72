"""Where the bits of today's lossless streams go (lossless-study.md §1): per chunk and axis the
mapping (grid), the kernel's bytes, the exceptions and the raw remainder bits, and of the kernel's
bytes the share its coder writes raw (the residuals' low bits) against the modelled share.

    PROTO_VCM_ROOT=/tmp/xvcm nice -n 10 python benchmarks/proto_lossless/breakdown.py
"""

from __future__ import annotations

import json
import struct
import sys
import tempfile
from pathlib import Path

import numpy as np
from common import HERE, MISSED, binary_fields, bpvf, load, raw_bits

from vcm.codec import CodecParams, compress, lossless, open_stream
from vcm.codec.quantize import predict


def parse_block(payload: bytes) -> dict:
    """The fields of a lossless (mode 6) chunk payload, docs/format.md §3.3.6."""
    assert payload[0] == 7 << 1 and payload[1] == 6, "not a no-model lossless chunk"
    tmode, w0, w1, sigma = payload[2:6]
    at = 6
    maps = None
    if sigma & lossless.MAPPED:
        maps = [struct.unpack_from("<BBb", payload, at + 3 * a) for a in range(3)]
        at += 9
    (size,) = struct.unpack_from("<I", payload, at)
    data = payload[at + 4:at + 4 + size]
    lx, ly = struct.unpack_from("<II", data)
    out = {"tmode": tmode, "w0": w0, "w1": w1, "sigma": sigma, "float_temporal": bool(sigma & 4),
           "maps": maps, "kernel_axis": [lx, ly, size - 8 - lx - ly], "kernel_side": 8}
    at += 4 + size
    rest = payload[at:]
    if maps is not None:
        (count,) = struct.unpack_from("<I", rest)
        out["exceptions"] = count
        out["exception_bytes"] = 4 + 8 * count
        rest = rest[4 + 8 * count:]
        out["remainder_bytes"] = len(rest)
    out["header_bytes"] = at - 4 - size + 4
    return out


def main() -> None:
    sets = sys.argv[1:] or list(MISSED)
    result = {}
    for name in sets:
        x, tables, topo = load(name)
        T, V, _ = x.shape
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "s.vcm"
            compress(x, None, path, CodecParams(max_error=0.0), topology=topo)
            r = open_stream(path)
            assert r.read().tobytes() == x.tobytes()
            total = path.stat().st_size
            chunks = []
            for i, e in enumerate(r.chunk_index):
                c = parse_block(r.read_chunk(i))
                c.update(first=e.first_frame, n=e.n_frames)
                xc = x[e.first_frame:e.first_frame + e.n_frames]
                k, qs, rem = binary_fields(xc)
                c["binary_q"] = qs
                # values below each axis' top binade (raw remainder bits when the grid is taken)
                c["below_top_binade"] = [float(np.mean(np.abs(k[..., a]) < (1 << 23))) for a in range(3)]
                # the residuals the kernel codes are not returned; their raw share is estimated on
                # the integer field of the chunk's own temporal mode and no spatial prediction as
                # an upper bound, and on the decoded field's (vcm's) coded bytes for the total
                y = predict(k, c["tmode"])
                c["raw_bits_no_spatial"] = raw_bits(y)
                chunks.append(c)
        kern = sum(sum(c["kernel_axis"]) for c in chunks)
        rem = sum(c.get("remainder_bytes", 0) for c in chunks)
        exc = sum(c.get("exception_bytes", 0) for c in chunks)
        result[name] = {"T": T, "V": V, "bytes": total, "bpvf": bpvf(total, T, V),
                        "kernel_bytes": kern, "remainder_bytes": rem, "exception_bytes": exc,
                        "other_bytes": total - kern - rem - exc, "chunks": chunks}
        print(f"{name}: {total} B {bpvf(total, T, V):.2f} bpvf; kernel {kern} ({bpvf(kern, T, V):.2f}), "
              f"remainders {rem} ({bpvf(rem, T, V):.2f}), exceptions {exc}, other {total - kern - rem - exc}")
        for c in chunks:
            print(f"   frames {c['first']}+{c['n']}: maps {c['maps']} float_t {c['float_temporal']} tmode "
                  f"{c['tmode']} w {c['w0']},{c['w1']} kernel/axis {c['kernel_axis']}"
                  f" rem {c.get('remainder_bytes')} below-top {[round(b, 3) for b in c['below_top_binade']]}")
    tag = "-" + "-".join(sys.argv[1:]) if sys.argv[1:] else ""
    (HERE / f"breakdown{tag}.json").write_text(json.dumps(result, indent=1, default=int))


if __name__ == "__main__":
    main()
