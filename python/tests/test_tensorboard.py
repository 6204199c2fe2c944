"""The run folder's TensorBoard files, read back with TensorBoard's own event reader:
the metrics.jsonl numbers against env steps, λ per dual update, and resume."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

pytest.importorskip("tensorboard")  # listed in the test requirements; a skip is visible
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

TINY = """
[qmix]
hidden_dim = 16
mixing_embed_dim = 8
hypernet_embed = 16
batch_size = 4
buffer_size = 64
threads = 1
epsilon_anneal_time = 2000
target_update_interval = 5
[run]
t_max = {t_max}
seed = 3
eval_every = 200
eval_episodes = 3
checkpoint_every = 200
[shaping]
mode = "fair_gne"
[dual]
tau = 0.99
eta = 0.5
update_every = 1
"""

TAGS = {
    "eval/success": "success",
    "eval/jfi": "jfi",
    "dual/lambda": "lambda",
    "eval/constraint_sat": "constraint_sat",
    "eval/kkt_sat": "kkt_sat",
    "eval/return": "return",
    "eval/length": "length",
    "train/loss": "loss",
    "train/epsilon": "epsilon",
    "perf/env_steps_per_s": "env_steps_per_s",
}


def train(fairgne_bin, tmp_path, run_dir, t_max, *extra):
    cfg = tmp_path / f"tiny-{t_max}.toml"
    cfg.write_text(TINY.format(t_max=t_max))
    subprocess.run(
        [fairgne_bin, "train", "--in-process", "--quiet", "--config", str(cfg), "--run-dir", str(run_dir), *extra],
        check=True,
        capture_output=True,
        timeout=300,
    )


def resume(fairgne_bin, run_dir, t_max):
    """Continue the run in its folder (its own config.toml) up to t_max env steps."""
    subprocess.run(
        [fairgne_bin, "train", "--in-process", "--quiet", "--resume", "--t-max", str(t_max), "--run-dir", str(run_dir)],
        check=True,
        capture_output=True,
        timeout=300,
    )


def load(run_dir):
    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    return acc


def metrics(run_dir):
    return [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_in_process_run_writes_every_metric_against_env_steps(fairgne_bin, tmp_path):
    run = tmp_path / "run"
    train(fairgne_bin, tmp_path, run, 600)
    assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 1
    acc = load(run)
    m = metrics(run)
    assert len(m) >= 3
    tags = set(acc.Tags()["scalars"])
    assert {f"eval/workload_{i}" for i in range(3)} <= tags
    for tag, key in TAGS.items():
        ev = acc.Scalars(tag)
        assert [e.step for e in ev] == [x["env_steps"] for x in m], tag
        np.testing.assert_array_equal(
            np.array([e.value for e in ev], dtype=np.float32), np.array([x[key] for x in m], dtype=np.float32)
        )
    for i in range(3):
        got = [e.value for e in acc.Scalars(f"eval/workload_{i}")]
        np.testing.assert_array_equal(np.float32(got), np.float32([x["workloads"][i] for x in m]))
    # λ per dual update, on the env-step axis like every other tag, its version a tag of
    # its own: one point per version, in order, ending at the final λ.
    lam = acc.Scalars("coordinator/lambda")
    versions = acc.Scalars("coordinator/lambda_version")
    assert len(lam) >= 2 and len(versions) == len(lam)
    assert [e.step for e in lam] == sorted(e.step for e in lam)
    assert [e.step for e in versions] == [e.step for e in lam]
    assert [e.value for e in versions] == sorted({e.value for e in versions})
    assert lam[-1].step <= m[-1]["env_steps"]
    assert versions[-1].value == m[-1]["lambda_version"]
    assert np.float32(lam[-1].value) == np.float32(m[-1]["lambda_now"])


def test_resume_starts_a_new_file_and_tensorboard_shows_each_step_once(fairgne_bin, tmp_path):
    run = tmp_path / "run"
    train(fairgne_bin, tmp_path, run, 400)
    resume(fairgne_bin, run, 800)
    assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 2
    acc = load(run)
    m = metrics(run)
    steps = [e.step for e in acc.Scalars("eval/jfi")]
    assert steps == [x["env_steps"] for x in m]
    assert len(steps) == len(set(steps))


def test_tensorboard_crc_matches_ours(tmp_path):
    """Our masked CRC32C agrees with TensorBoard's (the reader above checks it too)."""
    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c

    # crc32c("123456789") = 0xE3069283, masked: rotr15 + 0xa282ead8.
    c = 0xE3069283
    want = (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF
    assert masked_crc32c(b"123456789") == want


def test_learner_service_writes_the_same_tags_and_the_coordinators_lambda(fairgne_bin, tmp_path):
    """`fairgne train` with the local services (coordinator, learner, one actor)."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY.format(t_max=600))
    run = tmp_path / "run"
    subprocess.run(
        [fairgne_bin, "train", "--quiet", "--actors", "1", "--config", str(cfg), "--run-dir", str(run)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    acc = load(run)
    m = metrics(run)
    for tag, key in TAGS.items():
        ev = acc.Scalars(tag)
        assert [e.step for e in ev] == [x["env_steps"] for x in m], tag
        np.testing.assert_array_equal(np.float32([e.value for e in ev]), np.float32([x[key] for x in m]))
    # Every version the learner followed from WatchLambda, once each, in order; the λ an
    # evaluation reports is among them (τ = 0.99 is out of reach, so λ rises).
    # λ is on the env-step axis; its version is the tag coordinator/lambda_version.
    steps = [e.step for e in acc.Scalars("coordinator/lambda")]
    versions = [int(e.value) for e in acc.Scalars("coordinator/lambda_version")]
    assert steps == sorted(steps) and len(steps) >= 2
    assert versions == sorted(set(versions))
    lam = dict(zip(versions, (e.value for e in acc.Scalars("coordinator/lambda"))))
    for x in m:
        assert np.float32(lam[x["lambda_version"]]) == np.float32(x["lambda_now"])
    assert max(lam.values()) > 0
