#!/usr/bin/env bash
# Copies a grid's runs into DEST the way committed results are kept, and writes its report:
#   results/collect-grid.sh GRID_OUT DEST [FAIRGNE]
# Each run folder DEST/runs/ROW/sSEED keeps config.toml, DONE, summary.json and its
# metrics as metrics.jsonl.gz (read as they are by `fairgne report` and `fairgne results`),
# and experiment.log gzipped where it says anything; never checkpoints or TensorBoard events.
# DEST/manifest.csv lists each run's config and metrics sha256 (of the uncompressed text):
# `sha256sum` of a rerun's files against it says whether the rerun is the same run.
set -euo pipefail
src=${1:?usage: collect-grid.sh GRID_OUT DEST [FAIRGNE]}
dest=${2:?usage: collect-grid.sh GRID_OUT DEST [FAIRGNE]}
bin=${3:-target/release/fairgne}
here=$(dirname "$0")
mkdir -p "$dest"
echo "row,seed,config_sha256,metrics_sha256" > "$dest/manifest.csv"
for d in "$src"/*/s*; do
  [ -f "$d/metrics.jsonl" ] || continue
  rel=${d#"$src"/}
  "$here/pack-run.sh" "$d" "$dest/runs/$rel"
  row=${rel%/s*}
  seed=${rel##*/s}
  echo "$row,$seed,$(sha256sum < "$d/config.toml" | cut -d' ' -f1),$(sha256sum < "$d/metrics.jsonl" | cut -d' ' -f1)" >> "$dest/manifest.csv"
done
cp "$src/grid.toml" "$dest/grid.toml"
mkdir -p "$dest/configs"
cp "$src"/configs/*.toml "$dest/configs/"
"$bin" report "$dest" --out "$dest"
