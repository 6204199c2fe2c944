#!/usr/bin/env bash
# The MAPPO and IPPO updates against PyTorch on this machine, interleaved: each round runs
# bench/ppo_torch.py and then `cargo bench -p fairgne-learner --bench ppo_update` back to
# back and prints that round's ratios (PyTorch: best of 1 and 2 threads; fairgne: 1
# thread); the last lines are the medians over rounds. The machine is shared, so compare
# rounds, not runs.
#
# usage: bench/ppo_vs_torch.sh [ROUNDS] [ITERS]
#   PYTHON=/path/to/python (with torch installed; default python3)
set -euo pipefail
rounds=${1:-5}
iters=${2:-40}
python=${PYTHON:-python3}
cd "$(dirname "$0")/.."
bin=$(cargo bench -p fairgne-learner --bench ppo_update --no-run 2>&1 |
    sed -n 's/.*Executable .*(\(.*\))/\1/p' | tail -1)
declare -A all
for r in $(seq 1 "$rounds"); do
    torch_out=$("$python" bench/ppo_torch.py "$iters" 2>/dev/null)
    ours_out=$("$bin" "$iters")
    line="round $r:"
    for kind in mappo ippo; do
        torch=$(grep "^$kind:" <<<"$torch_out" | sed -n 's/.*median \([0-9.]*\) ms.*/\1/p' | sort -g | head -1)
        ours=$(grep "^$kind:" <<<"$ours_out" | sed -n 's/.*median \([0-9.]*\) ms.*/\1/p')
        ratio=$(awk -v t="$torch" -v o="$ours" 'BEGIN { printf "%.2f", t / o }')
        line="$line $kind torch $torch ms, fairgne $ours ms, ${ratio}x;"
        all[$kind]+="$ratio "
    done
    echo "$line"
done
for kind in mappo ippo; do
    tr ' ' '\n' <<<"${all[$kind]}" | grep . | sort -g |
        awk -v k="$kind" '{ a[NR] = $1 } END { m = (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2;
               printf "%s: median ratio over %d rounds: %.2fx (PyTorch ms / fairgne ms)\n", k, NR, m }'
done
