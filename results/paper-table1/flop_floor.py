"""The Table 1 grid's update arithmetic, estimated from its runs' metrics, and the wall time
it needs at the core's FMA peak (the floor no implementation of the same arithmetic beats).

    python3 results/paper-table1/flop_floor.py results/paper-table1/runs [PEAK_GFLOPS]

Per run: each 10k-step interval's mean episode length (from `episodes` and `env_steps`), a
FIFO replay of 5000 episodes sampled uniformly, 32 episodes per update and one update per
episode once 32 are stored (the QMIX defaults); the update's FLOPs per valid transition are
the roofline bench's count for a full batch (1.63 GFLOP for 32 x 50 transitions;
`ROOFLINE=only cargo bench -p fairgne-learner --bench qmix_update`), the packed update's
cost being proportional to its valid transitions. PEAK_GFLOPS defaults to 90, the
single-core f32 FMA peak that bench read on this machine type (AMD EPYC, AVX-512) in
the sixth session; it read 128 in the seventh.
"""

import collections
import glob
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from metrics_io import read_metrics  # noqa: E402

FLOP_PER_TRANSITION = 1.63e9 / 1600
BUFFER, BATCH = 5000, 32


def run_flops(metrics):
    """Valid transitions summed over every update, and the number of updates."""
    buf, buf_sum, sampled, updates = collections.deque(), 0.0, 0.0, 0
    for a, b in zip(metrics, metrics[1:]):
        episodes = b["episodes"] - a["episodes"]
        if episodes <= 0:
            continue
        length = (b["env_steps"] - a["env_steps"]) / episodes
        for _ in range(episodes):
            buf.append(length)
            buf_sum += length
            if len(buf) > BUFFER:
                buf_sum -= buf.popleft()
            if len(buf) >= BATCH:
                sampled += BATCH * buf_sum / len(buf)
                updates += 1
    return sampled, updates


def main():
    root = sys.argv[1]
    peak = float(sys.argv[2]) * 1e9 if len(sys.argv) > 2 else 90e9
    total = 0.0
    for d in sorted(glob.glob(root + "/*/s*")):
        metrics = read_metrics(d)
        sampled, updates = run_flops(metrics)
        flops = sampled * FLOP_PER_TRANSITION
        total += flops
        wall = metrics[-1]["wall_s"]
        print(
            f"{d[len(root) + 1:]:<24} updates {updates:6d} (run {metrics[-1]['updates']:6d})"
            f"  {sampled / updates:6.1f} transitions/update  {flops / 1e12:5.1f} TFLOP"
            f"  at peak {flops / peak:4.0f} s  wall {wall:5.0f} s"
            f"  ({100 * flops / peak / wall:2.0f} % of peak)"
        )
    print(
        f"total {total / 1e12:.0f} TFLOP: {total / peak / 2 / 60:.1f} min on 2 cores at "
        f"{peak / 1e9:.0f} GFLOP/s each"
    )


if __name__ == "__main__":
    main()
