"""fairgne: the MARLHospital resuscitation simulator of the Fair-GNE reproduction, in Rust.

- :class:`HospitalParallelEnv`: PettingZoo ``ParallelEnv`` (one environment).
- :class:`VecHospital`: N environments stepped in Rust per call, into preallocated numpy
  arrays.
- :class:`fairgne.epymarl.HospitalEnv`: EPyMARL's ``MultiAgentEnv``; importing this package
  registers the Gymnasium ids ``Hospital-v0`` and ``Hospital-{team}-{task}-{workload}...-v0``
  (:class:`fairgne.epymarl.HospitalGymEnv`), for EPyMARL's ``gymma`` env config with
  ``env_args.key="fairgne:Hospital-v0"``.

The rules are ``shared/design/hospital.md`` (specification v1), exactly as
``fairgne env replay`` plays them: same actions, same observations, masks, rewards and
workloads.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from fairgne._core import ACTION_NAMES, N_ACTIONS, N_AGENTS, Env, VecHospital
from fairgne._gymma import register as _register_gym_ids

# EPyMARL's gymma: gymnasium.make("fairgne:Hospital-v0") imports this package, which
# registers Hospital-v0 and the scenario ids (fairgne/_gymma.py).
_register_gym_ids()

__all__ = [
    "ACTION_NAMES",
    "N_ACTIONS",
    "N_AGENTS",
    "Env",
    "HospitalParallelEnv",
    "VecHospital",
]


class HospitalParallelEnv(ParallelEnv):
    """PettingZoo ``ParallelEnv`` of the hospital: three agents ``agent_0..agent_2``.

    Observations are float32 vectors in [0, 1] (73 values, 58 with ``extras=False``);
    actions are ``Discrete(10)``. Every agent gets the team reward. ``infos[agent]`` holds
    ``action_mask`` (int8, 10; noop always 1), ``workloads`` (int64, 3), ``jfi``, ``gini``
    and, after a step, ``success`` and ``invalid`` (this agent's action ran as noop). An
    action that is masked out is not an error: it runs as noop, as the rules say.

    The dynamics are deterministic: ``reset(seed=...)`` only seeds the action spaces (for
    ``action_space(agent).sample()``).
    """

    metadata = {"name": "fairgne_hospital_v1", "render_modes": ["ansi"], "is_parallelizable": True}

    def __init__(
        self,
        team: str = "specialists",
        task: str = "rescue_breath",
        workload: str = "progress",
        extras: bool = True,
        episode_limit: int | None = None,
        render_mode: str | None = None,
    ):
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self._env = Env(team=team, task=task, workload=workload, extras=extras, episode_limit=episode_limit)
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(N_AGENTS)]
        self.agents = self.possible_agents[:]
        obs_space = spaces.Box(0.0, 1.0, (self._env.obs_dim,), np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.state_space = spaces.Box(0.0, 1.0, (self._env.state_dim,), np.float32)
        # A fresh environment has not been reset by the caller yet; stepping it is allowed
        # (it starts in the initial state), as PettingZoo's own envs allow.

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    @property
    def max_num_agents(self) -> int:
        return N_AGENTS

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            for i, a in enumerate(self.possible_agents):
                self.action_spaces[a].seed(seed + i)
        self.agents = self.possible_agents[:]
        return self._env.reset_dicts()

    def step(self, actions: dict[str, Any]):
        out = self._env.step_dicts(actions)
        if self._env.done:
            # Every agent ends with the team's episode (terminated or truncated).
            self.agents = []
        return out

    def state(self) -> np.ndarray:
        return self._env.state()

    def render(self) -> str | None:
        if self.render_mode is None:
            gymnasium.logger.warn(
                "HospitalParallelEnv.render() was called without a render_mode; "
                "create the env with render_mode='ansi'"
            )
            return None
        return self._env.render()

    def close(self) -> None:
        pass
