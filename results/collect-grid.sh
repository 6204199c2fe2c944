#!/usr/bin/env bash
# Copies a grid's small run files (DONE, config.toml, experiment.log, metrics.jsonl; not
# checkpoints or TensorBoard events) into DEST/runs and writes `fairgne report` into DEST:
#   results/collect-grid.sh GRID_OUT DEST [FAIRGNE]
# (results/constraint, results/constraint-ablation were made this way).
set -euo pipefail
src=${1:?usage: collect-grid.sh GRID_OUT DEST [FAIRGNE]}
dest=${2:?usage: collect-grid.sh GRID_OUT DEST [FAIRGNE]}
bin=${3:-target/release/fairgne}
mkdir -p "$dest"
for d in "$src"/*/s*; do
  [ -f "$d/metrics.jsonl" ] || continue
  rel=${d#"$src"/}
  mkdir -p "$dest/runs/$rel"
  for f in DONE config.toml experiment.log metrics.jsonl; do
    [ -f "$d/$f" ] && cp "$d/$f" "$dest/runs/$rel/"
  done
done
cp "$src/grid.toml" "$dest/grid.toml"
"$bin" report "$src" --out "$dest"
