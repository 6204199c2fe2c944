#!/usr/bin/env bash
# Rewrites what committed results derive from their evaluation episodes, by the one rule for
# "met" and KKT (fairgne_core::constraint: an episode that ends with no work never meets τ,
# and its F reads as 0 for KKT):
#   1. every metrics.jsonl line's constraint_sat and kkt_sat (`fairgne results rederive`;
#      every other byte of the line stays as the run wrote it);
#   2. each grid folder's table.md, runs.csv and comparisons.csv (`fairgne report`; the
#      figures are left as they are).
# Usage: results/rederive.sh [FAIRGNE]   (default target/release/fairgne)
# Check afterwards that no run changed: `fairgne results compare` on a folder and its
# committed version compares what defines the run (episodes, λ, env steps).
set -euo pipefail
cd "$(dirname "$0")/.."
FAIRGNE=${1:-target/release/fairgne}
"$FAIRGNE" results rederive results
for dir in results/*/; do
  [ -f "$dir/table.md" ] || continue
  tmp=$(mktemp -d)
  "$FAIRGNE" report "$dir" --out "$tmp" >/dev/null
  for f in table.md runs.csv comparisons.csv; do
    if [ -f "$tmp/$f" ]; then cp "$tmp/$f" "$dir/$f"; fi
  done
  rm -rf "$tmp"
  echo "rederive: $dir"
done
