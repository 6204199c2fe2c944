"""The hospital in EPyMARL (github.com/uoe-agents/epymarl, checked at cbc38c0), two ways.

**gymma** (nothing to edit in EPyMARL): ``import fairgne`` registers Gymnasium ids for
:class:`HospitalGymEnv`, and gymnasium's ``"module:id"`` form imports the module, so
EPyMARL's own ``gymma`` env config drives it::

    python src/main.py --config=qmix --env-config=gymma with \\
        env_args.key="fairgne:Hospital-v0" env_args.time_limit=50 reward_scalarisation=mean

``gymma.yaml`` declares only ``key``, ``time_limit`` and ``pretrained_wrapper``, and sacred
refuses other ``env_args.*`` ("Added new config entry"), so the scenario and the time-limit
flag are in the id (as level-based foraging's are): ``Hospital-v0`` is the defaults,
``Hospital-{team}-{task}-{workload}[-noextras][-bootstrap]-v0`` any scenario (:func:`gym_id`;
``-bootstrap``: ``truncation_as_terminal=False``), e.g.
``env_args.key="fairgne:Hospital-equal-cpr-progress-bootstrap-v0"``. ``time_limit`` is
EPyMARL's own ``TimeLimit`` and its buffer length: keep it at the hospital's 50 rounds (a
shorter one cuts episodes without the ``episode_limit`` flag, so they are terminal). Every
agent's reward is the team reward, so ``reward_scalarisation=mean`` gives EPyMARL the team
reward (the default ``sum`` triples it). EPyMARL's ``GymmaWrapper`` reports every action as
available (it reads no masks): a masked-out action runs as noop, as the rules say, but
QMIX's choice is not masked as fairgne's is.

**REGISTRY** (masks included): append :data:`REGISTRY_SNIPPET` to EPyMARL's
``src/envs/__init__.py``, write :data:`HOSPITAL_YAML` to ``src/config/envs/hospital.yaml``
(``python -c "import fairgne.epymarl as e; print(e.HOSPITAL_YAML)" > src/config/envs/hospital.yaml``)
and run ``python src/main.py --config=qmix --env-config=hospital``. EPyMARL's runner calls
``REGISTRY[env](**env_args, common_reward=..., reward_scalarisation=...)`` with ``seed`` in
``env_args``, and main.py names its results folder after ``env_args.map_name`` (a
``KeyError`` without it), which :class:`HospitalEnv` accepts as a label.

**Time limit** (``truncation_as_terminal``, both classes): EPyMARL stores a transition as
terminal when ``terminated != info.get("episode_limit", False)``, with
``terminated = terminated or truncated``. With ``True`` (the default, as fairgne's
``qmix.truncation_as_terminal``) ``info`` has no ``episode_limit`` key, so the 50-round time
limit ends the return (no bootstrap), as in the code the paper ran; with ``False``,
``info["episode_limit"]`` is true exactly on a time-out and EPyMARL bootstraps through it.

**Info**: EPyMARL adds up the last step's ``info`` of every episode and logs each key's
mean over episodes, so ``info`` holds scalars only: ``success`` (1.0/0.0), ``jfi`` and
``gini`` of the workloads so far (at the last step: the episode's), ``invalid_actions``
(actions run as noop so far in the episode, all agents) and, with
``truncation_as_terminal=False``, ``episode_limit``. ``full_info=True`` adds the lists
``workloads`` and ``invalid`` (this step, per agent), which EPyMARL cannot add up.

Bad arguments raise ``ValueError`` naming the argument.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from fairgne._core import N_ACTIONS, N_AGENTS, Env
from fairgne._gymma import DEFAULT_ID, gym_id

try:  # EPyMARL's base class when EPyMARL is on the path; a plain object otherwise.
    from envs.multiagentenv import MultiAgentEnv  # type: ignore
except ImportError:  # pragma: no cover - depends on the caller's sys.path
    MultiAgentEnv = object

__all__ = ["GYM_ID", "HOSPITAL_YAML", "REGISTRY_SNIPPET", "HospitalEnv", "HospitalGymEnv", "gym_id"]

#: The default scenario's Gymnasium id (``env_args.key="fairgne:Hospital-v0"``).
GYM_ID = DEFAULT_ID

#: Lines to append to EPyMARL's ``src/envs/__init__.py`` (after ``REGISTRY = {}``). The
#: runner calls the entry with keyword arguments only, so the class itself is the entry.
REGISTRY_SNIPPET = """
from fairgne.epymarl import HospitalEnv

REGISTRY["hospital"] = HospitalEnv
"""

#: EPyMARL's ``src/config/envs/hospital.yaml`` for the REGISTRY entry. The run settings are
#: fairgne's (``[run]`` of its ``qmix`` config); ``evaluation_epsilon`` (0.1 in fairgne) is
#: QMIX's own key, which qmix.yaml sets after this file: pass it on the command line.
HOSPITAL_YAML = """\
env: hospital

env_args:
  map_name: hospital          # EPyMARL's main.py and run.py name the results after it
  team: specialists           # specialists | equal | forced_coop
  task: rescue_breath         # rescue_breath | cpr
  workload: progress          # progress | actions
  extras: True
  episode_limit: null         # null: the scenario's 50 rounds
  truncation_as_terminal: True  # the time limit ends the return; False bootstraps through it

test_nepisode: 50
test_interval: 10000
log_interval: 10000
runner_log_interval: 10000
learner_log_interval: 10000
t_max: 700000
"""


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _str(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {value!r}")
    return value


def _refuse_unknown(cls: str, kwargs: dict[str, Any], hint: str = "") -> None:
    if kwargs:
        names = ", ".join(sorted(kwargs))
        raise ValueError(f"{cls} got unknown argument(s): {names}{hint}")


class _Episode:
    """One simulator and the EPyMARL-facing bookkeeping both classes share."""

    def __init__(self, team, task, workload, extras, episode_limit, truncation_as_terminal, full_info):
        self.truncation_as_terminal = _check_bool("truncation_as_terminal", truncation_as_terminal)
        self.full_info = _check_bool("full_info", full_info)
        if episode_limit is not None and (
            isinstance(episode_limit, bool) or not isinstance(episode_limit, (int, np.integer)) or episode_limit < 0
        ):
            raise ValueError(f"episode_limit must be a positive integer or None, got {episode_limit!r}")
        self.env = Env(
            team=_str("team", team),
            task=_str("task", task),
            workload=_str("workload", workload),
            extras=_check_bool("extras", extras),
            episode_limit=episode_limit,
        )
        self.invalid_actions = 0
        self.stats: dict[str, float] = {}

    def reset(self) -> None:
        self.env.reset()
        self.invalid_actions = 0
        self.stats = {}

    def step(self, actions) -> tuple[float, bool, bool, dict[str, Any]]:
        actions = [int(a) for a in np.asarray(actions).reshape(-1)] if not isinstance(actions, list) else actions
        reward, terminated, truncated, raw = self.env.step(actions)
        self.invalid_actions += sum(raw["invalid"])
        info: dict[str, Any] = {
            "success": float(raw["success"]),
            "jfi": float(raw["jfi"]),
            "gini": float(raw["gini"]),
            "invalid_actions": self.invalid_actions,
        }
        self.stats = dict(info)
        if not self.truncation_as_terminal:
            # EPyMARL: terminated != episode_limit, so a time-out is stored as not terminal.
            # Never true together with terminated (a goal in the last round terminates).
            info["episode_limit"] = bool(truncated)
        if self.full_info:
            info["workloads"] = raw["workloads"]
            info["invalid"] = raw["invalid"]
        return reward, terminated, truncated, info


class HospitalEnv(MultiAgentEnv):
    """EPyMARL's ``MultiAgentEnv`` (the REGISTRY way): observations, the global state (the
    three observations concatenated) and the action masks, as fairgne's own QMIX sees them.

    ``step`` returns EPyMARL 2's ``(obs, reward, terminated, truncated, info)``; with
    ``legacy_api=True`` (older EPyMARL and PyMARL) ``(reward, terminated or truncated, info)``.
    ``common_reward=False`` gives every agent the team reward (a list of three).
    ``map_name`` is EPyMARL's results label only; ``seed`` is accepted and unused (the
    dynamics are deterministic).
    """

    def __init__(
        self,
        team: str = "specialists",
        task: str = "rescue_breath",
        workload: str = "progress",
        extras: bool = True,
        episode_limit: int | None = None,
        truncation_as_terminal: bool = True,
        full_info: bool = False,
        legacy_api: bool = False,
        common_reward: bool = True,
        reward_scalarisation: str = "sum",
        seed: int | None = None,
        map_name: str = "hospital",
        **kwargs: Any,
    ):
        _refuse_unknown(
            "HospitalEnv",
            kwargs,
            " (env_args.key and time_limit belong to EPyMARL's gymma env: use env_args.key=\"fairgne:Hospital-v0\" "
            "with --env-config=gymma)"
            if {"key", "time_limit", "pretrained_wrapper"} & set(kwargs)
            else "",
        )
        self._ep = _Episode(team, task, workload, extras, episode_limit, truncation_as_terminal, full_info)
        self._env = self._ep.env
        self.legacy_api = _check_bool("legacy_api", legacy_api)
        self.common_reward = _check_bool("common_reward", common_reward)
        # The team reward is already common: sum and mean of one reward are the reward.
        if reward_scalarisation not in ("sum", "mean"):
            raise ValueError(f"reward_scalarisation must be 'sum' or 'mean', got {reward_scalarisation!r}")
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        self.map_name = _str("map_name", map_name)
        self.n_agents = N_AGENTS
        self.episode_limit = self._env.episode_limit
        self.truncation_as_terminal = self._ep.truncation_as_terminal

    # --- stepping ---

    def step(self, actions):
        reward, terminated, truncated, info = self._ep.step(actions)
        if not self.common_reward:
            reward = [reward] * N_AGENTS
        if self.legacy_api:
            return reward, terminated or truncated, info
        return self.get_obs(), reward, terminated, truncated, info

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._ep.reset()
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
        """The last step's scalar info (at an episode's end: that episode's figures)."""
        return dict(self._ep.stats)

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


class HospitalGymEnv(gymnasium.Env):
    """The hospital as a multi-agent Gymnasium env, the shape EPyMARL's ``gymma`` wrapper
    drives (``gymnasium.make("fairgne:Hospital-v0", **kwargs)``): ``observation_space`` and
    ``action_space`` are Tuples of three (Box(0, 1, (73,)) and Discrete(10)), ``step`` takes
    three actions and returns the observations as a tuple, the rewards as a list (the team
    reward for each agent), ``terminated``, ``truncated`` and the scalar ``info`` above.
    ``n_agents`` and ``state_size`` are the attributes ``GymmaWrapper`` reads; its state
    (the observations concatenated) is exactly fairgne's. The masks are
    ``get_avail_actions()`` (and ``info["action_mask"]`` with ``full_info=True``).
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self,
        team: str = "specialists",
        task: str = "rescue_breath",
        workload: str = "progress",
        extras: bool = True,
        episode_limit: int | None = None,
        truncation_as_terminal: bool = True,
        full_info: bool = False,
        render_mode: str | None = None,
        **kwargs: Any,
    ):
        _refuse_unknown("HospitalGymEnv", kwargs)
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self._ep = _Episode(team, task, workload, extras, episode_limit, truncation_as_terminal, full_info)
        self._env = self._ep.env
        self.render_mode = render_mode
        self.n_agents = N_AGENTS
        self.state_size = self._env.state_dim
        self.episode_limit = self._env.episode_limit
        self.truncation_as_terminal = self._ep.truncation_as_terminal
        obs_space = spaces.Box(0.0, 1.0, (self._env.obs_dim,), np.float32)
        self.observation_space = spaces.Tuple([obs_space] * N_AGENTS)
        self.action_space = spaces.Tuple([spaces.Discrete(N_ACTIONS) for _ in range(N_AGENTS)])

    def _obs(self) -> tuple[np.ndarray, ...]:
        return tuple(self._env.obs())

    def reset(self, seed: int | None = None, options: dict | None = None):
        # Seeds np_random and the action spaces (for sampling); the dynamics have no randomness.
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        self._ep.reset()
        info = {"action_mask": self._env.avail()} if self._ep.full_info else {}
        return self._obs(), info

    def step(self, actions):
        reward, terminated, truncated, info = self._ep.step(actions)
        if self._ep.full_info:
            info["action_mask"] = self._env.avail()
        return self._obs(), [reward] * N_AGENTS, terminated, truncated, info

    def get_state(self) -> np.ndarray:
        return self._env.state()

    def get_avail_actions(self) -> np.ndarray:
        return self._env.avail()

    def render(self) -> str | None:
        if self.render_mode is None:
            gymnasium.logger.warn("HospitalGymEnv.render() was called without a render_mode; make it with render_mode='ansi'")
            return None
        return self._env.render()

    def close(self) -> None:
        pass
