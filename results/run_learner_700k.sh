#!/usr/bin/env bash
# Trains `qmix` and `fair-gne-tau-0.85` (specialists team, rescue-breath task) for 700k
# env steps, seeds 1-3, two runs at a time (one thread each: two cores), then writes
# results/learner-700k.csv. Each run is resumable: rerunning this script continues every
# unfinished run from its last checkpoint and skips finished ones.
#   cargo build --release -p fairgne && nohup results/run_learner_700k.sh > runs/learner-700k.log 2>&1 &
set -u
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/fairgne}
OUT=${OUT:-runs/learner-700k}
SEEDS=${SEEDS:-"1 2 3"}
mkdir -p "$OUT"

train() {
  local cfg=$1 seed=$2 dir="$OUT/$1-s$2"
  if [ -f "$dir/checkpoint.bin" ]; then
    "$BIN" train --in-process --resume --run-dir "$dir" --threads 1 >> "$dir.log" 2>&1
  else
    rm -rf "$dir" # interrupted before its first checkpoint: start it again
    "$BIN" train --in-process --config "$cfg" --seed "$seed" --run-dir "$dir" --threads 1 > "$dir.log" 2>&1
  fi
  echo "$(date -u +%FT%TZ) finished $cfg seed $seed (exit $?)"
}

for seed in $SEEDS; do
  train qmix "$seed" &
  train fair-gne-tau-0.85 "$seed" &
  wait
done
python3 results/collect.py "$OUT" > results/learner-700k.csv
echo "$(date -u +%FT%TZ) wrote results/learner-700k.csv"
