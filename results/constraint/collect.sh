#!/usr/bin/env bash
# Copies a constraint grid's small files (not checkpoints or TensorBoard events) into
# results/constraint/runs and writes the report: results/constraint/collect.sh GRID_OUT [FAIRGNE]
set -euo pipefail
src=${1:?usage: collect.sh GRID_OUT [FAIRGNE]}
bin=${2:-target/release/fairgne}
here=$(cd "$(dirname "$0")" && pwd)
for d in "$src"/*/s*; do
  [ -f "$d/metrics.jsonl" ] || continue
  rel=${d#"$src"/}
  mkdir -p "$here/runs/$rel"
  for f in DONE config.toml experiment.log metrics.jsonl; do
    [ -f "$d/$f" ] && cp "$d/$f" "$here/runs/$rel/"
  done
done
cp "$src/grid.toml" "$here/grid.toml"
"$bin" report "$src" --out "$here"
