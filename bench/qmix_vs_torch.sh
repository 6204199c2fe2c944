#!/usr/bin/env bash
# The QMIX update against PyTorch on this machine, interleaved: each round runs
# bench/qmix_torch.py and then `cargo bench -p fairgne-learner --bench qmix_update`
# back to back, and prints that round's ratio (best of 1 and 2 threads on each side,
# full 32 x 50 x 3 batch, dense inputs); the last line is the median over rounds. The
# machine is shared, so a single run means little: compare rounds, not runs.
#
# usage: bench/qmix_vs_torch.sh [ROUNDS] [ITERS]
#   PYTHON=/path/to/python (with torch installed; default python3)
set -euo pipefail
rounds=${1:-5}
iters=${2:-40}
python=${PYTHON:-python3}
cd "$(dirname "$0")/.."
cargo bench -p fairgne-learner --bench qmix_update --no-run 2>/dev/null
bin=$(cargo bench -p fairgne-learner --bench qmix_update --no-run 2>&1 |
    sed -n 's/.*Executable .*(\(.*\))/\1/p' | tail -1)
ratios=()
for r in $(seq 1 "$rounds"); do
    torch=$("$python" bench/qmix_torch.py "$iters" 2>/dev/null |
        sed -n 's/.*median \([0-9.]*\) ms.*/\1/p' | sort -g | head -1)
    ours=$("$bin" "$iters" | grep 'dense inputs' |
        sed -n 's/.*median \([0-9.]*\) ms.*/\1/p' | sort -g | head -1)
    ratio=$(awk -v t="$torch" -v o="$ours" 'BEGIN { printf "%.2f", t / o }')
    echo "round $r: torch $torch ms, fairgne $ours ms, ratio ${ratio}x"
    ratios+=("$ratio")
done
printf '%s\n' "${ratios[@]}" | sort -g |
    awk '{ a[NR] = $1 } END { m = (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2;
           printf "median ratio over %d rounds: %.2fx (PyTorch ms / fairgne ms)\n", NR, m }'
