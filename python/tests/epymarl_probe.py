"""Runs EPyMARL's own ``src/main.py`` in this process, unchanged, and records what it did.

usage: python epymarl_probe.py OUT.json EPYMARL/src/main.py [main.py's arguments...]

As ``python src/main.py ...`` would (``src/`` first on ``sys.path``, ``runpy`` as
``__main__``), with three observers attached before main.py starts: the episode runner's
``env.step`` (what the env returned as terminated/truncated at each episode's last step),
``EpisodeRunner.run`` (what EPyMARL stored as ``terminated`` in the episode batch the
learner samples from) and ``QLearner.train`` (the number of updates). OUT.json gets, at
exit: ``episodes`` (test flag, length, env_terminated, env_truncated, stored_last: the
stored flag of the last transition, stored_before: any earlier one set), ``updates``,
``t_env`` (the runner's at the end), ``torch_threads`` and ``torch_interop_threads``.
Used by test_epymarl_e2e.py and bench/epymarl_vs_fairgne.sh (which only reads ``updates``
and ``t_env``; the observers cost microseconds per episode).
"""

from __future__ import annotations

import atexit
import json
import os
import runpy
import sys

out_path = sys.argv[1]
main = os.path.abspath(sys.argv[2])
sys.path.insert(0, os.path.dirname(main))
sys.argv = [main] + sys.argv[3:]

import torch  # noqa: E402
from learners.q_learner import QLearner  # noqa: E402
from runners.episode_runner import EpisodeRunner  # noqa: E402

record: dict = {"episodes": [], "updates": 0, "t_env": None, "torch_threads": None, "torch_interop_threads": None}


def _dump() -> None:
    with open(out_path, "w") as f:
        json.dump(record, f)


atexit.register(_dump)

_runner_init = EpisodeRunner.__init__
_runner_run = EpisodeRunner.run
_train = QLearner.train


def runner_init(self, *args, **kwargs):
    _runner_init(self, *args, **kwargs)
    env_step = self.env.step

    def step(actions):
        out = env_step(actions)
        self._probe_last = (bool(out[2]), bool(out[3]))
        return out

    self.env.step = step


def runner_run(self, test_mode=False):
    batch = _runner_run(self, test_mode=test_mode)
    stored = [int(x) for x in batch["terminated"][0, : self.t, 0].tolist()]
    terminated, truncated = self._probe_last
    record["episodes"].append(
        dict(
            test=bool(test_mode),
            length=self.t,
            env_terminated=terminated,
            env_truncated=truncated,
            stored_last=bool(stored[-1]),
            stored_before=any(stored[:-1]),
        )
    )
    record["t_env"] = self.t_env
    return batch


def train(self, *args, **kwargs):
    record["updates"] += 1
    record["torch_threads"] = torch.get_num_threads()
    record["torch_interop_threads"] = torch.get_num_interop_threads()
    return _train(self, *args, **kwargs)


EpisodeRunner.__init__ = runner_init
EpisodeRunner.run = runner_run
QLearner.train = train

# MAPPO/IPPO (bench/epymarl_vs_fairgne.sh with ALGO=mappo|ippo): the parallel runner's
# episodes (test flag only: its envs step in worker processes) and PPOLearner's updates.
from learners.ppo_learner import PPOLearner  # noqa: E402
from runners.parallel_runner import ParallelRunner  # noqa: E402

_parallel_run = ParallelRunner.run
_ppo_train = PPOLearner.train


def parallel_run(self, test_mode=False):
    batch = _parallel_run(self, test_mode=test_mode)
    record["episodes"].extend(dict(test=bool(test_mode)) for _ in range(self.batch_size))
    record["t_env"] = self.t_env
    return batch


def ppo_train(self, *args, **kwargs):
    record["updates"] += 1
    record["torch_threads"] = torch.get_num_threads()
    record["torch_interop_threads"] = torch.get_num_interop_threads()
    return _ppo_train(self, *args, **kwargs)


ParallelRunner.run = parallel_run
PPOLearner.train = ppo_train

runpy.run_path(main, run_name="__main__")
