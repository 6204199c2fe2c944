"""Bad arguments raise a Python exception with a clear message; nothing crashes."""

import numpy as np
import pytest

import fairgne
from fairgne.epymarl import HospitalEnv


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(team="experts"), "unknown team `experts`, expected one of: specialists, equal, forced_coop"),
        (dict(task="defib"), "unknown task `defib`"),
        (dict(workload="busy"), "unknown workload `busy`"),
        (dict(episode_limit=0), "scenario field `episode_limit` must be in 1"),
    ],
)
def test_bad_scenarios(kwargs, match):
    for make in (fairgne.HospitalParallelEnv, fairgne.Env, lambda **k: fairgne.VecHospital(2, **k), HospitalEnv):
        with pytest.raises(ValueError, match=match):
            make(**kwargs)


def test_bad_render_mode_and_n_envs():
    with pytest.raises(ValueError, match="render_mode must be None or 'ansi'"):
        fairgne.HospitalParallelEnv(render_mode="human")
    with pytest.raises(ValueError, match="n_envs must be at least 1"):
        fairgne.VecHospital(0)
    with pytest.raises((ValueError, OverflowError, TypeError)):
        fairgne.VecHospital(-1)


def test_parallel_env_bad_actions():
    env = fairgne.HospitalParallelEnv()
    env.reset()
    with pytest.raises(ValueError, match="agent 1: action 10 is out of range 0..10"):
        env.step({"agent_0": 0, "agent_1": 10, "agent_2": 0})
    with pytest.raises(ValueError, match="agent 2: action -1 is out of range"):
        env.step({"agent_0": 0, "agent_1": 0, "agent_2": -1})
    with pytest.raises(ValueError, match="actions has no entry for agent_1"):
        env.step({"agent_0": 0, "agent_x": 0, "agent_2": 0})
    with pytest.raises(ValueError, match="exactly one action for each"):
        env.step({"agent_0": 0})
    with pytest.raises(ValueError, match="agent 0: action must be an integer"):
        env.step({"agent_0": "noop", "agent_1": 0, "agent_2": 0})
    with pytest.raises(ValueError, match="must be a dict"):
        env.step([0, 0, 0])
    # numpy integers are integers; a refused step changed nothing.
    _, _, _, _, infos = env.step({a: np.int64(0) for a in env.agents})
    assert env._env.t == 1


def test_stepping_after_the_end():
    env = fairgne.HospitalParallelEnv(episode_limit=1)
    env.reset()
    env.step({a: 0 for a in env.agents})
    with pytest.raises(RuntimeError, match="the episode is over; call reset"):
        env.step({a: 0 for a in env.possible_agents})
    ep = HospitalEnv(episode_limit=1)
    ep.reset()
    ep.step([0, 0, 0])
    with pytest.raises(RuntimeError, match="the episode is over"):
        ep.step([0, 0, 0])
    vec = fairgne.VecHospital(3, episode_limit=1, auto_reset=False)
    vec.step(np.zeros((3, 3), dtype=np.int64))
    with pytest.raises(RuntimeError, match="env 0: the episode is over"):
        vec.step(np.zeros((3, 3), dtype=np.int64))
    vec.reset([True, False, True])
    with pytest.raises(RuntimeError, match="env 1: the episode is over"):
        vec.step(np.zeros((3, 3), dtype=np.int64))


def test_vec_bad_actions_change_nothing():
    vec = fairgne.VecHospital(4)
    before = vec.obs.copy()
    with pytest.raises(ValueError, match=r"actions must have shape \(4, 3\), got \(4, 2\)"):
        vec.step(np.zeros((4, 2), dtype=np.int64))
    with pytest.raises(ValueError, match=r"actions must have shape \(4, 3\), got \(12,\)"):
        vec.step(np.zeros(12, dtype=np.int64))
    bad = np.zeros((4, 3), dtype=np.int64)
    bad[2, 1] = 11
    with pytest.raises(ValueError, match="env 2, agent 1: action 11 is out of range 0..10"):
        vec.step(bad)
    bad[2, 1] = -3
    with pytest.raises(ValueError, match="env 2, agent 1: action -3"):
        vec.step(bad)
    with pytest.raises(ValueError, match="integer array"):
        vec.step(np.zeros((4, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="mask must have 4 entries"):
        vec.reset([True])
    with pytest.raises(ValueError, match="env index 9"):
        vec.render(9)
    np.testing.assert_array_equal(vec.obs, before)


def test_epymarl_bad_arguments():
    with pytest.raises(ValueError, match=r"unknown argument\(s\): colour"):
        HospitalEnv(colour="x")
    env = HospitalEnv()
    env.reset()
    with pytest.raises(ValueError, match="expected 3 actions"):
        env.step([0, 0])
    with pytest.raises(ValueError, match="agent 0: action 12 is out of range"):
        env.step([12, 0, 0])
