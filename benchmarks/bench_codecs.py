"""Rate–distortion table and plot per data set: Draco (both modes), PCA, temporal delta,
and optionally a trained autoencoder (``--model x.vcmm``).

Usage (from the repository root)::

    python benchmarks/bench_codecs.py                    # all four sets
    python benchmarks/bench_codecs.py --sets samba --model models/samba.vcmm

Fitted codecs (PCA, the autoencoder) train on the first 80 % of frames and are measured on
the last 20 % (unseen); every codec is measured on the same last 20 %. Writes
docs/bench/<set>.md and docs/bench/<set>.png.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import numpy as np

from vcm.codec.bench import (
    AutoencoderCodec,
    load_positions,
    machine_description,
    markdown_table,
    plot_rd,
    run_bench,
)
from vcm.codec.delta import DeltaCodec
from vcm.codec.draco import DracoCodec
from vcm.codec.pca import PCACodec, PCAModel
from vcm.formats.atomic import atomic_write

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
SETS = {
    "dance": DATA / "dance" / "frames.tar.xz",
    "samba": DATA / "samba" / "frames.tar.xz",
    "warp-cloth-bunny": DATA / "warp-cloth-bunny" / "cloth_euler_300.npz",
    "warp-softbody-twist": DATA / "warp-softbody-twist" / "softgrid_150.npz",
}


def codecs_for(topology, train, test, model_path: str | None, quick: bool) -> list:
    bits = (8, 11) if quick else (6, 8, 10, 11, 12, 14, 16)
    out: list = [DracoCodec.for_topology(topology, bits=b) for b in bits]
    out += [
        DracoCodec.for_topology(topology, bits=b, preserve_order=True)
        for b in ((11,) if quick else (8, 11, 14))
    ]
    out += [DeltaCodec(b) for b in ((8, 11) if quick else (6, 8, 10, 11, 12, 14))]
    out += [PCACodec(k) for k in ((16,) if quick else (4, 8, 16, 32, 64)) if k < len(train)]
    # Error-bounded layer on a PCA "autoencoder": max error matched to Draco at 8/11 bits.
    pca = PCAModel.fit(train, min(32, len(train) - 1))
    extent = float((test.max(axis=(0, 1)) - test.min(axis=(0, 1))).max())
    for b in (8, 11):
        e = 0.5 * extent / ((1 << b) - 1)
        out.append(
            AutoencoderCodec(
                pca.encode,
                pca.decode,
                pca.latent_shape,
                pca.side_bytes,
                f"PCA K={pca.k} + max-error",
                max_error=e,
            )
        )
    if model_path:
        from vcm.models.bundle import ModelBundle  # lazy: optional, needs onnxruntime only

        m = ModelBundle.load(model_path)
        floor = float(np.linalg.norm(m.decode(m.encode(test)) - test, axis=-1).mean())
        dec_bytes = m.decoder_only_bytes if hasattr(m, "decoder_only_bytes") else m.decoder_bytes
        side = len(dec_bytes())
        label = f"AE {Path(model_path).stem}"
        hashes = {"model_hash": _digest(m.bundle_hash), "topology_hash": _digest(m.topology_hash)}
        for f in (1.05, 1.2, 1.5, 2.0, 3.0):
            out.append(
                AutoencoderCodec(
                    m.encode, m.decode, m.latent_shape, side, label, mean_error=floor * f, **hashes
                )
            )
        for b in (8, 11):
            out.append(
                AutoencoderCodec(
                    m.encode,
                    m.decode,
                    m.latent_shape,
                    side,
                    f"{label} + max-error",
                    max_error=0.5 * extent / ((1 << b) - 1),
                    **hashes,
                )
            )
    return out


def _digest(h: bytes | str) -> bytes:
    return bytes.fromhex(h) if isinstance(h, str) else bytes(h)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", default=list(SETS), choices=list(SETS))
    ap.add_argument("--model", help="trained .vcmm bundle (for the first --sets entry)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench"))
    ap.add_argument("--quick", action="store_true", help="few settings per codec")
    args = ap.parse_args(argv)
    for name in args.sets:
        path = SETS[name]
        if not path.exists():
            print(f"skip {name}: {path} not found", file=sys.stderr)
            continue
        pos, topo = load_positions(path)
        n = int(round(0.8 * len(pos)))
        train, test = pos[:n], pos[n:]
        model = args.model if name == args.sets[0] else None
        codecs = codecs_for(topo, train, test, model, args.quick)
        rows = run_bench(
            test, train, topo, codecs, dataset=name, progress=lambda s: print(f"  {s}", flush=True)
        )
        out = Path(args.out)
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        md = (
            f"# Codec benchmark: {name}\n\n"
            f"{stamp} on {machine_description()}. Test: last {len(test)} of {len(pos)} "
            f"frames ({pos.shape[1]} vertices, {topo.kind.value}); fitted codecs trained on "
            f"the first {n}. bpvf = 8 x bytes / (frames x vertices); mean error = mean "
            "per-vertex Euclidean distance, max = largest coordinate error; % of the test "
            "frames' bbox diagonal. Side bytes (PCA basis, model) amortised over 1,000 "
            "frames in the second rate column.\n\n"
            + markdown_table(rows)
            + f"\n![rate-distortion]({name}.png)\n"
        )
        with atomic_write(out / f"{name}.md", "w") as f:
            f.write(md)
        plot_rd(rows, out / f"{name}.png", title=f"{name} ({pos.shape[1]} vertices)")
        print(f"wrote {out / (name + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
