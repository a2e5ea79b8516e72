#!/usr/bin/env bash
# The README's main job on the bundled cloth cache: inspect, train, compress (autoencoder-only
# and error-bounded), decompress, report against Draco and PCA. Outputs go to demo-out/.
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
DATA=data/warp-cloth-bunny-121.npz
OUT=demo-out
mkdir -p "$OUT"

echo "== 1. what is in the sequence"
vcm info "$DATA"

echo "== 2. train an autoencoder for this topology (~3 minutes on 2 cores)"
vcm train "$DATA" -o "$OUT/cloth.vcmm" --time-budget "${VCM_DEMO_TRAIN_SECONDS:-180}"

echo "== 3. compress: autoencoder only, and with every coordinate within 0.002 (0.025 % of the diagonal)"
vcm compress "$DATA" -m "$OUT/cloth.vcmm" -o "$OUT/cloth.vcm"
vcm compress "$DATA" -m "$OUT/cloth.vcmm" -o "$OUT/cloth-bounded.vcm" --max-error 0.002
vcm info "$OUT/cloth-bounded.vcm"

echo "== 4. decompress to OBJ frames and to a PC2 cache"
vcm decompress "$OUT/cloth-bounded.vcm" -m "$OUT/cloth.vcmm" -o "$OUT/frames/"
vcm decompress "$OUT/cloth.vcm" -m "$OUT/cloth.vcmm" -o "$OUT/cloth.pc2" --frames 100:121
vcm info "$OUT/frames/"

echo "== 5. report: rate-distortion against Draco, PCA and temporal delta coding"
vcm bench "$DATA" -m "$OUT/cloth.vcmm" -o "$OUT/report" --quick
echo "demo done: see $OUT/report.md and $OUT/report.png"
