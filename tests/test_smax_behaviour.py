"""The jitted SMAX MAPPO trainer: a short run through the CLI, exact resume after an interruption, policy files."""

from __future__ import annotations

import csv

import jax
import numpy as np
import pytest

from omiga.behaviour import smax_mappo
from omiga.behaviour.common import RunLogger, gae_advantages, load_msgpack
from omiga.behaviour.smax_mappo import SmaxPPOConfig, load_smax_policy, train
from omiga.cli.main import main
from omiga.envs.smax import SmaxVecEnv
from omiga.errors import OmigaInputError

SMALL = SmaxPPOConfig(num_envs=4, rollout_len=16, epochs=2, minibatches=2, checkpoint_every=128, policy_every=128)
PER_UPDATE = SMALL.num_envs * SMALL.rollout_len


def test_gae_matches_a_hand_computed_example():
    reward = np.array([[1.0], [0.0], [2.0]])
    value = np.array([[0.5], [1.0], [0.2]])
    done = np.array([[0.0], [1.0], [0.0]])
    gamma, lam = 0.9, 0.8
    a2 = 2.0 + gamma * 3.0 - 0.2                      # last step bootstraps from last_value 3
    a1 = 0.0 - 1.0                                    # episode ended after step 1
    a0 = 1.0 + gamma * 1.0 - 0.5 + gamma * lam * a1
    np.testing.assert_allclose(np.asarray(gae_advantages(reward, value, done, np.array([3.0]), gamma, lam))[:, 0],
                               [a0, a1, a2], rtol=1e-6)


def test_cli_trains_logs_win_rate_and_saves_policies(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["behaviour", "train", "--task", "smax-5m_vs_6m", "--steps", str(2 * PER_UPDATE), "--out", str(out),
                 "--quiet", "--num-envs", "4", "--rollout-len", "16", "--epochs", "2", "--minibatches", "2"])
    assert code == 0
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert len(rows) == 2 and {"win_rate", "return_mean", "entropy", "episodes"} <= set(rows[0])
    assert all(np.isfinite(float(r["actor_loss"])) and np.isfinite(float(r["critic_loss"])) for r in rows)
    policies = sorted((out / "policies").glob("*.policy.msgpack"))
    assert [p.name for p in policies] == ["step_000000000.policy.msgpack", f"step_{2 * PER_UPDATE:09d}.policy.msgpack"]
    policy = load_smax_policy(policies[-1])
    assert policy.header["task"] == "smax-5m_vs_6m" and policy.header["env_steps"] == 2 * PER_UPDATE
    env = SmaxVecEnv("5m_vs_6m", 3)
    obs, _, avail = env.reset(0)
    logits = np.asarray(policy.logits(obs))
    assert logits.shape == (3, 5, 11)
    capsys.readouterr()
    assert main(["behaviour", "train", "--task", "smax-5m_vs_6m", "--algo", "happo", "--steps", "10",
                 "--out", str(tmp_path / "x")]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip() == "omiga: error: --algo: SMAX tasks are trained with mappo, got 'happo'"
    assert captured.out == "" and not (tmp_path / "x").exists()
    with pytest.raises(OmigaInputError, match="unknown SMAX task 'smax-corridor'"):
        train("smax-corridor", tmp_path / "y", 10, SMALL)


def test_resume_after_an_interruption_is_exact(tmp_path, monkeypatch):
    steps = 4 * PER_UPDATE
    train("smax-6h_vs_8z", tmp_path / "straight", steps, SMALL, quiet=True)

    real_log = RunLogger.log

    def interrupted(self, step, metrics):
        real_log(self, step, metrics)
        if step == 3 * PER_UPDATE:   # after the checkpoint at 2 updates: the third update is lost
            raise KeyboardInterrupt

    monkeypatch.setattr(RunLogger, "log", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train("smax-6h_vs_8z", tmp_path / "resumed", steps, SMALL, quiet=True)
    monkeypatch.setattr(RunLogger, "log", real_log)
    assert load_msgpack(tmp_path / "resumed" / "checkpoint.msgpack")["step"] == 2 * PER_UPDATE
    train("smax-6h_vs_8z", tmp_path / "resumed", steps, resume=True, quiet=True)
    a = load_msgpack(tmp_path / "straight" / "checkpoint.msgpack")
    b = load_msgpack(tmp_path / "resumed" / "checkpoint.msgpack")
    assert a["step"] == b["step"] == steps
    for x, y in zip(jax.tree.leaves(a["runner"]), jax.tree.leaves(b["runner"])):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(OmigaInputError, match="already holds a run"):
        train("smax-6h_vs_8z", tmp_path / "straight", steps, SMALL)


def test_config_ranges_are_checked():
    with pytest.raises(OmigaInputError, match="--minibatches.*must divide"):
        SmaxPPOConfig(num_envs=3, rollout_len=5, minibatches=2)
    with pytest.raises(OmigaInputError, match="--entropy-coef"):
        SmaxPPOConfig(entropy_coef=-1.0)
    assert smax_mappo.smax_map_of("smax-corridor-standin") == "corridor-standin"
