"""The jitted SMAX MAPPO trainer: a short run through the CLI, exact resume after an interruption, policy files;
the recurrent (GRU) actor, its sequence minibatches and rollouts, value normalisation, and JaxMARL's settings
(presets, orthogonal init, the observation critic, the clipped value loss)."""

from __future__ import annotations

import csv
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omiga.behaviour import smax_mappo
from omiga.behaviour.common import RunLogger, clipped_value_error, gae_advantages, load_msgpack, resumed_config
from omiga.behaviour.smax_mappo import (SmaxActorCritic, SmaxPPOConfig, env_minibatches, load_smax_policy, sequence_minibatch,
                                        train, value_denormalise, value_norm_init, value_norm_update, value_normalise)
from omiga.cli.main import main
from omiga.datasets import recipes
from omiga.datasets import registry as reg
from omiga.datasets.recipes import smax_rollout
from omiga.envs.smax import SmaxVecEnv
from omiga.errors import OmigaInputError
from omiga.nets.policies import categorical_sample

SMALL = SmaxPPOConfig(num_envs=4, rollout_len=16, epochs=2, minibatches=2, checkpoint_every=128, policy_every=128)
# The CLI tests' task and settings (SMALL, GRU_FLAGS): the same programs, so XLA compiles each once (persistent cache).
TASK = "smax-5m_vs_6m"
PER_UPDATE = SMALL.num_envs * SMALL.rollout_len
SMALL_GRU = dataclasses.replace(SMALL, actor="gru", gru_hidden=8, actor_hidden=(16,), critic_hidden=(16,), value_norm=True)
SMALL_JAXMARL = dataclasses.replace(SMALL, critic_input="observation", orthogonal_init=True, value_clip=True)
GRU_FLAGS = ["--actor", "gru", "--gru-hidden", "8", "--actor-hidden", "16", "--critic-hidden", "16", "--value-norm", "true"]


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


@pytest.mark.parametrize("config", [SMALL, SMALL_GRU, SMALL_JAXMARL], ids=["mlp", "gru-value-norm", "ippo-critic-clipped"])
def test_resume_after_an_interruption_is_exact(tmp_path, monkeypatch, config):
    SMALL = config
    steps = 4 * PER_UPDATE
    train(TASK, tmp_path / "straight", steps, SMALL, quiet=True)

    real_log = RunLogger.log

    def interrupted(self, step, metrics):
        real_log(self, step, metrics)
        if step == 3 * PER_UPDATE:   # after the checkpoint at 2 updates: the third update is lost
            raise KeyboardInterrupt

    monkeypatch.setattr(RunLogger, "log", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(TASK, tmp_path / "resumed", steps, SMALL, quiet=True)
    monkeypatch.setattr(RunLogger, "log", real_log)
    assert load_msgpack(tmp_path / "resumed" / "checkpoint.msgpack")["step"] == 2 * PER_UPDATE
    train(TASK, tmp_path / "resumed", steps, resume=True, quiet=True)
    a = load_msgpack(tmp_path / "straight" / "checkpoint.msgpack")
    b = load_msgpack(tmp_path / "resumed" / "checkpoint.msgpack")
    assert a["step"] == b["step"] == steps
    assert jax.tree.structure(a["runner"]) == jax.tree.structure(b["runner"])
    for x, y in zip(jax.tree.leaves(a["runner"]), jax.tree.leaves(b["runner"])):
        np.testing.assert_array_equal(x, y)
    # the recurrent state and the value statistics are in the training state only when they are used
    assert ("hidden" in a["runner"]) == (config.actor == "gru")
    assert ("value_norm" in a["runner"]) == config.value_norm
    if config.value_norm:   # every agent's target of every update was merged into the statistics
        assert float(a["runner"]["value_norm"]["count"]) == 4 * PER_UPDATE * 5
    with pytest.raises(OmigaInputError, match="already holds a run"):
        train(TASK, tmp_path / "straight", steps, SMALL)


def test_config_ranges_are_checked():
    with pytest.raises(OmigaInputError, match="--minibatches.*must divide"):
        SmaxPPOConfig(num_envs=3, rollout_len=5, minibatches=2)
    with pytest.raises(OmigaInputError, match="--entropy-coef"):
        SmaxPPOConfig(entropy_coef=-1.0)
    SmaxPPOConfig(num_envs=3, rollout_len=4, minibatches=2)          # MLP: minibatches of positions
    with pytest.raises(OmigaInputError, match="--minibatches: must divide num_envs = 3 with actor gru"):
        SmaxPPOConfig(num_envs=3, rollout_len=4, minibatches=2, actor="gru")
    with pytest.raises(OmigaInputError, match="--actor: must be one of 'mlp', 'gru'"):
        SmaxPPOConfig(actor="lstm")
    for field, value in (("actor", "gru"), ("gru_hidden", 32), ("value_norm", True)):
        with pytest.raises(OmigaInputError, match=f"cannot change {field} when resuming"):
            resumed_config(SmaxPPOConfig(), {field: value}, None, step=0)
    assert smax_mappo.smax_map_of("smax-corridor-standin") == "corridor-standin"


# --------------------------------------------------------------------------- recurrent actor and value normalisation
def test_gru_cli_trains_and_its_policy_rolls_out_with_the_hidden_state_carried(tmp_path, monkeypatch, small_smax_chunks):
    out = tmp_path / "run"
    assert main(["behaviour", "train", "--task", "smax-5m_vs_6m", "--steps", str(2 * PER_UPDATE), "--out", str(out),
                 "--quiet", "--num-envs", "4", "--rollout-len", "16", "--epochs", "2", "--minibatches", "2",
                 *GRU_FLAGS]) == 0
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert len(rows) == 2 and {"value_norm_mean", "value_norm_std"} <= set(rows[0])
    for r in rows:
        for name in ("actor_loss", "critic_loss", "entropy", "approx_kl", "value_norm_mean", "value_norm_std"):
            assert np.isfinite(float(r[name])), (name, r[name])
    assert float(rows[-1]["value_norm_std"]) > 0
    policy = load_smax_policy(out / "policies" / f"step_{2 * PER_UPDATE:09d}.policy.msgpack")
    assert policy.recurrent and policy.header["actor"] == "gru" and policy.header["gru_hidden"] == 8
    with pytest.raises(TypeError, match="recurrent"):
        policy.logits(np.zeros((5, 140), np.float32))

    # the logits depend on the history through the hidden state
    env = SmaxVecEnv("5m_vs_6m", 2)
    obs, _, _ = env.reset(0)
    h0 = policy.initial_hidden(2)
    assert h0.shape == (2, 5, 8) and not np.any(h0)
    h1, _ = policy.step(h0, obs)
    _, with_history = policy.step(h1, obs[::-1])
    _, fresh = policy.step(h0, obs[::-1])
    assert np.max(np.abs(np.asarray(with_history) - np.asarray(fresh))) > 1e-3

    # smax_rollout of the file is deterministic ...
    data = smax_rollout("5m_vs_6m", policy, 8, seed=4)
    data.validate("gru rollout")
    assert smax_rollout("5m_vs_6m", policy, 8, seed=4).checksum() == data.checksum()
    # ... and is the episode the policy plays with its hidden state carried: replay copy 0's keys and observations
    n0 = int(data.episode_lengths[0])
    key = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(4), 0))[0]
    carried, reset_each_step = [], []
    hidden = policy.initial_hidden()
    for t in range(n0):
        key, k_act, _ = jax.random.split(key, 3)
        hidden, logits = policy.step(hidden, data.obs[t])
        carried.append(np.asarray(categorical_sample(k_act, logits, data.avail[t])))
        _, logits0 = policy.step(policy.initial_hidden(), data.obs[t])
        reset_each_step.append(np.asarray(categorical_sample(k_act, logits0, data.avail[t])))
    np.testing.assert_array_equal(np.stack(carried), data.actions[:n0])
    assert not np.array_equal(np.stack(reset_each_step), data.actions[:n0])

    # a rollout whose actor wrongly forgets its hidden state at every step is a different dataset
    real_step = SmaxActorCritic.actor_step
    monkeypatch.setattr(SmaxActorCritic, "actor_step",
                        lambda self, params, hidden, obs: real_step(self, params, jnp.zeros_like(hidden), obs))
    recipes._smax_episodes.cache_clear()
    try:
        forgetful = smax_rollout("5m_vs_6m", policy, 8, seed=4)
    finally:
        monkeypatch.undo()
        recipes._smax_episodes.cache_clear()
    assert forgetful.checksum() != data.checksum()


def test_sequence_replay_resets_the_hidden_state_where_episodes_start():
    net = SmaxActorCritic(num_agents=3, num_actions=4, actor_hidden=(8,), critic_hidden=(8,), gru_hidden=5)
    params = net.init(jax.random.PRNGKey(0), obs_dim=6, state_dim=7)["actor"]
    T, B = 6, 2
    obs = jax.random.normal(jax.random.PRNGKey(1), (T, B, 3, 6))
    resets = np.zeros((T, B), bool)
    resets[3, 0] = True                    # copy 0 starts a new episode at step 3
    hidden0 = jax.random.normal(jax.random.PRNGKey(2), (B, 3, 5))
    logits = np.asarray(net.sequence_logits(params, hidden0, obs, jnp.asarray(resets)))
    assert logits.shape == (T, B, 3, 4)
    hidden, expected = hidden0, []
    for t in range(T):                     # the rollout's order: reset, then step
        hidden = jnp.where(resets[t][:, None, None], 0.0, hidden)
        hidden, step_logits = net.actor_step(params, hidden, obs[t])
        expected.append(np.asarray(step_logits))
    np.testing.assert_allclose(logits, np.stack(expected), rtol=1e-5, atol=1e-6)
    _, from_zero = net.actor_step(params, net.initial_hidden((B,)), obs[3])
    np.testing.assert_allclose(logits[3, 0], np.asarray(from_zero)[0], rtol=1e-5, atol=1e-6)   # history forgotten
    assert np.max(np.abs(logits[3, 1] - np.asarray(from_zero)[1])) > 1e-4                   # history kept


def test_sequence_minibatches_hold_whole_rollouts_of_a_partition_of_the_environments():
    T, E, N, H, M = 5, 6, 2, 3, 3
    t_idx, e_idx = np.meshgrid(np.arange(T), np.arange(E), indexing="ij")
    batch = {"obs": jnp.asarray(np.stack([100 * t_idx + e_idx] * N, axis=-1)[..., None].astype(np.float32)),  # [T, E, N, 1]
             "state": jnp.asarray((100 * t_idx + e_idx)[..., None].astype(np.float32)),                      # [T, E, 1]
             "resets": jnp.asarray(t_idx == 2), "hidden0": jnp.asarray(np.arange(E * N * H).reshape(E, N, H), jnp.float32)}
    groups = np.asarray(env_minibatches(jax.random.PRNGKey(3), E, M))
    assert groups.shape == (M, E // M) and sorted(groups.ravel().tolist()) == list(range(E))   # every copy once
    for envs in groups:
        mb = sequence_minibatch(batch, jnp.asarray(envs))
        assert mb["obs"].shape == (T, E // M, N, 1) and mb["hidden0"].shape == (E // M, N, H)
        for b, e in enumerate(envs):       # copy e's whole rollout, every step in order, with its initial state
            np.testing.assert_array_equal(np.asarray(mb["state"])[:, b, 0], 100 * np.arange(T) + e)
            np.testing.assert_array_equal(np.asarray(mb["obs"])[:, b, :, 0], np.stack([100 * np.arange(T) + e] * N, -1))
            np.testing.assert_array_equal(np.asarray(mb["hidden0"])[b], np.asarray(batch["hidden0"])[e])
            np.testing.assert_array_equal(np.asarray(mb["resets"])[:, b], np.arange(T) == 2)


def test_value_norm_statistics_are_the_mean_and_variance_of_every_target_seen():
    rng = np.random.default_rng(0)
    stats = value_norm_init()
    x = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
    np.testing.assert_allclose(np.asarray(value_normalise(stats, x)), np.asarray(x))     # identity before any update
    update = jax.jit(value_norm_update)
    seen = []
    for shape, loc, scale in (((16, 4, 5), 0.3, 0.2), ((16, 4, 5), 1.5, 0.5), ((7, 3), -2.0, 3.0), ((16, 4, 5), 0.0, 1e-3)):
        targets = rng.normal(loc, scale, size=shape).astype(np.float32)
        seen.append(targets.ravel())
        stats = update(stats, jnp.asarray(targets))
        everything = np.concatenate(seen).astype(np.float64)
        assert float(stats["count"]) == everything.size
        np.testing.assert_allclose(float(stats["mean"]), everything.mean(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(float(stats["var"]), everything.var(), rtol=1e-4)
    y = value_normalise(stats, x)
    np.testing.assert_allclose(np.asarray(y), (np.asarray(x) - float(stats["mean"])) / np.sqrt(float(stats["var"])), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(value_denormalise(stats, y)), np.asarray(x), rtol=1e-5, atol=1e-5)
    tiny = update(value_norm_init(), jnp.zeros(10))           # constant targets: the scale is floored, not 0
    assert np.all(np.isfinite(np.asarray(value_normalise(tiny, x))))


def test_committed_mlp_policy_files_load_as_feed_forward_actors():
    policy = load_smax_policy(reg.CHECKPOINT_ROOT / "smax-corridor-standin" / "poor.policy.msgpack")
    assert "actor" not in policy.header and not policy.recurrent and policy.gru_hidden is None
    env = SmaxVecEnv("corridor-standin", 2)
    obs, _, _ = env.reset(1)
    hidden = policy.initial_hidden(2)
    assert hidden.shape == (2, 6, 0)
    same, logits = policy.step(hidden, obs)
    assert same is hidden
    np.testing.assert_array_equal(np.asarray(logits), np.asarray(policy.logits(obs)))


# --------------------------------------------------------------------------- JaxMARL's settings
def test_presets_are_jaxmarls_settings_and_flags_override_them(tmp_path, capsys):
    ippo, mappo = smax_mappo.preset_config("jaxmarl-ippo"), smax_mappo.preset_config("jaxmarl-mappo")
    for cfg in (ippo, mappo):   # baselines/{IPPO,MAPPO}/config/*_rnn_smax.yaml
        assert (cfg.num_envs, cfg.rollout_len, cfg.epochs, cfg.minibatches) == (128, 128, 4, 4)
        assert (cfg.actor, cfg.gru_hidden, cfg.max_grad_norm, cfg.lr_final_frac) == ("gru", 128, 0.25, 0.0)
        assert cfg.orthogonal_init and cfg.value_clip and not cfg.value_norm
    assert (ippo.lr, ippo.clip, ippo.entropy_coef, ippo.critic_input) == (4e-3, 0.05, 0.01, "observation")
    assert (mappo.lr, mappo.clip, mappo.entropy_coef, mappo.critic_input) == (2e-3, 0.2, 0.0, "state")
    assert smax_mappo.preset_config(None) == SmaxPPOConfig()
    with pytest.raises(OmigaInputError, match="--preset: unknown preset 'ippo'"):
        smax_mappo.preset_config("ippo")
    capsys.readouterr()
    assert main(["behaviour", "train", "--task", "Hopper-3x1", "--preset", "jaxmarl-ippo", "--steps", "10",
                 "--out", str(tmp_path / "h")]) == 2
    assert capsys.readouterr().err.strip().startswith("omiga: error: --preset: presets are for smax-<map> tasks")
    assert main(["behaviour", "train", "--task", TASK, "--preset", "jaxmarl-ippo", "--steps", "10", "--resume",
                 "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err.strip().startswith("omiga: error: --preset: a resumed run keeps its stored config")
    assert not (tmp_path / "h").exists() and not (tmp_path / "r").exists()
    # a flag wins over the preset (the config is checked before anything runs: a bad one is refused)
    assert main(["behaviour", "train", "--task", TASK, "--preset", "jaxmarl-ippo", "--minibatches", "3", "--steps", "10",
                 "--out", str(tmp_path / "m")]) == 2
    assert "--minibatches: must divide num_envs x rollout_len = 16384, got 3" in capsys.readouterr().err


@pytest.mark.parametrize("gru_hidden", [None, 8])
def test_orthogonal_init_has_jaxmarls_gains_and_zero_biases(gru_hidden):
    net = SmaxActorCritic(5, 12, (32, 16), (32, 32), gru_hidden=gru_hidden, orthogonal_init=True)
    params = net.init(jax.random.PRNGKey(0), 30, 40)
    actor = params["actor"]["params"]
    if gru_hidden:
        layers = {("encoder", name): actor["encoder"][name] for name in actor["encoder"]} | {("head",): actor["head"]}
    else:
        layers = {(name,): actor[name] for name in actor}
    critic = {("critic", name): layer for name, layer in params["critic"]["params"].items()}
    head, value_head = (("head",) if gru_hidden else ("Dense_2",)), ("critic", "Dense_2")
    for path, layer in {**layers, **critic}.items():
        kernel = np.asarray(layer["kernel"], np.float64)
        gain = 0.01 if path == head else 1.0 if path == value_head else np.sqrt(2)
        small = min(kernel.shape)   # the shorter side's vectors are orthonormal, times the gain
        gram = kernel.T @ kernel if kernel.shape[0] >= kernel.shape[1] else kernel @ kernel.T
        np.testing.assert_allclose(gram, gain ** 2 * np.eye(small), atol=1e-5 * max(1.0, gain ** 2))
        np.testing.assert_array_equal(np.asarray(layer["bias"]), 0.0)
    default = SmaxActorCritic(5, 12, (32, 16), (32, 32), gru_hidden=gru_hidden).init(jax.random.PRNGKey(0), 30, 40)
    if gru_hidden:   # the GRU cell keeps flax's initialisation
        for x, y in zip(jax.tree.leaves(actor["gru"]), jax.tree.leaves(default["actor"]["params"]["gru"])):
            np.testing.assert_array_equal(x, y)


def test_observation_critic_sees_each_agents_view_and_not_the_state():
    net = SmaxActorCritic(3, 6, (8,), (16,), critic_input="observation")
    params = net.init(jax.random.PRNGKey(1), 7, 11)
    obs = jax.random.normal(jax.random.PRNGKey(2), (4, 3, 7))
    states = jax.random.normal(jax.random.PRNGKey(3), (2, 4, 11))
    v = np.asarray(net.value(params["critic"], states[0], obs))
    np.testing.assert_array_equal(v, np.asarray(net.value(params["critic"], states[1], obs)))
    changed = obs.at[:, 1].add(1.0)   # only agent 1's view changes: only its value moves
    w = np.asarray(net.value(params["critic"], states[0], changed))
    np.testing.assert_array_equal(w[:, [0, 2]], v[:, [0, 2]])
    assert np.all(w[:, 1] != v[:, 1])
    state_critic = SmaxActorCritic(3, 6, (8,), (16,))
    sp = state_critic.init(jax.random.PRNGKey(1), 7, 11)
    assert not np.array_equal(np.asarray(state_critic.value(sp["critic"], states[0], obs)),
                              np.asarray(state_critic.value(sp["critic"], states[1], obs)))


def test_clipped_value_error_takes_the_larger_error_of_the_clipped_move():
    old, target = jnp.array([0.0, 0.0, 0.0]), jnp.array([1.0, 1.0, -1.0])
    new = jnp.array([0.5, 0.1, 0.5])   # clip 0.2: moves of 0.5 count as 0.2, a move of 0.1 is inside the range
    got = np.asarray(clipped_value_error(new, old, target, 0.2))
    # 1: max(0.25, 0.64) = 0.64; 2: max(0.81, 0.81); 3 moves away from its target: max(2.25, 1.44) = 2.25
    np.testing.assert_allclose(got, [0.64, 0.81, 2.25], rtol=1e-6)


def test_committed_gru_policy_files_load_as_recurrent_actors():
    """The IPPO runs' policies (JaxMARL's preset: a GRU of 128) roll out with their hidden state."""
    policy = load_smax_policy(reg.CHECKPOINT_ROOT / "smax-5m_vs_6m" / "poor.policy.msgpack")
    assert policy.recurrent and policy.gru_hidden == 128 and policy.header["actor"] == "gru"
    env = SmaxVecEnv("5m_vs_6m", 2)
    obs, _, avail = env.reset(1)
    hidden, logits = policy.step(policy.initial_hidden(2), obs)
    assert hidden.shape == (2, 5, 128) and logits.shape == avail.shape
    assert np.abs(np.asarray(hidden)).sum() > 0
