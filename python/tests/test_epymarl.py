"""fairgne.epymarl: the REGISTRY entry (HospitalEnv), the Gymnasium env EPyMARL's gymma
drives (Hospital-v0), the time-limit flag and the info EPyMARL aggregates. EPyMARL itself
runs in test_epymarl_e2e.py."""

import gymnasium
import numpy as np
import pytest

import fairgne
from fairgne._gymma import all_ids
from fairgne.epymarl import HOSPITAL_YAML, REGISTRY_SNIPPET, HospitalEnv, HospitalGymEnv, gym_id

from conftest import random_masked


def epymarl_stored_terminated(terminated, truncated, info):
    """EPyMARL cbc38c0's episode_runner.py: what goes into the batch as `terminated`."""
    terminated = terminated or truncated
    return terminated != info.get("episode_limit", False)


def play_until(env, want_terminated, seed, max_episodes=200):
    """Random masked episodes through `env` (HospitalEnv) until one ends terminated (or
    truncated); returns that episode's (terminated, truncated, info) per step."""
    rng = np.random.default_rng(seed)
    for _ in range(max_episodes):
        env.reset()
        steps = []
        while not steps or not (steps[-1][0] or steps[-1][1]):
            _, _, terminated, truncated, info = env.step(random_masked(rng, np.asarray(env.get_avail_actions())))
            steps.append((terminated, truncated, info))
        if steps[-1][0] == want_terminated:
            return steps
    pytest.fail(f"no episode ended with terminated={want_terminated} in {max_episodes}")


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
    # What EPyMARL's runner and main.py pass: env_args (map_name from hospital.yaml, seed
    # set by main.py) plus common_reward and reward_scalarisation.
    env = HospitalEnv(map_name="hospital", common_reward=True, reward_scalarisation="mean", seed=3)
    assert env.map_name == "hospital" and env.truncation_as_terminal is True


@pytest.mark.parametrize("legacy_api", [False, True])
def test_time_limit_is_terminal_by_default(legacy_api):
    # fairgne's qmix.truncation_as_terminal = true: no episode_limit key, so EPyMARL stores
    # the time-out as terminal and does not bootstrap.
    env = HospitalEnv(episode_limit=4, legacy_api=legacy_api)
    env.reset()
    for t in range(4):
        out = env.step(np.zeros(3, dtype=np.int64))
        info = out[-1]
        assert "episode_limit" not in info
        if legacy_api:
            _, done, _ = out
            assert done == (t == 3)
            assert (done != info.get("episode_limit", False)) == (t == 3)
        else:
            _, _, terminated, truncated, _ = out
            assert (terminated, truncated) == (False, t == 3)
            assert epymarl_stored_terminated(terminated, truncated, info) == (t == 3)


def test_bootstrap_through_the_time_limit():
    env = HospitalEnv(episode_limit=4, truncation_as_terminal=False)
    assert env.truncation_as_terminal is False
    env.reset()
    for t in range(4):
        obs, reward, terminated, truncated, info = env.step([0, 0, 0])
        assert info["episode_limit"] == (t == 3) == truncated
        assert epymarl_stored_terminated(terminated, truncated, info) is False
    legacy = HospitalEnv(episode_limit=2, legacy_api=True, common_reward=False, truncation_as_terminal=False)
    obs, state = legacy.reset()
    assert state.shape == (219,)
    r, done, info = legacy.step([0, 0, 0])
    assert (done, info["episode_limit"]) == (False, False) and r == [0.0, 0.0, 0.0]
    r, done, info = legacy.step([0, 0, 0])
    # Old API: done at the limit, and info tells the runner it was the limit.
    assert (done, info["episode_limit"]) == (True, True)
    assert (done != info["episode_limit"]) is False


@pytest.mark.parametrize("truncation_as_terminal", [True, False])
def test_a_goal_is_terminal_either_way(truncation_as_terminal):
    env = HospitalEnv(truncation_as_terminal=truncation_as_terminal)
    steps = play_until(env, want_terminated=True, seed=5)
    terminated, truncated, info = steps[-1]
    assert (terminated, truncated, info["success"]) == (True, False, 1.0)
    assert info.get("episode_limit", False) is False
    assert epymarl_stored_terminated(terminated, truncated, info) is True
    assert not any(epymarl_stored_terminated(*s) for s in steps[:-1])


def test_info_is_what_epymarl_can_add_up():
    env = HospitalEnv(full_info=True)
    plain = HospitalEnv()
    rng = np.random.default_rng(2)
    # EPyMARL's episode runner adds every episode's last info into its stats.
    stats: dict = {}
    for _ in range(6):
        env.reset()
        plain.reset()
        invalid, done = 0, False
        while not done:
            # Any action, masked or not: a masked-out one runs as noop and counts as invalid.
            a = [int(x) for x in rng.integers(0, 10, size=3)]
            _, _, terminated, truncated, full = env.step(a)
            _, _, _, _, info = plain.step(a)
            invalid += sum(full["invalid"])
            done = terminated or truncated
            assert sorted(info) == ["gini", "invalid_actions", "jfi", "success"]
            assert all(type(v) in (int, float) for v in info.values()), info
            assert {k: full[k] for k in info} == info
            assert info["invalid_actions"] == invalid
            assert isinstance(full["workloads"], list) and len(full["invalid"]) == 3
        assert plain.get_stats() == info
        stats.update({k: stats.get(k, 0) + info.get(k, 0) for k in set(stats) | set(info)})
        assert invalid > 0
    assert 0.0 <= stats["success"] <= 6.0 and 0.0 <= stats["jfi"] / 6 <= 1.0
    # A new episode starts the count again.
    plain.reset()
    _, _, _, _, info = plain.step([0, 0, 0])
    assert info["invalid_actions"] == 0


def test_registry_snippet_and_yaml_are_what_the_runner_calls():
    namespace = {"REGISTRY": {}}
    exec(REGISTRY_SNIPPET, namespace)
    make = namespace["REGISTRY"]["hospital"]
    # episode_runner.py: REGISTRY[env](**env_args, common_reward=..., reward_scalarisation=...)
    env_args = dict(map_name="hospital", team="equal", task="cpr", workload="actions", extras=False,
                    episode_limit=None, truncation_as_terminal=True, seed=7)
    env = make(**env_args, common_reward=True, reward_scalarisation="sum")
    assert isinstance(env, HospitalEnv) and env.get_obs_size() == 58
    # Every env_args key of hospital.yaml is one HospitalEnv takes (checked without a YAML
    # parser: the keys are the indented lines under env_args).
    lines = HOSPITAL_YAML.split("env_args:\n")[1].split("\n\n")[0].splitlines()
    keys = {line.split(":")[0].strip() for line in lines}
    assert keys == {"map_name", "team", "task", "workload", "extras", "episode_limit", "truncation_as_terminal"}
    assert "env: hospital" in HOSPITAL_YAML


def test_gym_registration_for_gymma():
    # gymma's GymmaWrapper: gym.make(key, **env_args rest), then reads unwrapped.n_agents,
    # the Tuple spaces (max by .n and .shape) and unwrapped.state_size.
    env = gymnasium.make("fairgne:Hospital-v0", team="equal", episode_limit=3)
    u = env.unwrapped
    assert isinstance(u, HospitalGymEnv) and u.n_agents == 3 and u.state_size == 219
    assert max(env.action_space, key=lambda x: x.n).n == 10
    assert max(env.observation_space, key=lambda x: x.shape).shape == (73,)
    assert len(env.observation_space) == len(env.action_space) == 3
    obs, info = env.reset(seed=0)
    assert isinstance(obs, tuple) and len(obs) == 3 and info == {}
    ref = HospitalEnv(team="equal", episode_limit=3)
    ref.reset()
    for t in range(3):
        obs, rewards, terminated, truncated, info = env.step([1, 0, 2])
        r_obs, r, r_term, r_trunc, r_info = ref.step([1, 0, 2])
        np.testing.assert_array_equal(np.stack(obs), np.stack(r_obs))
        # GymmaWrapper's state is the observations concatenated: fairgne's state.
        np.testing.assert_array_equal(np.concatenate(obs), ref.get_state())
        assert rewards == [r] * 3 and (terminated, truncated, info) == (r_term, r_trunc, r_info)
        assert env.observation_space.contains(obs)
    assert truncated and "episode_limit" not in info
    np.testing.assert_array_equal(u.get_avail_actions(), np.asarray(ref.get_avail_actions()))
    boot = gymnasium.make("fairgne:Hospital-v0", episode_limit=2, truncation_as_terminal=False, full_info=True)
    obs, info = boot.reset()
    assert info["action_mask"].shape == (3, 10)
    assert boot.step([0, 0, 0])[-1]["episode_limit"] is False
    *_, truncated, info = boot.step([0, 0, 0])
    assert truncated and info["episode_limit"] is True and len(info["workloads"]) == 3
    assert "Hospital-v0" in gymnasium.registry and fairgne.epymarl.GYM_ID == "Hospital-v0"


def test_gym_ids_carry_the_scenario_and_the_flag():
    # gymma.yaml declares no env_args but key (sacred refuses others), so ids carry them.
    ids = all_ids()
    assert len(ids) == 1 + 3 * 2 * 2 * 2 * 2 and ids["Hospital-v0"] == {}
    assert gym_id() == "Hospital-specialists-rescue_breath-progress-v0"
    key = gym_id(team="forced_coop", task="cpr", workload="actions", extras=False, truncation_as_terminal=False)
    assert key == "Hospital-forced_coop-cpr-actions-noextras-bootstrap-v0"
    for env_id, kwargs in ids.items():
        spec = gymnasium.spec(env_id)
        assert spec.kwargs == kwargs and spec.entry_point == "fairgne.epymarl:HospitalGymEnv"
    env = gymnasium.make("fairgne:" + key)
    assert env.unwrapped.truncation_as_terminal is False and env.observation_space[0].shape == (58,)
    # The id's env plays as HospitalEnv with its keyword arguments.
    ref = HospitalEnv(**ids[key])
    obs, _ = env.reset()
    ref.reset()
    rng = np.random.default_rng(0)
    for _ in range(10):
        np.testing.assert_array_equal(np.stack(obs), np.stack(ref.get_obs()))
        np.testing.assert_array_equal(env.unwrapped.get_avail_actions(), np.asarray(ref.get_avail_actions()))
        a = random_masked(rng, np.asarray(ref.get_avail_actions()))
        obs, *_ = env.step(a)
        ref.step(a)
    with pytest.raises(ValueError, match="team must be one of specialists, equal, forced_coop, got 'experts'"):
        gym_id(team="experts")


@pytest.mark.parametrize(
    "make,kwargs,match",
    [
        (HospitalEnv, dict(key="fairgne:Hospital-v0"), r"unknown argument\(s\): key .*--env-config=gymma"),
        (HospitalEnv, dict(time_limit=50), r"unknown argument\(s\): time_limit"),
        (HospitalEnv, dict(colour="red"), r"unknown argument\(s\): colour$"),
        (HospitalEnv, dict(truncation_as_terminal="yes"), "truncation_as_terminal must be True or False, got 'yes'"),
        (HospitalEnv, dict(full_info=1), "full_info must be True or False"),
        (HospitalEnv, dict(legacy_api=None), "legacy_api must be True or False"),
        (HospitalEnv, dict(reward_scalarisation="max"), "reward_scalarisation must be 'sum' or 'mean', got 'max'"),
        (HospitalEnv, dict(map_name=3), "map_name must be a string, got 3"),
        (HospitalEnv, dict(team=1), "team must be a string, got 1"),
        (HospitalEnv, dict(episode_limit="50"), "episode_limit must be a positive integer or None, got '50'"),
        (HospitalEnv, dict(episode_limit=-1), "episode_limit must be a positive integer or None, got -1"),
        (HospitalEnv, dict(seed="one"), "seed must be an integer or None"),
        (HospitalGymEnv, dict(bogus=1), r"HospitalGymEnv got unknown argument\(s\): bogus"),
        (HospitalGymEnv, dict(truncation_as_terminal="no"), "truncation_as_terminal must be True or False"),
        (HospitalGymEnv, dict(task="defib"), "unknown task `defib`"),
        (HospitalGymEnv, dict(render_mode="human"), "render_mode must be None or 'ansi'"),
    ],
)
@pytest.mark.filterwarnings("ignore:.*render_mode='human'")
def test_bad_arguments_name_the_argument(make, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)
    if make is HospitalGymEnv:
        with pytest.raises(ValueError, match=match):
            gymnasium.make("fairgne:Hospital-v0", **kwargs)
