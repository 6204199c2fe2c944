#!/usr/bin/env bash
# Trains configs for 700k env steps (specialists team, rescue-breath task), seeds 1-3, two
# runs at a time (one thread each: two cores), then writes the CSV. Each run is resumable:
# rerunning this script continues every unfinished run from its last checkpoint and skips
# finished ones.
#   cargo build --release -p fairgne && nohup results/run_learner_700k.sh > runs/learner-700k.log 2>&1 &
# Variables: CONFIGS (built-in names or TOML paths; default "qmix fair-gne-tau-0.85"),
# SEEDS ("1 2 3"), OUT (runs/learner-700k), CSV (results/learner-700k.csv), BIN.
#   CONFIGS="results/configs/fair-gne-tau-0.85-tat.toml results/configs/qmix-tat.toml" \
#     OUT=runs/learner-700k-tat CSV=results/learner-700k-tat.csv results/run_learner_700k.sh
set -u
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/fairgne}
OUT=${OUT:-runs/learner-700k}
CSV=${CSV:-results/learner-700k.csv}
SEEDS=${SEEDS:-"1 2 3"}
CONFIGS=${CONFIGS:-"qmix fair-gne-tau-0.85"}
mkdir -p "$OUT"

train() {
  local cfg=$1 seed=$2
  local name
  name=$(basename "$cfg" .toml)
  local dir="$OUT/$name-s$seed"
  if [ -f "$dir/checkpoint.bin" ]; then
    "$BIN" train --in-process --resume --run-dir "$dir" --threads 1 --quiet >> "$dir.log" 2>&1
  else
    rm -rf "$dir" # interrupted before its first checkpoint: start it again
    "$BIN" train --in-process --config "$cfg" --seed "$seed" --run-dir "$dir" --threads 1 --quiet > "$dir.log" 2>&1
  fi
  echo "$(date -u +%FT%TZ) finished $name seed $seed (exit $?)"
}

jobs=()
for seed in $SEEDS; do
  for cfg in $CONFIGS; do
    jobs+=("$cfg $seed")
  done
done
i=0
while [ $i -lt ${#jobs[@]} ]; do
  # shellcheck disable=SC2086
  train ${jobs[$i]} &
  if [ $((i + 1)) -lt ${#jobs[@]} ]; then
    # shellcheck disable=SC2086
    train ${jobs[$((i + 1))]} &
  fi
  wait
  i=$((i + 2))
done
python3 results/collect.py "$OUT" > "$CSV"
echo "$(date -u +%FT%TZ) wrote $CSV"
