"""Env steps/s from Python: one HospitalParallelEnv, VecHospital with 1, 64 and 1024
environments, and a pure-Python reference of the per-step work a Python env must do at
the least (building the ParallelEnv dicts around precomputed arrays), all with random
masked actions drawn with numpy.

    python python/bench/bench_env.py [--reps 5] [--steps 20000]

Prints the median over the repetitions of each. An env step is one round of all three
agents (a VecHospital call with N envs is N env steps).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import fairgne


def masked_choice(rng: np.random.Generator, avail: np.ndarray) -> np.ndarray:
    """One uniformly random available action per row of `avail` (…, 10) of 0/1:
    argmax of uniform noise on the available entries (vectorised, no Python loop)."""
    noise = rng.random(avail.shape, dtype=np.float32) * avail
    return noise.argmax(axis=-1)


def bench_parallel(steps: int, rng: np.random.Generator) -> float:
    env = fairgne.HospitalParallelEnv()
    a0, a1, a2 = env.possible_agents
    _, infos = env.reset()
    # The uniform draws come from numpy in one block; per step each agent takes the
    # floor(u · k)-th of its k available actions (what `Discrete.sample(mask)` does, without
    # its per-call overhead).
    u = rng.random((steps, 3))
    t0 = time.perf_counter()
    for t in range(steps):
        act = []
        for i, a in enumerate((a0, a1, a2)):
            ok = infos[a]["action_mask"].nonzero()[0]
            act.append(ok[int(u[t, i] * len(ok))])
        _, _, _, _, infos = env.step({a0: act[0], a1: act[1], a2: act[2]})
        if not env.agents:
            _, infos = env.reset()
    return steps / (time.perf_counter() - t0)


def bench_parallel_env_only(steps: int, rng: np.random.Generator) -> float:
    """The env alone: actions drawn ahead uniformly from all 10 (a masked-out one runs as
    noop, as the rules say), so the loop holds no sampling."""
    env = fairgne.HospitalParallelEnv()
    env.reset()
    names = env.possible_agents
    block = [dict(zip(names, map(int, row))) for row in rng.integers(0, 10, (4096, 3))]
    t0 = time.perf_counter()
    for t in range(steps):
        env.step(block[t & 4095])
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - t0)


def bench_vec(n: int, steps: int, rng: np.random.Generator) -> float:
    vec = fairgne.VecHospital(n, auto_reset=True)
    calls = max(1, steps // n)
    t0 = time.perf_counter()
    for _ in range(calls):
        vec.step(masked_choice(rng, vec.avail))
    return calls * n / (time.perf_counter() - t0)


def bench_vec_env_only(n: int, steps: int, rng: np.random.Generator) -> float:
    vec = fairgne.VecHospital(n, auto_reset=True)
    block = rng.integers(0, 10, (8, n, 3))
    calls = max(1, steps // n)
    t0 = time.perf_counter()
    for c in range(calls):
        vec.step(block[c & 7])
    return calls * n / (time.perf_counter() - t0)


def bench_python_dicts(steps: int) -> float:
    """The floor of a Python-side ParallelEnv: only the five dicts and the per-agent
    arrays it must return each step, no simulation at all."""
    agents = ["agent_0", "agent_1", "agent_2"]
    obs = np.zeros((3, 73), dtype=np.float32)
    mask = np.ones((3, 10), dtype=np.int8)
    w = np.zeros(3, dtype=np.int64)
    t0 = time.perf_counter()
    for _ in range(steps):
        o = {a: obs[i].copy() for i, a in enumerate(agents)}
        r = {a: 0.0 for a in agents}
        te = {a: False for a in agents}
        tr = {a: False for a in agents}
        inf = {
            a: {"action_mask": mask[i].copy(), "workloads": w.copy(), "jfi": 1.0, "gini": 0.0, "success": False, "invalid": False}
            for i, a in enumerate(agents)
        }
        (o, r, te, tr, inf)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--steps", type=int, default=50_000, help="env steps per repetition")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    rows = [
        ("HospitalParallelEnv, random masked (numpy)", lambda: bench_parallel(args.steps, rng)),
        ("HospitalParallelEnv, env only (actions drawn ahead)", lambda: bench_parallel_env_only(args.steps, rng)),
        ("python dicts only (floor of a Python env)", lambda: bench_python_dicts(args.steps)),
    ]
    for n in (1, 64, 1024):
        steps = args.steps * (20 if n > 1 else 1)
        rows.append((f"VecHospital({n}), random masked (numpy)", lambda n=n, s=steps: bench_vec(n, s, rng)))
        rows.append((f"VecHospital({n}), env only (actions drawn ahead)", lambda n=n, s=steps: bench_vec_env_only(n, s, rng)))
    for name, f in rows:
        f()  # warm-up
        xs = [f() for _ in range(args.reps)]
        print(f"{name:<52} {statistics.median(xs):>12,.0f} steps/s  (min {min(xs):,.0f}, max {max(xs):,.0f})")


if __name__ == "__main__":
    main()
