#!/usr/bin/env python3
"""An independent implementation of shared/design/jobs.md (FEN's job scheduling), written
from the specification alone, in another language and without the Rust crate's code, and
speaking the reference interface of §15 on stdin/stdout. cli/tests/jobs_cli.rs runs it
against `fairgne env replay --env jobs` step for step.

Usage: jobs_ref.py [--episode-limit N] [--no-extras]
"""
import json
import math
import sys

MASK = (1 << 64) - 1
N = 4
MOVES = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]  # stay, x-, x+, y-, y+


class SplitMix64:
    def __init__(self, seed):
        self.state = seed

    def next_u64(self):
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        return z ^ (z >> 31)

    def below(self, m):
        zone = (1 << 64) - ((1 << 64) % m)
        while True:
            v = self.next_u64()
            if v < zone:
                return v % m


def inside(x, y):
    return 0 <= x <= 4 and 0 <= y <= 4


def jfi(w):
    s1, s2 = sum(w), sum(v * v for v in w)
    return 1.0 if s1 == 0 else (s1 * s1) / (N * s2)


def cv(w):
    s1, s2 = sum(w), sum(v * v for v in w)
    if s1 == 0:
        return 0.0
    return math.sqrt((N * (N * s2 - s1 * s1)) / ((N - 1) * s1 * s1))


class Env:
    def __init__(self, limit, extras):
        self.T, self.extras = limit, extras
        self.started = False

    def reset(self, seed):
        g = SplitMix64(seed)
        rx = 1 + g.below(3)
        ry = 1 + g.below(3)
        self.R = (rx, ry)
        self.P = []
        for _ in range(N):
            while True:
                c = g.below(25)
                cell = (c // 5, c % 5)
                if cell not in self.P:
                    break
            self.P.append(cell)
        self.t, self.w, self.started = 0, [0] * N, True
        return self.report("reset", [False] * N, [0.0] * N)

    def step(self, acts):
        if not self.started:
            return {"error": "step before the first reset"}
        if self.t == self.T:
            return {"error": "step after truncation"}
        start = list(self.P)
        blocked = set(self.P)
        for i, a in enumerate(acts):
            if a == 0:
                continue
            q = (self.P[i][0] + MOVES[a][0], self.P[i][1] + MOVES[a][1])
            if inside(*q) and q not in blocked:
                self.P[i] = q
                blocked.add(q)
        self.t += 1
        rewards = [1.0 if p == self.R else 0.0 for p in self.P]
        for i in range(N):
            if self.P[i] == self.R:
                self.w[i] += 1
        return self.report("step", [self.P[i] != start[i] for i in range(N)], rewards)

    def utilities(self, t):
        return [0.0 if t == 0 else w / t for w in self.w]

    def extra_values(self):
        return self.utilities(self.t) + [self.t / self.T]

    def observation(self, i):
        x, y = self.P[i]
        rx, ry = self.R
        o = [x / 4, y / 4, (rx - x + 4) / 8, (ry - y + 4) / 8]
        for a in (-1, 0, 1):
            for b in (-1, 0, 1):
                c = (x + a, y + b)
                o.append(1.0 if (not inside(*c) or c in self.P) else 0.0)
        return o + (self.extra_values() if self.extras else [])

    def avail(self, i):
        x, y = self.P[i]
        out = [1]
        for dx, dy in MOVES[1:]:
            q = (x + dx, y + dy)
            out.append(1 if inside(*q) and q not in self.P else 0)
        return out

    def report(self, event, moved, rewards):
        state = []
        for x, y in self.P:
            state += [x / 4, y / 4]
        state += [self.R[0] / 4, self.R[1] / 4]
        if self.extras:
            state += self.extra_values()
        occ = self.P.index(self.R) if self.R in self.P else -1
        truncated = self.t == self.T
        episode = None
        if truncated:
            u = self.utilities(self.T)
            episode = {
                "length": self.T,
                "utilization": sum(self.w) / self.T,
                "utilities": u,
                "min_utility": min(u),
                "max_utility": max(u),
                "cv": cv(self.w),
                "jfi": jfi(self.w),
            }
        return {
            "event": event,
            "t": self.t,
            "positions": [list(p) for p in self.P],
            "resource": list(self.R),
            "occupant": occ,
            "moved": moved,
            "rewards": rewards,
            "team_reward": sum(rewards),
            "obs": [self.observation(i) for i in range(N)],
            "state": state,
            "avail": [self.avail(i) for i in range(N)],
            "workloads": list(self.w),
            "utilization": 0.0 if self.t == 0 else sum(self.w) / self.t,
            "jfi": jfi(self.w),
            "cv": cv(self.w),
            "terminated": False,
            "truncated": truncated,
            "episode": episode,
        }


def answer(env, raw):
    """The reply to one input line (bytes): a dict, None for no output, "quit"."""
    try:
        line = raw.decode("utf-8")
    except UnicodeDecodeError:
        return {"error": "not UTF-8"}
    tokens = [t for t in line.strip(" \t\r\n").replace("\t", " ").split(" ") if t]
    if not tokens or tokens[0].startswith("#"):
        return None
    cmd, args = tokens[0], tokens[1:]
    if cmd == "quit":
        return "quit" if not args else {"error": "quit takes no arguments"}
    if cmd == "reset":
        if len(args) != 1:
            return {"error": "reset takes one argument"}
        s = args[0]
        if not all(ch in "0123456789" for ch in s) or int(s) >= 1 << 64:
            return {"error": "bad seed"}
        return env.reset(int(s))
    if cmd == "step":
        if len(args) != N:
            return {"error": "step takes four arguments"}
        if not all(len(a) == 1 and a in "01234" for a in args):
            return {"error": "bad action"}
        return env.step([int(a) for a in args])
    return {"error": "unknown command"}


def main(argv):
    limit, extras = 1000, True
    i = 0
    while i < len(argv):
        if argv[i] == "--episode-limit":
            limit = int(argv[i + 1])
            i += 2
        elif argv[i] == "--no-extras":
            extras = False
            i += 1
        else:
            sys.exit(f"unknown option {argv[i]}")
    env = Env(limit, extras)
    for raw in sys.stdin.buffer:
        out = answer(env, raw)
        if out == "quit":
            break
        if out is not None:
            sys.stdout.write(json.dumps(out, separators=(",", ":")) + "\n")
            sys.stdout.flush()


if __name__ == "__main__":
    main(sys.argv[1:])
