#!/usr/bin/env bash
# Fails when `cargo test --workspace` would compile a dependency of the binary a second time.
#
# Cargo builds a crate once per feature set. The README's first command builds the `maxv1`
# binary (normal dependencies only); the second, the tests (dev-dependencies too). If a
# dev-dependency turns on a feature of a crate the binary also uses, that crate and everything
# above it (for ciborium: burn-pack, burn-core, all of burn and the maxv1 crates) is compiled
# again for the tests. This compares the features of every package in both graphs and names
# each one that differs, for this machine's target (the one the two commands build).
set -euo pipefail
cd "$(dirname "$0")/.."

# Each package (name + version) with the sorted set of its feature lists: a crate can appear
# more than once in a graph (built for build scripts and for the target, with other features).
features() {
  cargo tree ${CARGO_TREE_FLAGS---locked} --prefix none -f '{p}|{f}' "$@" |
    sed 's/ (\*)$//; s/ (proc-macro)//' | sort -u |
    awk -F '|' '{ v = "[" $2 "]"; if ($1 in s) s[$1] = s[$1] " " v; else s[$1] = v } END { for (k in s) print k "|" s[k] }' |
    sort -t '|' -k1,1
}
run_graph=$(features -e normal,build -p maxv1-cli)
test_graph=$(features -e normal,build,dev --workspace)

differ=$(join -t '|' <(echo "$run_graph") <(echo "$test_graph") |
  awk -F '|' '$2 != $3 { printf "  %s: binary %s, tests %s\n", $1, $2, $3 }')
if [ -n "$differ" ]; then
  echo "These crates get other features in the test build than in the binary's, so the tests would compile them (and all above them) again:" >&2
  echo "$differ" >&2
  echo "Give the normal dependencies the same features (see ciborium in Cargo.toml)." >&2
  exit 1
fi
echo "one build: the binary's $(wc -l <<<"$run_graph") crates have the same features in the test build"
