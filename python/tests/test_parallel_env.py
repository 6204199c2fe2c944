import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import fairgne


@pytest.mark.parametrize("team", ["specialists", "equal", "forced_coop"])
@pytest.mark.parametrize("extras", [True, False])
def test_parallel_api_test_passes_without_warnings(team, extras):
    env = fairgne.HospitalParallelEnv(team=team, extras=extras)
    with warnings.catch_warnings():
        # PettingZoo reports most API problems as warnings: make them failures.
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=1000)


def test_spaces_state_and_infos():
    env = fairgne.HospitalParallelEnv()
    obs, infos = env.reset(seed=3)
    assert env.agents == env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    for a in env.agents:
        assert env.observation_space(a).shape == (73,)
        assert env.observation_space(a).contains(obs[a])
        assert env.action_space(a).n == 10
        mask = infos[a]["action_mask"]
        assert mask.dtype == np.int8 and mask.shape == (10,) and mask[0] == 1
        assert list(infos[a]["workloads"]) == [0, 0, 0]
        assert infos[a]["jfi"] == 1.0 and infos[a]["gini"] == 0.0
    s = env.state()
    assert s.shape == (219,) and env.state_space.contains(s)
    np.testing.assert_array_equal(s, np.concatenate([obs[a] for a in env.agents]))


def test_team_reward_for_every_agent_and_agents_leave_at_the_end():
    env = fairgne.HospitalParallelEnv(episode_limit=3)
    env.reset()
    for t in range(3):
        assert env.agents
        _, rew, term, trunc, _ = env.step({a: 0 for a in env.agents})
        assert len(set(rew.values())) == 1
    assert trunc == {a: True for a in env.possible_agents}
    assert not any(term.values())
    assert env.agents == []
    env.reset()
    assert env.agents == env.possible_agents


def test_render_is_the_text_of_env_show(fairgne_bin):
    import subprocess

    shown = subprocess.run(
        [fairgne_bin, "env", "show", "--team", "forced_coop"], check=True, capture_output=True, text=True
    ).stdout
    env = fairgne.HospitalParallelEnv(team="forced_coop", render_mode="ansi")
    env.reset()
    text = env.render()
    # `show` adds one line of dims after the drawing.
    assert shown == text + f"obs_dim 73 state_dim 219\n"


def test_render_without_mode_warns_and_returns_none():
    env = fairgne.HospitalParallelEnv()
    env.reset()
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert env.render() is None
