"""EPyMARL's own ``src/main.py`` trains QMIX on the hospital, both ways (gymma and the
REGISTRY entry), from a copy of the unmodified EPyMARL tree.

EPyMARL: ``$EPYMARL``, else ``../shared/third_party/epymarl-cbc38c0`` beside the repo
(github.com/uoe-agents/epymarl at cbc38c0). Needs EPyMARL's Python requirements
(python/requirements-epymarl.txt: torch, sacred, PyYAML, ...), so it runs in its own venv
(scripts/test-epymarl); where they are not importable it is skipped, saying so. Each run is
EPyMARL's main.py under tests/epymarl_probe.py, which records what EPyMARL stored as
``terminated`` at every episode's end, so the time-limit semantics are checked in
EPyMARL's own buffer, not in a copy of its formula.
"""

from __future__ import annotations

import importlib.util
import json
import os
import pathlib
import shutil
import stat
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
EPYMARL = pathlib.Path(os.environ.get("EPYMARL", REPO.parent / "shared" / "third_party" / "epymarl-cbc38c0"))
PROBE = pathlib.Path(__file__).with_name("epymarl_probe.py")

_missing = [m for m in ("torch", "sacred", "yaml", "gymnasium") if importlib.util.find_spec(m) is None]
pytestmark = pytest.mark.skipif(
    bool(_missing),
    reason=f"EPyMARL's requirements are not importable here ({', '.join(_missing)} missing): "
    "scripts/test-epymarl runs this test in target/epymarl-venv (python/requirements-epymarl.txt)",
)

T_MAX = 2500
# A few thousand steps with EPyMARL's QMIX at fairgne's hyperparameters where they matter
# for speed (GRU agent); tests every 1000 steps, 2 episodes each, on 1 CPU thread.
COMMON = [
    f"t_max={T_MAX}",
    "test_interval=1000",
    "test_nepisode=2",
    "log_interval=1000",
    "runner_log_interval=1000",
    "learner_log_interval=1000",
    "save_model=False",
    "use_cuda=False",
    "use_tensorboard=False",
    "runner=episode",
    "batch_size_run=1",
    "use_rnn=True",
    "seed=1",
]


@pytest.fixture(scope="module")
def epymarl_copy(tmp_path_factory) -> pathlib.Path:
    """A writable copy of the EPyMARL tree (the shared one is read-only and stays as it is),
    with the REGISTRY snippet appended and hospital.yaml written, exactly as documented."""
    from fairgne.epymarl import HOSPITAL_YAML, REGISTRY_SNIPPET

    if not (EPYMARL / "src" / "main.py").is_file():
        pytest.fail(f"EPyMARL copy not found at {EPYMARL} (set EPYMARL=DIR to a checkout of cbc38c0)")
    root = tmp_path_factory.mktemp("epymarl")
    dst = root / "epymarl"
    shutil.copytree(EPYMARL, dst, ignore=shutil.ignore_patterns("results", "__pycache__", ".git"))
    for d, _, files in os.walk(dst):
        os.chmod(d, os.stat(d).st_mode | stat.S_IWUSR)
        for f in files:
            p = os.path.join(d, f)
            os.chmod(p, os.stat(p).st_mode | stat.S_IWUSR)
    with open(dst / "src" / "envs" / "__init__.py", "a") as f:
        f.write(REGISTRY_SNIPPET)
    (dst / "src" / "config" / "envs" / "hospital.yaml").write_text(HOSPITAL_YAML)
    return dst


def run_main(copy: pathlib.Path, tag: str, args: list[str]) -> tuple[dict, pathlib.Path, str]:
    """`python src/main.py ARGS` in `copy` (under the probe); returns the probe's record, the
    sacred run folder and the console output."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if importlib.util.find_spec("smaclite") is None:
        # EPyMARL's src/envs/__init__.py imports smaclite unconditionally; it is not on PyPI
        # (GitHub only). An empty stand-in lets the import pass; SMAClite is never used.
        stub = copy.parent / "stubs" / "smaclite"
        stub.mkdir(parents=True, exist_ok=True)
        (stub / "__init__.py").write_text('"""Stand-in: EPyMARL imports smaclite unconditionally."""\n')
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(stub.parent), env.get("PYTHONPATH")]))
    out = copy.parent / f"probe-{tag}.json"
    results = copy / "results"
    before = set(results.rglob("run.json")) if results.exists() else set()
    proc = subprocess.run(
        [sys.executable, str(PROBE), str(out), "src/main.py", *args],
        cwd=copy,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"EPyMARL's main.py failed ({proc.returncode}):\n{log[-6000:]}"
    assert "Finished Training" in log, log[-6000:]
    new = sorted(set(results.rglob("run.json")) - before)
    assert len(new) == 1, f"expected one new sacred run under {results}, got {new}"
    return json.loads(out.read_text()), new[0].parent, log


def check_run(record: dict, run_dir: pathlib.Path, truncation_as_terminal: bool, extra_stats=()) -> None:
    run = json.loads((run_dir / "run.json").read_text())
    assert run["status"] == "COMPLETED"
    info = json.loads((run_dir / "info.json").read_text())
    # Training reached t_max, with updates, and the test episodes were logged.
    assert record["t_env"] > T_MAX
    assert record["updates"] >= 10
    assert max(info["return_mean_T"]) >= 2000 and len(info["test_return_mean"]) >= 3
    # The scalar info aggregated (EPyMARL divides the sum over episodes by their number).
    for key in ("success_mean", "jfi_mean", "gini_mean", "invalid_actions_mean", *extra_stats):
        assert key in info and "test_" + key in info, sorted(info)
        assert all(isinstance(v, (int, float)) for v in info[key])
    assert all(0.0 <= v <= 1.0 for v in info["success_mean"] + info["jfi_mean"])
    # One thread (main.py sets torch's; OMP_NUM_THREADS=1 for the rest).
    assert record["torch_threads"] == 1
    # What EPyMARL stored as terminated: nothing before the last transition; at the end,
    # a goal reached is terminal, a time-out is terminal exactly when configured so.
    eps = record["episodes"]
    assert not any(e["stored_before"] for e in eps)
    timeouts = [e for e in eps if e["env_truncated"]]
    goals = [e for e in eps if e["env_terminated"]]
    assert timeouts, "no episode reached the time limit: the semantics were not exercised"
    assert all(e["length"] == 50 for e in timeouts)
    assert all(e["stored_last"] == truncation_as_terminal for e in timeouts), timeouts[:3]
    assert all(e["stored_last"] for e in goals)
    assert len(timeouts) + len(goals) == len(eps)


def test_gymma_qmix_trains(epymarl_copy):
    # As EPyMARL's README runs a Gymnasium env: the stock gymma config, nothing edited.
    args = ["--config=qmix", "--env-config=gymma", "with", "env_args.key=fairgne:Hospital-v0",
            "env_args.time_limit=50", "reward_scalarisation=mean", *COMMON]
    record, run_dir, log = run_main(epymarl_copy, "gymma", args)
    assert run_dir.parent.name == "fairgne:Hospital-v0"
    check_run(record, run_dir, truncation_as_terminal=True)


def test_registry_qmix_trains(epymarl_copy):
    args = ["--config=qmix", "--env-config=hospital", "with", *COMMON]
    record, run_dir, log = run_main(epymarl_copy, "registry", args)
    assert run_dir.parent.name == "hospital"
    check_run(record, run_dir, truncation_as_terminal=True)


@pytest.mark.parametrize("way", ["gymma", "registry"])
def test_bootstrap_through_the_time_limit(epymarl_copy, way):
    # truncation_as_terminal=False: the time-out goes to EPyMARL as info["episode_limit"],
    # and its buffer stores it as not terminal (the learner bootstraps through it).
    # gymma: in the id (sacred refuses env_args that gymma.yaml does not declare);
    # REGISTRY: hospital.yaml declares them.
    if way == "gymma":
        key = "fairgne:Hospital-equal-rescue_breath-progress-bootstrap-v0"
        args = ["--config=qmix", "--env-config=gymma", "with", f"env_args.key={key}",
                "env_args.time_limit=50", "reward_scalarisation=mean"]
    else:
        args = ["--config=qmix", "--env-config=hospital", "with", "env_args.truncation_as_terminal=False",
                "env_args.team=equal"]
    record, run_dir, log = run_main(epymarl_copy, f"bootstrap-{way}", [*args, *COMMON])
    check_run(record, run_dir, truncation_as_terminal=False, extra_stats=("episode_limit_mean",))
    config = json.loads((run_dir / "config.json").read_text())
    if way == "registry":
        assert config["env_args"]["truncation_as_terminal"] is False and config["env_args"]["team"] == "equal"
