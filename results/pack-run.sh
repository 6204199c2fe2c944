#!/usr/bin/env bash
# One run folder as committed results keep it:  results/pack-run.sh RUN DEST
# config.toml, DONE and summary.json as they are; metrics.jsonl gzipped
# (metrics.jsonl.gz, `gzip -9 -n`: the same bytes every time); experiment.log gzipped
# where it is not empty; nothing else (no checkpoint, TensorBoard events or service logs).
set -euo pipefail
src=${1:?usage: pack-run.sh RUN DEST}
dest=${2:?usage: pack-run.sh RUN DEST}
mkdir -p "$dest"
for f in config.toml DONE summary.json; do
  if [ -f "$src/$f" ]; then cp "$src/$f" "$dest/"; fi
done
gzip -9 -n -c "$src/metrics.jsonl" > "$dest/metrics.jsonl.gz"
if [ -s "$src/experiment.log" ]; then gzip -9 -n -c "$src/experiment.log" > "$dest/experiment.log.gz"; fi
