"""The Gymnasium ids ``import fairgne`` registers, for EPyMARL's ``gymma`` env config.

EPyMARL's stock ``gymma.yaml`` declares only ``env_args.key``, ``time_limit`` and
``pretrained_wrapper``, and sacred refuses any other ``env_args.*`` on the command line
("Added new config entry that is not used anywhere"), so the scenario and the time-limit
flag travel in the id, as level-based foraging's ``Foraging-8x8-2p-3f-v3`` do:

- ``Hospital-v0``: the defaults (specialists, rescue_breath, progress workload, extras,
  the time limit terminal);
- ``Hospital-{team}-{task}-{workload}[-noextras][-bootstrap]-v0`` for every combination
  (:func:`gym_id` builds it): ``-noextras`` is ``extras=False``, ``-bootstrap`` is
  ``truncation_as_terminal=False``.

Each is :class:`fairgne.epymarl.HospitalGymEnv` with those keyword arguments (the entry
point is imported only when an env is made); ``gymnasium.make(id, **kwargs)`` overrides
them as usual.
"""

from __future__ import annotations

import itertools

import gymnasium

ENTRY_POINT = "fairgne.epymarl:HospitalGymEnv"
TEAMS = ("specialists", "equal", "forced_coop")
TASKS = ("rescue_breath", "cpr")
WORKLOADS = ("progress", "actions")
DEFAULT_ID = "Hospital-v0"


def gym_id(
    team: str = "specialists",
    task: str = "rescue_breath",
    workload: str = "progress",
    extras: bool = True,
    truncation_as_terminal: bool = True,
) -> str:
    """The registered id of a scenario: ``fairgne:`` + this is gymma's ``env_args.key``."""
    for name, value, allowed in (("team", team, TEAMS), ("task", task, TASKS), ("workload", workload, WORKLOADS)):
        if value not in allowed:
            raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
    suffix = ("" if extras else "-noextras") + ("" if truncation_as_terminal else "-bootstrap")
    return f"Hospital-{team}-{task}-{workload}{suffix}-v0"


def all_ids() -> dict[str, dict]:
    """Every registered id and its keyword arguments."""
    ids = {DEFAULT_ID: {}}
    for team, task, workload, extras, tat in itertools.product(TEAMS, TASKS, WORKLOADS, (True, False), (True, False)):
        kwargs = dict(team=team, task=task, workload=workload, extras=extras, truncation_as_terminal=tat)
        ids[gym_id(**kwargs)] = kwargs
    return ids


def register() -> None:
    for env_id, kwargs in all_ids().items():
        if env_id not in gymnasium.registry:
            # The checker would warn on every make about the per-agent reward list.
            gymnasium.register(id=env_id, entry_point=ENTRY_POINT, kwargs=kwargs, disable_env_checker=True)
