#!/usr/bin/env bash
# Two fairgne binaries train the same cells and must write the same metrics.jsonl (the
# wall-clock keys aside, bench/same_runs.py); then AFTER resumes a run of
# half the steps to the full length and must equal its own straight run. For a change that
# claims to leave every run as it was (issue #44's target memo).
#
# usage: bench/same_results.sh BEFORE AFTER [T_MAX]   (default 60000; one thread each, in turn)
#   CONFIGS="a b"  cells (default: fair-gne-tau-0.85 and
#                  fair-gne-chance-lr-decay-margin-target-100-tau-0.85), seed 1
set -euo pipefail
before=$1 after=$2 t=${3:-60000}
configs=${CONFIGS:-fair-gne-tau-0.85 fair-gne-chance-lr-decay-margin-target-100-tau-0.85}
cd "$(dirname "$0")/.."
work=$(mktemp -d "${TMPDIR:-/tmp}/same-results.XXXXXX")
trap 'rm -rf "$work"' EXIT
train() { "$1" train --in-process --config "$2" --seed 1 --threads 1 --quiet --run-dir "$3" "${@:4}"; }
fail=0
for c in $configs; do
    train "$before" "$c" "$work/$c-before" --t-max "$t"
    train "$after" "$c" "$work/$c-after" --t-max "$t"
    echo -n "$c, $t steps, before vs after: "
    bench/same_runs.py "$work/$c-before" "$work/$c-after" || fail=1
    train "$after" "$c" "$work/$c-resumed" --t-max $((t / 2))
    "$after" train --in-process --resume --run-dir "$work/$c-resumed" --t-max "$t" --threads 1 --quiet
    echo -n "$c, $((t / 2)) then resumed to $t vs straight $t (after): "
    bench/same_runs.py "$work/$c-resumed" "$work/$c-after" || fail=1
done
exit $fail
