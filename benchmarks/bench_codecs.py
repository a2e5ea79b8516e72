"""Rate–distortion table and plot per data set: Draco (both modes), PCA, temporal delta,
and optionally a trained autoencoder (``--model x.vcmm``).

Usage (from the repository root)::

    python benchmarks/bench_codecs.py                    # all four sets
    python benchmarks/bench_codecs.py --sets samba --model samba=models/samba.vcmm

Fitted codecs (PCA, the autoencoder) train on the first 80 % of frames and are measured on
the last 20 % (unseen); every codec is measured on the same last 20 %. Writes
docs/bench/<set>.md, docs/bench/<set>.png and docs/bench/<set>.json (the rows).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vcm.codec.bench import bench_sequence
from vcm.formats import read_sequence

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
SETS = {
    "dance": DATA / "dance" / "frames.tar.xz",
    "samba": DATA / "samba" / "frames.tar.xz",
    "warp-cloth-bunny": DATA / "warp-cloth-bunny" / "cloth_euler_300.npz",
    "warp-softbody-twist": DATA / "warp-softbody-twist" / "softgrid_150.npz",
}


def available_sets(names: list[str]):
    """``(name, MeshSequence)`` for each named set whose data is present (others: a note)."""
    for name in names:
        path = SETS[name]
        if not path.exists():
            print(f"skip {name}: {path} not found", file=sys.stderr)
            continue
        yield name, read_sequence([path])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", default=list(SETS), choices=list(SETS))
    ap.add_argument("--model", action="append", default=[], metavar="SET=MODEL.vcmm",
                    help="trained bundle for a set (repeatable), e.g. samba=models/samba.vcmm")
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench"))
    ap.add_argument("--quick", action="store_true", help="few settings per codec")
    args = ap.parse_args(argv)
    models = dict(m.split("=", 1) for m in args.model)
    for name, seq in available_sets(args.sets):
        model = None
        if name in models:
            from vcm.models.bundle import ModelBundle  # optional: needs onnxruntime only

            model = ModelBundle.load(models[name])
        out = Path(args.out)
        bench_sequence(seq.positions, seq.topology, model, test_fraction=0.2,
                       output_prefix=out / name, quick=args.quick,
                       title=f"{name} ({seq.n_vertices} vertices)",
                       progress=lambda s: print(f"  {s}", flush=True))
        print(f"wrote {out / (name + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
