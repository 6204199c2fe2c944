"""The Python API against `fairgne env replay` (the reference interface other
implementations are checked against) on the same action sequences."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

import fairgne
from fairgne.epymarl import HospitalEnv

from conftest import random_masked

AGENTS = ["agent_0", "agent_1", "agent_2"]


def episodes_of_random_masked_actions(env_kwargs, n_episodes, seed):
    """Plays random masked actions through the ParallelEnv; returns the action sequences
    and what the env reported (reset and every round)."""
    rng = np.random.default_rng(seed)
    env = fairgne.HospitalParallelEnv(**env_kwargs)
    actions, seen = [], []
    for _ in range(n_episodes):
        obs, infos = env.reset()
        ep_actions = []
        ep = [dict(obs=[obs[a] for a in AGENTS], avail=[infos[a]["action_mask"] for a in AGENTS])]
        while env.agents:
            a = random_masked(rng, np.stack([infos[x]["action_mask"] for x in AGENTS]))
            ep_actions.append(a)
            obs, rew, term, trunc, infos = env.step(dict(zip(AGENTS, a)))
            ep.append(
                dict(
                    obs=[obs[x] for x in AGENTS],
                    avail=[infos[x]["action_mask"] for x in AGENTS],
                    reward=rew["agent_0"],
                    terminated=term["agent_0"],
                    truncated=trunc["agent_0"],
                    workloads=list(infos["agent_0"]["workloads"]),
                    jfi=infos["agent_0"]["jfi"],
                    gini=infos["agent_0"]["gini"],
                    success=infos["agent_0"]["success"],
                    invalid=[int(infos[x]["invalid"]) for x in AGENTS],
                )
            )
        actions.append(ep_actions)
        seen.append(ep)
    return actions, seen


def replay(fairgne_bin, actions, flags, tmp_path=None):
    text = "".join(json.dumps({"actions": a}) + "\n" for a in actions)
    out = subprocess.run(
        [fairgne_bin, "env", "replay", *flags], input=text, check=True, capture_output=True, text=True
    ).stdout
    lines = [json.loads(l) for l in out.splitlines()]
    by_episode = {}
    for l in lines:
        by_episode.setdefault(l["episode"], []).append(l)
    return [by_episode[i] for i in range(len(actions))]


CASES = [
    (dict(), []),
    (dict(team="equal", workload="actions"), ["--team", "equal", "--workload", "actions"]),
    (dict(team="forced_coop", task="cpr", extras=False), ["--team", "forced_coop", "--task", "cpr", "--no-extras"]),
]


@pytest.mark.parametrize("kwargs,flags", CASES)
def test_parallel_env_equals_replay(fairgne_bin, kwargs, flags):
    actions, seen = episodes_of_random_masked_actions(kwargs, 12, seed=len(flags))
    ref = replay(fairgne_bin, actions, flags)
    rounds = 0
    for ep_seen, ep_ref in zip(seen, ref):
        assert len(ep_seen) == len(ep_ref)
        for s, r in zip(ep_seen, ep_ref):
            # JSON floats of f32 observations round-trip exactly through float32.
            np.testing.assert_array_equal(np.stack(s["obs"]), np.asarray(r["obs"], dtype=np.float32))
            np.testing.assert_array_equal(np.stack(s["avail"]), np.asarray(r["avail"]))
            if "reward" in s:
                rounds += 1
                assert s["reward"] == r["reward"]
                for k in ["terminated", "truncated", "workloads", "jfi", "gini", "success", "invalid"]:
                    assert s[k] == r[k], k
    assert rounds > 12


def test_some_episodes_end_by_the_goal(fairgne_bin):
    # cpr with equal skills is reached by random masked play now and then: the
    # terminated path (not only truncation) is compared too.
    actions, seen = episodes_of_random_masked_actions(dict(task="cpr", team="equal"), 40, seed=5)
    assert any(ep[-1]["terminated"] for ep in seen)
    ref = replay(fairgne_bin, actions, ["--task", "cpr", "--team", "equal"])
    for ep_seen, ep_ref in zip(seen, ref):
        assert [s["reward"] for s in ep_seen[1:]] == [r["reward"] for r in ep_ref[1:]]
        assert ep_seen[-1]["terminated"] == ep_ref[-1]["terminated"]


def test_epymarl_env_equals_replay(fairgne_bin):
    actions, _ = episodes_of_random_masked_actions(dict(), 6, seed=11)
    ref = replay(fairgne_bin, actions, [])
    env = HospitalEnv(truncation_as_terminal=False, full_info=True)
    for ep_actions, ep_ref in zip(actions, ref):
        obs, _ = env.reset()
        np.testing.assert_array_equal(np.stack(obs), np.asarray(ep_ref[0]["obs"], dtype=np.float32))
        for a, r in zip(ep_actions, ep_ref[1:]):
            obs, reward, terminated, truncated, info = env.step(a)
            assert reward == r["reward"]
            assert (terminated, truncated) == (r["terminated"], r["truncated"])
            assert info["episode_limit"] == r["truncated"]
            assert info["workloads"] == r["workloads"]
            assert (info["jfi"], info["gini"], info["success"]) == (r["jfi"], r["gini"], float(r["success"]))
            assert info["invalid"] == [bool(x) for x in r["invalid"]]
            np.testing.assert_array_equal(np.stack(obs), np.asarray(r["obs"], dtype=np.float32))
            np.testing.assert_array_equal(np.asarray(env.get_avail_actions()), np.asarray(r["avail"]))
            np.testing.assert_array_equal(env.get_state(), np.asarray(r["obs"], dtype=np.float32).reshape(-1))
