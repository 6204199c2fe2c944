#!/usr/bin/env python3
"""Per-evaluation learning curves of run folders as small CSVs.

usage: results/curves.py OUT_DIR RUN_DIR...   (one OUT_DIR/<run folder name>.csv per run)
"""
import json
import pathlib
import sys
import os

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from metrics_io import metrics_path, read_metrics  # noqa: E402,F401

COLS = ["env_steps", "success", "jfi", "lambda", "constraint_sat", "kkt_sat", "return", "length",
        "train_success", "train_jfi", "train_length", "loss", "wall_s"]
out = pathlib.Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
for d in map(pathlib.Path, sys.argv[2:]):
    rows = read_metrics(d)
    with open(out / f"{d.name}.csv", "w") as f:
        f.write(",".join(COLS) + "\n")
        for m in rows:
            f.write(",".join(f"{m[c]:.4g}" if isinstance(m[c], float) else str(m[c]) for c in COLS) + "\n")
