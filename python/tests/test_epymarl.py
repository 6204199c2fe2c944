import numpy as np

from fairgne.epymarl import HospitalEnv


def test_env_info_and_interface():
    env = HospitalEnv()
    assert env.get_env_info() == {
        "state_shape": 219,
        "obs_shape": 73,
        "n_actions": 10,
        "n_agents": 3,
        "episode_limit": 50,
    }
    obs, info = env.reset(seed=1)
    assert len(obs) == 3 and obs[0].shape == (73,) and info == {}
    assert len(env.get_avail_actions()) == 3
    assert env.get_avail_agent_actions(2) == list(env.get_avail_actions()[2])
    np.testing.assert_array_equal(env.get_obs_agent(1), obs[1])
    assert env.get_state().shape == (219,)
    assert env.get_total_actions() == 10
    # EPyMARL's env_args extras are accepted.
    HospitalEnv(common_reward=True, reward_scalarisation="sum", seed=3)


def test_episode_limit_marks_truncation_only():
    env = HospitalEnv(episode_limit=4)
    env.reset()
    for t in range(4):
        obs, reward, terminated, truncated, info = env.step(np.zeros(3, dtype=np.int64))
        assert info["episode_limit"] == (t == 3) == truncated
        assert not terminated
    legacy = HospitalEnv(episode_limit=2, legacy_api=True, common_reward=False)
    obs, state = legacy.reset()
    assert state.shape == (219,)
    r, done, info = legacy.step([0, 0, 0])
    assert (done, info["episode_limit"]) == (False, False) and r == [0.0, 0.0, 0.0]
    r, done, info = legacy.step([0, 0, 0])
    # Old API: done at the limit, info tells the runner it was the limit.
    assert (done, info["episode_limit"]) == (True, True)
