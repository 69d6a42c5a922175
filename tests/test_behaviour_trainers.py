"""Smoke tests of the behaviour trainers: a few thousand env steps, checkpoint, resume."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from omiga.behaviour.common import load_msgpack, load_policy
from omiga.errors import OmigaInputError


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_mappo_runs(tmp_path):
    from omiga.behaviour.ppo import PPOConfig, train

    cfg = PPOConfig(sequential=False, num_envs=2, rollout_len=128, epochs=1, minibatches=2, actor_hidden=(8,), critic_hidden=(16,))
    assert train("Hopper-3x1", tmp_path / "m", 512, cfg, quiet=True)["env_steps"] == 512
    assert load_policy(tmp_path / "m" / "policies" / "step_000000512.policy.msgpack").header["trainer"] == "mappo"


def test_happo_checkpoint_and_resume(tmp_path):
    from omiga.behaviour.ppo import PPOConfig, train

    sequential = True
    cfg = PPOConfig(sequential=sequential, num_envs=4, rollout_len=128, epochs=2, minibatches=2,
                    checkpoint_every=1024, policy_every=1024, actor_hidden=(16, 16), critic_hidden=(32, 32))
    out = tmp_path / "run"
    first = train("Hopper-3x1", out, 2048, cfg, quiet=True)
    assert first["env_steps"] == 2048
    assert (out / "checkpoint.msgpack").exists() and (out / "tb").is_dir()
    assert len(_rows(out / "progress.csv")) == 4
    with pytest.raises(OmigaInputError):  # an existing run needs --resume
        train("Hopper-3x1", out, 4096, cfg, quiet=True)
    second = train("Hopper-3x1", out, 3072, resume=True, quiet=True)
    assert second["env_steps"] == 3072
    rows = _rows(out / "progress.csv")
    assert [int(r["env_steps"]) for r in rows] == [512 * i for i in range(1, 7)]
    policies = sorted((out / "policies").glob("*.policy.msgpack"))
    assert policies[0].name == "step_000000000.policy.msgpack" and policies[-1].name == "step_000003072.policy.msgpack"
    policy = load_policy(policies[-1])
    assert policy.header["trainer"] == ("happo" if sequential else "mappo")
    a = policy.sample(np.zeros((2, 3, 9), np.float32), np.random.default_rng(0))
    assert a.shape == (2, 3, 1) and np.isfinite(a).all()

    # a resumed run may lower its learning rate from here on (recorded), but not change its network shapes
    with pytest.raises(OmigaInputError, match="actor_hidden"):
        train("Hopper-3x1", out, 4096, resume=True, quiet=True, resume_overrides={"actor_hidden": (8,)})
    train("Hopper-3x1", out, 3584, resume=True, quiet=True, resume_overrides={"actor_lr": 1e-5})
    assert json.loads((out / "resumes.jsonl").read_text()) == {"step": 3072, "changed": {"actor_lr": [3e-4, 1e-5]}}
    assert json.loads(load_msgpack(out / "checkpoint.msgpack")["config"])["actor_lr"] == 1e-5


def test_matd3_checkpoint_and_resume(tmp_path):
    from omiga.behaviour.matd3 import MATD3Config, train

    cfg = MATD3Config(num_envs=4, warmup_steps=200, batch_size=32, checkpoint_every=400, policy_every=400,
                      actor_hidden=(16,), critic_hidden=(32,), updates_per_step=0.5)
    out = tmp_path / "td3"
    assert train("Hopper-3x1", out, 600, cfg, quiet=True)["env_steps"] == 600
    assert (out / "replay" / "reward.npy").exists()
    assert train("Hopper-3x1", out, 800, resume=True, quiet=True)["env_steps"] == 800
    policy = load_policy(sorted((out / "policies").glob("*.policy.msgpack"))[-1])
    assert policy.header["trainer"] == "matd3" and policy.header["squash"] == "tanh"
    mean, std = policy.mean_and_std(np.zeros((1, 3, 9), np.float32))
    assert np.all(np.abs(mean) <= 1) and np.allclose(std, 0.1)


def test_cli_rejects_bad_arguments(tmp_path):
    from omiga.cli.main import main

    assert main(["behaviour", "train", "--task", "Nope-1x1", "--steps", "10", "--out", str(tmp_path / "x")]) == 2
    assert main(["behaviour", "train", "--task", "Hopper-3x1", "--steps", "10", "--out", str(tmp_path / "y"), "--resume"]) == 2
    assert main(["behaviour", "train", "--task", "Hopper-3x1", "--steps", "10", "--out", str(tmp_path / "z"), "--set", "nope=1"]) == 2
