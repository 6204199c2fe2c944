#!/usr/bin/env python3
"""How often a QMIX run's evaluation collapses (success < 0.5), by env steps, over every
committed 700k-step QMIX run in results/ but the Gini-50 rows (which never learn the task):
    python3 results/qmix_dips.py
Issue #24: the final evaluation of a QMIX cell is one snapshot, and late collapses make it
miss whatever the dual does."""
import collections
import glob
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from metrics_io import read_metrics  # noqa: E402

buckets = collections.defaultdict(list)
runs = 0
for f in sorted(glob.glob("results/*/runs/*/s*/metrics.jsonl*")):
    if "gini" in f:
        continue
    rows = read_metrics(f)
    rows = [r for r in rows if "success" in r]
    if not rows or not 690_000 <= rows[-1]["env_steps"] <= 710_000:
        continue
    runs += 1
    for r in rows:
        buckets[r["env_steps"] // 25_000].append(r["success"])
print(f"{runs} QMIX runs of 700k steps")
print("env steps   mean success   share of evaluations with success < 0.5   evaluations")
for k in sorted(buckets):
    v = buckets[k]
    print(f"{k * 25:>5}k       {sum(v) / len(v):.3f}          {sum(x < 0.5 for x in v) / len(v):.3f}"
          f"                               {len(v)}")
