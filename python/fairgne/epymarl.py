"""EPyMARL's ``MultiAgentEnv`` interface for the hospital.

Register it in EPyMARL (``src/envs/__init__.py``)::

    from functools import partial
    from fairgne.epymarl import HospitalEnv
    REGISTRY["hospital"] = partial(env_fn, env=HospitalEnv)

and run ``python src/main.py --config=qmix --env-config=hospital`` with
``src/config/envs/hospital.yaml``::

    env: hospital
    env_args:
      team: specialists        # specialists | equal | forced_coop
      task: rescue_breath      # rescue_breath | cpr
      workload: progress       # progress | actions
      extras: True
    t_max: 700000

``step`` returns EPyMARL 2's ``(obs, reward, terminated, truncated, info)``; with
``legacy_api=True`` (older EPyMARL and PyMARL) it returns ``(reward, terminated, info)``
with ``terminated`` true at the time limit too. Either way ``info["episode_limit"]`` is
true exactly when the episode was truncated at the time limit, so the runner's
``terminated != info.get("episode_limit", False)`` bootstraps through the limit (the
design's default); treating truncation as terminal (the paper's code) is the runner's
choice of ignoring that key.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fairgne._core import N_ACTIONS, N_AGENTS, Env

try:  # EPyMARL's base class when EPyMARL is on the path; a plain object otherwise.
    from envs.multiagentenv import MultiAgentEnv  # type: ignore
except ImportError:  # pragma: no cover - depends on the caller's sys.path
    MultiAgentEnv = object


class HospitalEnv(MultiAgentEnv):
    def __init__(
        self,
        team: str = "specialists",
        task: str = "rescue_breath",
        workload: str = "progress",
        extras: bool = True,
        episode_limit: int | None = None,
        legacy_api: bool = False,
        common_reward: bool = True,
        reward_scalarisation: str = "sum",
        seed: int | None = None,
        **kwargs: Any,
    ):
        # EPyMARL passes common_reward, reward_scalarisation and seed in env_args; the team
        # reward is already common, and the dynamics have no randomness to seed.
        if kwargs:
            raise ValueError(f"HospitalEnv got unknown arguments: {sorted(kwargs)}")
        self._env = Env(team=team, task=task, workload=workload, extras=extras, episode_limit=episode_limit)
        self.n_agents = N_AGENTS
        self.episode_limit = self._env.episode_limit
        self.legacy_api = legacy_api
        self.common_reward = common_reward
        self._episode_stats: dict[str, float] = {}

    # --- stepping ---

    def step(self, actions):
        actions = [int(a) for a in np.asarray(actions).reshape(-1)] if not isinstance(actions, list) else actions
        reward, terminated, truncated, info = self._env.step(actions)
        info["episode_limit"] = truncated
        self._episode_stats = {"success": float(info["success"]), "jfi": info["jfi"]}
        if not self.common_reward:
            reward = [reward] * N_AGENTS
        if self.legacy_api:
            return reward, terminated or truncated, info
        return self.get_obs(), reward, terminated, truncated, info

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._env.reset()
        if self.legacy_api:
            return self.get_obs(), self.get_state()
        return self.get_obs(), {}

    # --- observations ---

    def get_obs(self):
        return list(self._env.obs())

    def get_obs_agent(self, agent_id: int):
        return self._env.obs()[agent_id]

    def get_obs_size(self) -> int:
        return self._env.obs_dim

    def get_state(self):
        return self._env.state()

    def get_state_size(self) -> int:
        return self._env.state_dim

    def get_avail_actions(self):
        return [list(m) for m in self._env.avail()]

    def get_avail_agent_actions(self, agent_id: int):
        return list(self._env.avail()[agent_id])

    def get_total_actions(self) -> int:
        return N_ACTIONS

    def get_env_info(self) -> dict[str, int]:
        return {
            "state_shape": self.get_state_size(),
            "obs_shape": self.get_obs_size(),
            "n_actions": self.get_total_actions(),
            "n_agents": self.n_agents,
            "episode_limit": self.episode_limit,
        }

    def get_stats(self) -> dict[str, float]:
        return dict(self._episode_stats)

    # --- the rest of the interface ---

    def render(self) -> str:
        text = self._env.render()
        print(text)
        return text

    def close(self) -> None:
        pass

    def seed(self, seed: int | None = None) -> None:
        pass

    def save_replay(self) -> None:
        pass
