#!/usr/bin/env python3
"""Compares two run folders' metrics.jsonl line by line, ignoring the wall-clock keys
(updates_per_s, env_steps_per_s, wall_s, at any depth). Exit 0 when identical.

usage: bench/same_runs.py RUN_A RUN_B
"""
import json
import sys

WALL = {"updates_per_s", "env_steps_per_s", "wall_s"}


def strip(v):
    if isinstance(v, dict):
        return {k: strip(x) for k, x in v.items() if k not in WALL}
    if isinstance(v, list):
        return [strip(x) for x in v]
    return v


def lines(run):
    with open(f"{run}/metrics.jsonl") as f:
        return [strip(json.loads(line)) for line in f if line.strip()]


a, b = lines(sys.argv[1]), lines(sys.argv[2])
evals = sum(1 for x in a if "eval" in x)
if a == b:
    print(f"same: {len(a)} lines ({evals} with evaluations), wall-clock keys ignored")
    sys.exit(0)
for i, (x, y) in enumerate(zip(a, b)):
    if x != y:
        keys = sorted(k for k in set(x) | set(y) if x.get(k) != y.get(k))
        print(f"differ at line {i + 1}: keys {keys}")
        break
else:
    print(f"differ in length: {len(a)} vs {len(b)} lines")
sys.exit(1)
