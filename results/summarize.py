#!/usr/bin/env python3
"""Mean ± std over seeds of the final evaluation (and of the last 5 evaluations) of finished run folders.

usage: results/summarize.py RUN_ROOT...   (run folders named <config>-s<seed>, with metrics.jsonl)
"""
import collections
import json
import pathlib
import statistics
import sys
import tomllib
import os

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from metrics_io import metrics_path, read_metrics  # noqa: E402,F401

KEYS = ["success", "jfi", "lambda", "constraint_sat", "kkt_sat", "wall_s"]


def fmt(xs):
    if len(xs) == 1:
        return f"{xs[0]:.2f}"
    return f"{statistics.mean(xs):.2f} ± {statistics.stdev(xs):.2f}"


groups = collections.defaultdict(list)
unfinished = []
for root in map(pathlib.Path, sys.argv[1:]):
    for d in sorted(p for p in root.iterdir() if metrics_path(p)):
        rows = read_metrics(d)
        t_max = tomllib.loads((d / "config.toml").read_text())["run"]["t_max"]
        name, _, seed = d.name.rpartition("-s")
        if not rows or rows[-1]["env_steps"] < t_max:
            unfinished.append(f"{d.name} ({rows[-1]['env_steps'] // 1000 if rows else 0}k of {t_max // 1000}k)")
            continue
        groups[name].append((seed, rows))

print("| config | seeds (env steps) | success | JFI | λ | constraint sat | KKT sat | success, last 5 evals | JFI, last 5 evals | wall s |")
print("|---|---|---|---|---|---|---|---|---|---|")
for name, runs in groups.items():
    final = {k: [r[-1][k] for _, r in runs] for k in KEYS}
    last5 = {k: [statistics.mean(m[k] for m in r[-5:]) for _, r in runs] for k in ["success", "jfi"]}
    seeds = ", ".join(f"{s} ({r[-1]['env_steps'] // 1000}k)" for s, r in runs)
    print(f"| {name} | {seeds} | {fmt(final['success'])} | {fmt(final['jfi'])} | {fmt(final['lambda'])} | "
          f"{fmt(final['constraint_sat'])} | {fmt(final['kkt_sat'])} | {fmt(last5['success'])} | {fmt(last5['jfi'])} | "
          f"{fmt(final['wall_s'])} |")
if unfinished:
    print()
    print("Not finished (left out of the table): " + ", ".join(unfinished))
