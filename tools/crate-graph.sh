#!/usr/bin/env bash
# The workspace's crate graph (normal dependencies between maxv1 crates), one line per crate,
# as docs/architecture.md shows it: `bash tools/crate-graph.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."
for c in maxv1-durable maxv1-data maxv1-loss maxv1-model maxv1-eval maxv1-fusion maxv1-train maxv1-cli; do
  deps=$(cargo tree --offline -p "$c" --depth 1 -e normal --prefix none 2>/dev/null \
    | awk 'NR > 1 && $1 ~ /^maxv1-/ {print $1}' | sort -u | tr '\n' ' ')
  printf '%-13s -> %s\n' "$c" "${deps:-(none)}"
done
