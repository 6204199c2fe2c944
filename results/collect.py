#!/usr/bin/env python3
"""Final evaluation of every run folder under DIR as results/learner-700k.csv rows.

usage: results/collect.py runs/learner-700k > results/learner-700k.csv
A run folder is <config>-s<seed>/ with metrics.jsonl; runs that have not reached
their t_max are listed with the last evaluation so far and noted on stderr.
"""
import json
import pathlib
import sys
import tomllib
import os

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from metrics_io import metrics_path, read_metrics  # noqa: E402,F401

root = pathlib.Path(sys.argv[1])
print("config,seed,env_steps,success,jfi,lambda,constraint_sat,kkt_sat,wall_s")
for d in sorted(p for p in root.iterdir() if metrics_path(p)):
    lines = read_metrics(d)
    if not lines:
        continue
    m = lines[-1]
    cfg = tomllib.loads((d / "config.toml").read_text())
    name, _, seed = d.name.rpartition("-s")
    if m["env_steps"] < cfg["run"]["t_max"]:
        print(f"note: {d.name} is unfinished ({m['env_steps']} of {cfg['run']['t_max']} env steps)", file=sys.stderr)
    print(f"{name},{seed},{m['env_steps']},{m['success']:.3f},{m['jfi']:.4f},{m['lambda']:.3f},"
          f"{m['constraint_sat']:.3f},{m['kkt_sat']:.3f},{m['wall_s']:.0f}")
