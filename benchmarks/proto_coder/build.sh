#!/bin/sh
# Build the prototype coder with setup.py's flags (gcc -O2 -ffp-contract=off -fno-fast-math -std=c11;
# no -march: baseline x86-64, SSE2). Usage: build.sh [OUTPUT]  (default: $TMPDIR or /tmp/proto_coder,
# outside the tree).
set -e
here=$(dirname "$0")
out=${1:-${TMPDIR:-/tmp}/proto_coder}
gcc -O2 -ffp-contract=off -fno-fast-math -std=c11 -Wall -Wextra -Wno-unused-function -o "$out" "$here/proto_coder.c"
echo "$out"
