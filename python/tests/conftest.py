"""Shared helpers: the `fairgne` binary the Python API is checked against, and random
masked action sequences."""

from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def fairgne_bin() -> pathlib.Path:
    """`$FAIRGNE_BIN`, else the workspace's debug build (scripts/test builds it first).
    Missing is a failure, not a skip: these tests are the point of the suite."""
    path = pathlib.Path(os.environ.get("FAIRGNE_BIN", REPO / "target" / "debug" / "fairgne"))
    if not path.is_file():
        pytest.fail(f"{path} not found: build it with `cargo build -p fairgne` or set FAIRGNE_BIN")
    return path


def random_masked(rng: np.random.Generator, avail: np.ndarray) -> list[int]:
    """One uniformly random available action per agent (avail: 3 × 10 of 0/1)."""
    return [int(rng.choice(np.flatnonzero(m))) for m in avail]
