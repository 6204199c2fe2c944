"""VecHospital against N single environments on the same random masked actions."""

import numpy as np
import pytest

import fairgne

from conftest import random_masked


@pytest.mark.parametrize("auto_reset", [True, False])
def test_vec_equals_single_envs(auto_reset):
    n, rounds = 7, 160
    rng = np.random.default_rng(1)
    # Short episodes, so every environment ends (and is reset) several times.
    kw = dict(team="equal", task="cpr", episode_limit=13)
    vec = fairgne.VecHospital(n, auto_reset=auto_reset, **kw)
    singles = [fairgne.Env(**kw) for _ in range(n)]
    # The arrays are allocated once and rewritten in place.
    arrays = [vec.obs, vec.state, vec.avail, vec.reward, vec.terminated, vec.truncated, vec.workloads]
    ended = 0
    for _ in range(rounds):
        acts = np.array([random_masked(rng, vec.avail[i]) for i in range(n)], dtype=np.int64)
        vec.step(acts)
        done = np.zeros(n, dtype=bool)
        for i, env in enumerate(singles):
            reward, term, trunc, info = env.step(list(acts[i]))
            assert vec.reward[i] == reward
            assert (vec.terminated[i], vec.truncated[i]) == (term, trunc)
            assert list(vec.workloads[i]) == info["workloads"]
            if term or trunc:
                done[i] = True
                ended += 1
                if auto_reset:
                    np.testing.assert_array_equal(vec.final_obs[i], env.obs())
                    np.testing.assert_array_equal(vec.final_state[i], env.state())
                    env.reset()
            np.testing.assert_array_equal(vec.obs[i], env.obs())
            np.testing.assert_array_equal(vec.state[i], env.state())
            np.testing.assert_array_equal(vec.avail[i], env.avail())
        if not auto_reset and done.any():
            vec.reset(list(done))
            for i in np.flatnonzero(done):
                singles[i].reset()
                np.testing.assert_array_equal(vec.obs[i], singles[i].obs())
                assert vec.reward[i] == 0 and not vec.terminated[i]
    assert ended >= n * 5
    for a, b in zip(arrays, [vec.obs, vec.state, vec.avail, vec.reward, vec.terminated, vec.truncated, vec.workloads]):
        assert a is b or np.shares_memory(a, b)


def test_vec_shapes_and_dtypes():
    vec = fairgne.VecHospital(3, extras=False)
    assert vec.obs.shape == (3, 3, 58) and vec.obs.dtype == np.float32
    assert vec.state.shape == (3, 174)
    assert vec.avail.shape == (3, 3, 10) and vec.avail.dtype == np.int8
    assert vec.reward.dtype == np.float64
    assert vec.terminated.dtype == np.bool_ and vec.truncated.dtype == np.bool_
    assert vec.workloads.shape == (3, 3) and vec.workloads.dtype == np.int64


@pytest.mark.parametrize("dtype", [np.int32, np.uint8, np.int16, np.uint64])
def test_vec_takes_any_integer_dtype(dtype):
    vec = fairgne.VecHospital(2)
    vec.step(np.zeros((2, 3), dtype=dtype))
    vec.step([[0, 0, 0], [0, 4, 0]])
