"""Discrete actions: masked policies over random masks, and OMIGA's V objective over a discrete behaviour policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from omiga.algos import ALGORITHMS, LearnerSpec, make_learner
from omiga.algos.omiga import v_objective
from omiga.nets.policies import categorical_log_prob, categorical_mode, categorical_sample
from omiga.train.loop import init_states, seed_keys


def random_masks(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random availability masks with at least one available action per row (sparse and dense ones mixed)."""
    density = rng.uniform(0.05, 1.0, size=shape[:-1] + (1,))
    masks = rng.random(shape) < density
    forced = rng.integers(0, shape[-1], size=shape[:-1])
    np.put_along_axis(masks, forced[..., None], True, axis=-1)
    return masks


def test_masked_heads_never_choose_unavailable_actions():
    """Property over 4096 random masks and logits (including huge logits on unavailable actions)."""
    rng = np.random.default_rng(0)
    masks = random_masks(rng, (512, 8, 13))
    logits = rng.normal(size=masks.shape) * 5.0
    logits[~masks] += 1e6  # an unavailable action is never chosen, however attractive its logit
    logits, avail = jnp.asarray(logits, jnp.float32), jnp.asarray(masks)
    greedy = np.asarray(categorical_mode(logits, avail))
    assert np.take_along_axis(masks, greedy[..., None], axis=-1).all()
    for k in range(4):
        sampled = np.asarray(categorical_sample(jax.random.PRNGKey(k), logits, avail))
        assert np.take_along_axis(masks, sampled[..., None], axis=-1).all()
    probs = np.exp(np.asarray(jax.vmap(lambda a: categorical_log_prob(logits, avail, a), 0)(
        jnp.broadcast_to(jnp.arange(13)[:, None, None], (13, 512, 8)))))
    np.testing.assert_allclose(probs.sum(axis=0), 1.0, atol=1e-5)
    assert (probs.transpose(1, 2, 0)[~masks] < 1e-30).all()


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_discrete_learner_acts_among_available_actions(name):
    """Every registered algorithm, greedy and sampled, over random masks of 6 agents with different sizes."""
    rng = np.random.default_rng(1)
    action_sizes = (5, 9, 9, 12, 7, 12)
    spec = LearnerSpec(num_agents=6, obs_dim=10, state_dim=14, action_sizes=action_sizes, discrete=True)
    learner = make_learner(name, spec)
    params = learner.policy_params(init_states(learner, seed_keys((0,))[0]))
    params = jax.tree.map(lambda x: x[0], params)
    masks = np.zeros((256, 6, 12), bool)   # each agent's mask covers its own actions only
    for agent, size in enumerate(action_sizes):
        masks[:, agent, :size] = random_masks(rng, (256, size))
    obs = jnp.asarray(rng.normal(size=(256, 6, 10)), jnp.float32)
    for deterministic in (True, False):
        actions = np.asarray(learner.act(params, obs, jnp.asarray(masks), jax.random.PRNGKey(3), deterministic))
        assert actions.shape == (256, 6)
        assert np.take_along_axis(masks, actions[..., None], axis=-1).all(), f"{name} chose an unavailable action"


def test_discrete_v_objective_optimum_condition():
    """In-sample V objective over actions drawn from a discrete behaviour policy mu (some actions unavailable,
    and those look best): the minimiser satisfies mean_data exp(w (Q(a) - V*) / alpha) = 1, i.e.
    V* = alpha / w log sum_a mu_hat(a) exp(w Q(a) / alpha) with mu_hat the data's action frequencies,
    which lies between the data's mean Q and the best available Q, whatever the unavailable actions' values."""
    rng = np.random.default_rng(2)
    rows, K, samples, alpha = 24, 11, 600, 3.0
    masks = random_masks(rng, (rows, K))
    mu = rng.random((rows, K)) * masks
    mu /= mu.sum(axis=1, keepdims=True)
    q_table = rng.normal(size=(rows, K)) * 4.0 + np.where(masks, 0.0, 50.0)
    actions = np.stack([rng.choice(K, size=samples, p=mu[r]) for r in range(rows)])
    q = jnp.asarray(np.take_along_axis(q_table, actions, axis=1), jnp.float32)    # [rows, samples]
    w = jnp.asarray(rng.uniform(0.2, 3.0, size=(rows, 1)), jnp.float32)
    loss = jax.jit(jax.grad(lambda v: jnp.sum(jax.vmap(lambda wr, qr, vr: v_objective(wr, qr, vr, alpha))(w, q, v))))
    v = jnp.zeros((rows, 1))
    opt = optax.adam(0.05)
    state = opt.init(v)
    for _ in range(4000):
        update, state = opt.update(loss(v), state)
        v = v + update
    np.testing.assert_allclose(np.asarray(jnp.mean(jnp.exp(w * (q - v) / alpha), axis=1)), 1.0, atol=2e-3)
    mu_hat = np.stack([np.bincount(actions[r], minlength=K) / samples for r in range(rows)])
    closed_form = alpha / w[:, 0] * jnp.log(jnp.sum(mu_hat * jnp.exp(w * q_table / alpha), axis=1))
    np.testing.assert_allclose(np.asarray(v[:, 0]), np.asarray(closed_form), atol=5e-3)
    best_available = np.where(masks, q_table, -np.inf).max(axis=1)
    assert (np.asarray(v[:, 0]) <= best_available + 1e-3).all()
    assert (np.asarray(v[:, 0]) >= np.asarray(q.mean(axis=1)) - 1e-3).all()
