"""ICQ's equations on hand-computed examples, its update against the losses recomputed by hand, the sampler's
next data actions, and the lineage compat (no B factor, (lambda gamma)^k position weights)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_synthetic_dataset, random_batch, reference_gaussian_log_prob

from omiga.algos import LearnerSpec, make_learner
from omiga.algos.base import Batch
from omiga.algos.icq import advantage, critic_weights, masked_twin_td_loss, position_decay, softmax_weights
from omiga.nets import policies
from omiga.train.sampler import next_row_index, sample_batch, to_device

SMALL = {"hidden": (16, 16), "mixer_hidden": 8}


def test_equations_on_a_hand_computed_example():
    x = jnp.array([0.0, np.log(3.0)])
    np.testing.assert_allclose(np.asarray(softmax_weights(x, 1.0, scaled=False)), [0.25, 0.75], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(softmax_weights(x, 1.0)), [0.5, 1.5], rtol=1e-6)  # B x softmax
    # the temperature divides: beta = 2 gives softmax([0, ln 3 / 2])
    np.testing.assert_allclose(np.asarray(softmax_weights(x, 2.0)), 2 * np.array([1, np.sqrt(3)]) / (1 + np.sqrt(3)), rtol=1e-6)
    # only the masked rows share the weight; their count replaces B
    masked = softmax_weights(jnp.array([0.0, 100.0, np.log(3.0)]), 1.0, jnp.array([1.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.asarray(masked), [0.5, 0.0, 1.5], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(softmax_weights(jnp.array([1.0, 2.0]), 1.0, jnp.zeros(2))), [0.0, 0.0])
    # per agent over the batch axis
    per_agent = softmax_weights(jnp.array([[0.0, 5.0], [np.log(3.0), 5.0]]), 1.0)
    np.testing.assert_allclose(np.asarray(per_agent), [[0.5, 1.0], [1.5, 1.0]], rtol=1e-6)

    # The critic's weights are clipped at 1: the best of values spread over many beta would otherwise carry
    # about n times its bootstrap (n = 3 here), and the backup would amplify instead of contract.
    spread, boot = jnp.array([0.0, 100.0, 200.0]), jnp.ones(3)
    np.testing.assert_allclose(np.asarray(softmax_weights(spread, 10.0, boot)), [0.0, 0.0, 3.0], atol=1e-3)
    np.testing.assert_allclose(np.asarray(critic_weights(spread, 10.0, boot, 1.0)), [0.0, 0.0, 1.0], atol=1e-3)
    np.testing.assert_allclose(np.asarray(critic_weights(x, 1.0, jnp.ones(2), 1.0)), [0.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(critic_weights(x, 1.0, jnp.ones(2), 2.0)), [0.5, 1.5], rtol=1e-6)

    np.testing.assert_allclose(np.asarray(position_decay(jnp.array([0.0, 0.0, 1.0, 0.0, 0.0]), 0.5)),
                               [1.0, 0.5, 1.0, 0.5, 0.25])  # k = 0, 1, 0 (terminal row), 1, 2
    np.testing.assert_allclose(np.asarray(position_decay(jnp.array([1.0, 0.0]), 0.5)), [1.0, 0.5])

    q_tot, y = jnp.array([[1.0, 2.0, 7.0], [0.0, 4.0, 7.0]]), jnp.array([2.0, 2.0, 0.0])
    keep = jnp.array([1.0, 1.0, 0.0])  # the last row is left out
    # rows: (1 - 2)^2 + (0 - 2)^2 = 5 and (2 - 2)^2 + (4 - 2)^2 = 4, over the two kept rows
    assert float(masked_twin_td_loss(q_tot, y, jnp.ones(3), keep)) == pytest.approx((5 + 4) / 2)
    assert float(masked_twin_td_loss(q_tot, y, jnp.array([1.0, 0.5, 1.0]), keep)) == pytest.approx((5 + 0.25 * 4) / 2)
    assert float(advantage(jnp.array(3.0), jnp.array(1.0))) == 2.0


def test_sampler_gives_the_next_rows_action_and_marks_episode_ends():
    for discrete in (False, True):
        dataset = make_synthetic_dataset(num_agents=2, discrete=discrete, episodes=4, seed=1)
        batch = sample_batch(to_device(dataset, "local"), jax.random.PRNGKey(0), 256)
        rows = np.asarray(jax.random.randint(jax.random.PRNGKey(0), (256,), 0, dataset.num_transitions))
        next_rows = next_row_index(dataset.episode_lengths)[rows]
        valid = next_rows < dataset.num_transitions
        np.testing.assert_array_equal(np.asarray(batch.next_actions_valid), valid.astype(np.float32))
        np.testing.assert_array_equal(np.asarray(batch.next_actions)[valid], dataset.actions[next_rows[valid]])
        assert (~valid).any() and valid.any()
        assert np.all(np.asarray(batch.terminal)[valid] == 0)  # a next action exists only inside an episode


def _expected_losses(learner, state, new_state, batch: Batch, key: jax.Array, lineage: bool) -> tuple[float, float]:
    """q_loss and policy_loss recomputed from the networks, written out plainly."""
    c, p, t = learner.config, state.params, state.target
    B = batch.reward.shape[0]
    valid, terminal = np.asarray(batch.next_actions_valid), np.asarray(batch.terminal)
    next_q = np.asarray(jnp.min(learner.q_net.apply(t["q"], batch.next_obs, batch.next_actions), axis=0))
    w_next, b_next = (np.asarray(x) for x in learner.mixer.apply(t["mixer"], batch.next_state, batch.next_obs))
    next_q_tot = np.sum(w_next * next_q, -1) + b_next
    if lineage:
        e = np.exp(next_q_tot / c.beta_critic - np.max(next_q_tot / c.beta_critic))
        omega = e / e.sum()
        k = np.zeros(B)
        for i in range(1, B):
            k[i] = 0 if terminal[i] else k[i - 1] + 1
        decay = (c.td_lambda * c.gamma) ** k
    else:
        boot = valid * (1 - terminal)
        e = np.where(boot > 0, np.exp(next_q_tot / c.beta_critic - np.max(next_q_tot[boot > 0] / c.beta_critic)), 0.0)
        omega = np.minimum(boot.sum() * e / e.sum(), c.critic_weight_clip)
        decay = np.ones(B)
    y = np.asarray(batch.reward) + c.gamma * (1 - terminal) * omega * next_q_tot
    w, b = (np.asarray(x) for x in learner.mixer.apply(p["mixer"], batch.state, batch.obs))
    q_now = np.asarray(learner.q_net.apply(p["q"], batch.obs, batch.actions))
    keep = np.maximum(valid, terminal)
    per_row = sum((decay * (np.sum(w * q_now[h], -1) + b - y)) ** 2 for h in range(2))
    q_loss = np.sum(keep * per_row) / keep.sum()

    q_new = new_state.params["q"]  # the actor uses the critic after this step's update
    q_taken = np.asarray(jnp.min(learner.q_net.apply(q_new, batch.obs, batch.actions), axis=0))
    out = learner.actor.apply(p["policy"], batch.obs)
    if learner.spec.discrete:
        pi = np.asarray(jax.nn.softmax(jnp.where(batch.avail, out, -1e9), axis=-1))
        baseline = np.sum(pi * np.asarray(jnp.min(learner.q_net.apply(q_new, batch.obs, None), axis=0)), -1)
        log_prob = np.log(np.take_along_axis(pi, np.asarray(batch.actions)[..., None], -1)[..., 0])
    else:
        mean, log_std = policies.split_gaussian_head(out)
        m = c.policy_samples
        draw = jax.random.laplace if c.policy_distribution == "laplace" else jax.random.normal
        noise = draw(key, (m, *mean.shape))
        if c.policy_distribution in ("gaussian", "laplace"):
            sampled = jnp.clip(jnp.tanh(mean) + jnp.exp(log_std) * noise, -1, 1) * learner.action_mask
        else:
            sampled = jnp.tanh(mean + jnp.exp(log_std) * noise) * learner.action_mask
        obs_m = jnp.broadcast_to(batch.obs, (m, *batch.obs.shape))
        baseline = np.mean(np.asarray(jnp.min(learner.q_net.apply(q_new, obs_m, sampled), 0)), 0)
        log_prob = reference_gaussian_log_prob(c.policy_distribution, out, batch.actions, learner.action_mask)
    adv = (q_taken - baseline) / c.beta_actor
    weights = np.exp(adv - adv.max(0)) / np.exp(adv - adv.max(0)).sum(0) * (1 if lineage else B)
    return float(q_loss), float(-np.mean(weights * log_prob))


@pytest.mark.parametrize(("discrete", "distribution"), [(False, "gaussian"), (False, "tanh-gaussian"), (False, "laplace"),
                                                         (True, "gaussian")],
                         ids=["continuous-gaussian", "continuous-tanh-gaussian", "continuous-laplace", "discrete"])
@pytest.mark.parametrize("compat", ["none", "lineage"])
def test_update_reports_the_losses_it_minimises(discrete: bool, distribution: str, compat: str):
    sizes = (4, 5, 5) if discrete else (1, 2, 2)
    spec = LearnerSpec(num_agents=3, obs_dim=5, state_dim=4, action_sizes=sizes, discrete=discrete)
    learner = make_learner("icq", spec, beta_critic=2.0, beta_actor=0.5, compat=compat,
                           policy_distribution=distribution, **SMALL)
    state = learner.init(jax.random.PRNGKey(0))
    batch, key = random_batch(spec, 48, seed=1, next_actions=True), jax.random.PRNGKey(3)
    new_state, metrics = jax.jit(learner.update)(state, batch, key)
    q_loss, pi_loss = _expected_losses(learner, state, new_state, batch, key, compat == "lineage")
    assert float(metrics["q_loss"]) == pytest.approx(q_loss, rel=1e-4)
    assert float(metrics["policy_loss"]) == pytest.approx(pi_loss, rel=1e-4)
    assert int(new_state.step) == 1


def test_rows_without_a_next_action_do_not_matter_and_lineage_differs():
    spec = LearnerSpec(num_agents=2, obs_dim=4, state_dim=3, action_sizes=(2, 2), discrete=False)
    method, lineage = (make_learner("icq", spec, compat=c, **SMALL) for c in ("none", "lineage"))
    state, key = method.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1)
    batch = random_batch(spec, 64, seed=2, next_actions=True)
    update = jax.jit(method.update)
    _, metrics = update(state, batch, key)
    # The placeholder actions of rows without a next one (truncated or terminal ends) change nothing.
    invalid = (batch.next_actions_valid == 0)[:, None, None]
    moved = batch.replace(next_actions=jnp.where(invalid, -batch.next_actions, batch.next_actions))
    _, moved_metrics = update(state, moved, key)
    for name in ("q_loss", "policy_loss", "target_q"):
        assert float(moved_metrics[name]) == pytest.approx(float(metrics[name]), rel=1e-6)
    # Without the B factor the bootstrap is ~1/B of the method's: the targets, and so the losses, differ.
    _, lineage_metrics = jax.jit(lineage.update)(state, batch, key)
    assert float(lineage_metrics["critic_weight_max"]) < 1.0 / 8 < float(metrics["critic_weight_max"])
    assert float(lineage_metrics["q_loss"]) != pytest.approx(float(metrics["q_loss"]), rel=1e-2)
    with pytest.raises(ValueError, match="next_actions"):
        method.update(state, batch.replace(next_actions=None), key)
