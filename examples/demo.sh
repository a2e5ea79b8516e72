#!/usr/bin/env bash
# The README's main job on the bundled cloth cache: inspect, compress without a model (bounded
# at Draco's 11-bit error), decompress, train an autoencoder, compress with it (latents only,
# and error-bounded), report against Draco, SZ3/ZFP, PCA and temporal delta. Outputs go to
# demo-out/ (rerunnable: files it wrote before are replaced, nothing else is touched).
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
DATA=data/warp-cloth-bunny-121.npz
OUT=demo-out
mkdir -p "$OUT"

echo "== 1. what is in the sequence"
vcm info "$DATA"

echo "== 2. compress with no model: every coordinate within Draco 11-bit's error; decode"
vcm compress "$DATA" -o "$OUT/cloth-nomodel.vcm" --force
vcm info "$OUT/cloth-nomodel.vcm"
vcm decompress "$OUT/cloth-nomodel.vcm" -o "$OUT/frames/" --force
vcm info "$OUT/frames/"

echo "== 3. train an autoencoder for this topology (~3 minutes on 2 cores)"
vcm train "$DATA" -o "$OUT/cloth.vcmm" --time-budget "${VCM_DEMO_TRAIN_SECONDS:-180}" --force

echo "== 4. compress with it: latents only (no bound), and every coordinate within 0.002"
vcm compress "$DATA" -m "$OUT/cloth.vcmm" -o "$OUT/cloth.vcm" --lossy --force
vcm compress "$DATA" -m "$OUT/cloth.vcmm" -o "$OUT/cloth-bounded.vcm" --max-error 0.002 --force
vcm info "$OUT/cloth-bounded.vcm"

echo "== 5. decompress a frame range to a PC2 cache"
vcm decompress "$OUT/cloth.vcm" -m "$OUT/cloth.vcmm" -o "$OUT/cloth.pc2" --frames 100:121 --force

echo "== 6. report: rate-distortion against Draco, SZ3, ZFP, PCA and temporal delta coding"
vcm bench "$DATA" -m "$OUT/cloth.vcmm" -o "$OUT/report" --quick
echo "demo done: see $OUT/report.md and $OUT/report.png"
