#!/bin/sh
# Build 1dee2cc's kernel (vcm/codec/kernels/_ckernel.c and its headers, read from git) three times,
# with setup.py's flags: as it is; with hrc_coder.h in place of rangecoder.h (the prototype's hrc
# design inside the compiled loop; not stream-compatible with vcm); with oracle_coder.h (no entropy
# coding at all: the loop's cost without a coder). For kernel_share.py --pair.
# Usage: build_hrc_kernel.sh OUTDIR   -> OUTDIR/{base,hrc,oracle}/_ckernel.so
set -e
here=$(cd "$(dirname "$0")" && pwd)
out=${1:?usage: build_hrc_kernel.sh OUTDIR}
commit=1dee2cc
inc=$("$here/../../.venv/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['include'])")
for variant in base hrc oracle; do
    src="$out/$variant/src"
    mkdir -p "$src"
    for f in _ckernel.c rangecoder.h axisloop.h gridpass.h mergedrules.h traversal.h; do
        git -C "$here" show "$commit:vcm/codec/kernels/$f" > "$src/$f"
    done
    if [ "$variant" != base ]; then cp "$here/${variant}_coder.h" "$src/rangecoder.h"; fi
    gcc -DNDEBUG -fwrapv -O2 -ffp-contract=off -fno-fast-math -std=c11 -shared -fPIC -pthread -I"$inc" \
        "$src/_ckernel.c" -o "$out/$variant/_ckernel.so"
done
echo "$out/base/_ckernel.so $out/hrc/_ckernel.so $out/oracle/_ckernel.so"
