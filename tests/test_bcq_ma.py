"""BCQ-MA's equations on hand-computed examples, its update against the losses recomputed by hand, and the
lineage compat (latent sized by the agent count, z and the agent id swapped in the decoder's training call)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import random_batch

from omiga.algos import LearnerSpec, make_learner
from omiga.algos.bcq_ma import (best_candidate, candidate_mask, candidate_target, imitation_loss, kl_divergence,
                                masked_argmax, reconstruction_loss, soft_clipped_double_q, twin_td_loss)
from omiga.nets.generative import ConditionalVAE, Perturbation

SMALL = {"hidden": (16, 16), "vae_hidden": (16, 16), "mixer_hidden": 8}


def test_equations_on_a_hand_computed_example():
    q_twin = jnp.array([[[1.0, 5.0], [4.0, 0.0]], [[3.0, 2.0], [2.0, 6.0]]])  # [2 heads, C = 2, N = 2]
    # 0.75 min + 0.25 max: candidates x agents
    soft = np.array([[0.75 * 1 + 0.25 * 3, 0.75 * 2 + 0.25 * 5], [0.75 * 2 + 0.25 * 4, 0.75 * 0 + 0.25 * 6]])
    np.testing.assert_allclose(np.asarray(soft_clipped_double_q(q_twin, 0.75)), soft)
    np.testing.assert_allclose(np.asarray(candidate_target(q_twin, 0.75)), soft.max(axis=0))  # per-agent max

    q_tot, y = jnp.array([[1.0, 2.0], [0.0, 4.0]]), jnp.array([2.0, 2.0])
    assert float(twin_td_loss(q_tot, y)) == pytest.approx((1 + 0) / 2 + (4 + 4) / 2)

    # padded action dims do not count in the reconstruction mean
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0]])
    recon = jnp.array([[[0.5, 0.0], [1.0, 0.7]]])
    actions = jnp.array([[[0.0, 1.0], [0.0, 0.0]]])
    assert float(reconstruction_loss(recon, actions, mask)) == pytest.approx((0.25 + 1.0 + 1.0) / 3)
    assert float(kl_divergence(jnp.zeros(3), jnp.ones(3))) == pytest.approx(0.0, abs=1e-7)
    expected_kl = -0.5 * np.mean([1 + np.log(0.25) - 1 - 0.25, 1 + np.log(4.0) - 0 - 4.0])
    assert float(kl_divergence(jnp.array([1.0, 0.0]), jnp.array([0.5, 2.0]))) == pytest.approx(expected_kl)

    # acting: per agent, the candidate of largest Q_1
    candidates = jnp.array([[[0.1], [0.2]], [[0.3], [0.4]], [[0.5], [0.6]]])  # [C = 3, N = 2, A = 1]
    q1 = jnp.array([[0.0, 9.0], [5.0, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(np.asarray(best_candidate(candidates, q1)), [[0.3], [0.2]])


def test_discrete_candidates_and_imitation_loss():
    # G = softmax(logits) over available actions; ratio to the max must exceed the threshold
    probs = np.array([0.6, 0.3, 0.1, 0.0])
    logits = jnp.log(jnp.asarray(np.where(probs > 0, probs, 1.0)))[None]   # action 3 unavailable
    avail = jnp.array([[True, True, True, False]])
    np.testing.assert_array_equal(np.asarray(candidate_mask(logits, avail, 0.3)), [[True, True, False, False]])
    np.testing.assert_array_equal(np.asarray(candidate_mask(logits, avail, 0.0)), [[True, True, True, False]])
    q = jnp.array([[1.0, 2.0, 9.0, 50.0]])
    assert int(masked_argmax(q, candidate_mask(logits, avail, 0.3))[0]) == 1  # not the likelier 0, not 2 or 3
    expected = -np.log(0.3) + 0.5 * np.mean(np.asarray(logits) ** 2)
    assert float(imitation_loss(logits, avail, jnp.array([1]), 0.5)) == pytest.approx(expected, rel=1e-6)


def test_perturbation_stays_within_phi_and_keeps_padded_dims_zero():
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0]])
    net = Perturbation((16,), 2, 2, 0.05)
    obs = jax.random.normal(jax.random.PRNGKey(0), (64, 2, 3))
    actions = jnp.clip(jax.random.normal(jax.random.PRNGKey(1), (64, 2, 2)), -1, 1) * mask
    params = net.init(jax.random.PRNGKey(2), obs, actions, mask)
    params = jax.tree_util.tree_map(lambda x: 50.0 * x, params)  # saturate the tanh
    out = np.asarray(net.apply(params, obs, actions, mask))
    assert np.all(np.abs(out - np.asarray(actions)) <= 0.05 + 1e-6)
    assert np.all(np.abs(out) <= 1.0) and np.all(out[:, 1, 1] == 0.0)


def test_decoder_input_layout_and_the_lineage_swap():
    """The decoder sees [o_i, z, id_i]; the lineage's swapped training call feeds [o_i, id_i, z]."""
    n, a, latent = 2, 1, 4  # latent 2 x agents (the lineage's size)
    vae = ConditionalVAE((8,), n, a, latent)
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, n, 3))
    z = jax.random.normal(jax.random.PRNGKey(1), (5, n, latent))
    mask = jnp.ones((n, a))
    params = vae.init(jax.random.PRNGKey(2), obs, jnp.zeros((5, n, a)), z, mask)
    ids = jnp.broadcast_to(jnp.eye(n), (5, n, n))
    raw = lambda x: vae.apply(params, x, method=lambda m, x: m.decoder(x))
    np.testing.assert_allclose(np.asarray(vae.apply(params, obs, z, mask, method=ConditionalVAE.decode)),
                               np.asarray(jnp.tanh(raw(jnp.concatenate([obs, z, ids], -1)))), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(vae.apply(params, obs, z, mask, True, method=ConditionalVAE.decode)),
                               np.asarray(jnp.tanh(raw(jnp.concatenate([obs, ids, z], -1)))), rtol=1e-6)


def test_continuous_update_reports_the_losses_it_minimises():
    spec = LearnerSpec(num_agents=3, obs_dim=5, state_dim=4, action_sizes=(1, 2, 2), discrete=False)
    learner = make_learner("bcq-ma", spec, **SMALL)
    assert learner.latent_dim == 4  # 2 x the action size
    state = learner.init(jax.random.PRNGKey(0))
    batch, key = random_batch(spec, 32, seed=1), jax.random.PRNGKey(5)
    new_state, metrics = jax.jit(learner.update)(state, batch, key)
    p, t, mask = state.params, state.target, learner.action_mask
    k_noise, k_target, k_actor = jax.random.split(key, 3)

    noise = jax.random.normal(k_noise, (32, 3, 4))
    recon, mean, std = learner.vae.apply(p["vae"], batch.obs, batch.actions, noise, mask)
    rec = np.sum(np.asarray(mask * (recon - batch.actions) ** 2)) / (32 * 5)
    kl = -0.5 * np.mean(np.asarray(1 + jnp.log(std**2) - mean**2 - std**2))
    assert float(metrics["vae_loss"]) == pytest.approx(rec + 0.5 * kl, rel=1e-4)

    # the target uses the VAE after this step's update, the target perturbation, Q and mixer
    vae_new = new_state.params["vae"]
    next_obs = jnp.broadcast_to(batch.next_obs[:, None], (32, 10, 3, 5))
    z = jnp.clip(jax.random.normal(k_target, (32, 10, 3, 4)), -0.5, 0.5)
    decoded = learner.vae.apply(vae_new, next_obs, z, mask, method=ConditionalVAE.decode)
    perturbed = learner.perturbation.apply(t["perturbation"], next_obs, decoded, mask)
    assert np.all(np.abs(np.asarray(perturbed - decoded)) <= 0.05 + 1e-6)
    q1, q2 = learner.q_net.apply(t["q"], next_obs, perturbed)
    local = jnp.max(0.75 * jnp.minimum(q1, q2) + 0.25 * jnp.maximum(q1, q2), axis=1)
    w_next, b_next = learner.mixer.apply(t["mixer"], batch.next_state, batch.next_obs)
    y = batch.reward + 0.99 * (1 - batch.terminal) * (jnp.sum(w_next * local, -1) + b_next)
    w, b = learner.mixer.apply(p["mixer"], batch.state, batch.obs)
    q_now = learner.q_net.apply(p["q"], batch.obs, batch.actions)
    expected_q = sum(float(jnp.mean((jnp.sum(w * q_now[h], -1) + b - y) ** 2)) for h in range(2))
    assert float(metrics["q_loss"]) == pytest.approx(expected_q, rel=1e-4)

    # perturbation: -mean local Q_1 of the updated critic at perturbed samples of the updated decoder
    zs = jnp.clip(jax.random.normal(k_actor, (32, 3, 4)), -0.5, 0.5)
    sampled = learner.vae.apply(vae_new, batch.obs, zs, mask, method=ConditionalVAE.decode)
    xi = learner.perturbation.apply(p["perturbation"], batch.obs, sampled, mask)
    expected_xi = -float(jnp.mean(learner.q_net.apply(new_state.params["q"], batch.obs, xi)[0]))
    assert float(metrics["perturbation_loss"]) == pytest.approx(expected_xi, rel=1e-4, abs=1e-6)
    assert int(new_state.step) == 1


def test_discrete_update_is_double_q_over_the_candidates():
    spec = LearnerSpec(num_agents=2, obs_dim=4, state_dim=3, action_sizes=(5, 5), discrete=True)
    learner = make_learner("bcq-ma", spec, **SMALL)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(spec, 32, seed=2)
    _, metrics = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(1))
    p, t = state.params, state.target
    logits = np.asarray(learner.imitation.apply(p["imitation"], batch.next_obs))
    g = np.where(np.asarray(batch.next_avail), np.exp(logits - logits.max(-1, keepdims=True)), 0.0)
    cand = (g / g.max(-1, keepdims=True) > 0.3) & np.asarray(batch.next_avail)
    q_online = np.asarray(learner.q_net.apply(p["q"], batch.next_obs, None))
    next_a = np.argmax(np.where(cand, q_online, -np.inf), -1)
    assert np.take_along_axis(np.asarray(batch.next_avail), next_a[..., None], -1).all()
    q_next = np.take_along_axis(np.asarray(learner.q_net.apply(t["q"], batch.next_obs, None)), next_a[..., None], -1)[..., 0]
    w_next, b_next = learner.mixer.apply(t["mixer"], batch.next_state, batch.next_obs)
    y = batch.reward + 0.99 * (1 - batch.terminal) * (jnp.sum(w_next * q_next, -1) + b_next)
    w, b = learner.mixer.apply(p["mixer"], batch.state, batch.obs)
    q_tot = jnp.sum(w * learner.q_net.apply(p["q"], batch.obs, batch.actions), -1) + b
    assert float(metrics["q_loss"]) == pytest.approx(float(jnp.mean(optax.huber_loss(q_tot, y))), rel=1e-4)
    assert float(metrics["candidates"]) == pytest.approx(cand.sum(-1).mean(), rel=1e-6)


def test_lineage_sizes_the_latent_by_agents_and_trains_the_decoder_on_swapped_inputs():
    spec = LearnerSpec(num_agents=3, obs_dim=5, state_dim=4, action_sizes=(1, 2, 2), discrete=False)
    assert make_learner("bcq-ma", spec, compat="lineage", **SMALL).latent_dim == 6  # 2 x agents, not 2 x actions
    # Two agents of two action dims: the latent is 4 either way, so the same parameters fit both learners and
    # only the swapped call differs: the VAE loss and everything downstream of the VAE step. (Per-agent
    # parameters here: the decoder appends the id itself in that mode too.)
    spec = LearnerSpec(num_agents=2, obs_dim=5, state_dim=4, action_sizes=(2, 2), discrete=False)
    method, lineage = (make_learner("bcq-ma", spec, compat=c, shared_params=False, **SMALL) for c in ("none", "lineage"))
    state = method.init(jax.random.PRNGKey(0))
    batch = random_batch(spec, 32, seed=3)
    _, m_method = jax.jit(method.update)(state, batch, jax.random.PRNGKey(4))
    _, m_lineage = jax.jit(lineage.update)(state, batch, jax.random.PRNGKey(4))
    assert float(m_method["vae_loss"]) != pytest.approx(float(m_lineage["vae_loss"]), rel=1e-3)
    # acting is unaffected by the swap itself: same parameters, same candidates, same actions
    obs = batch.obs[:4]
    np.testing.assert_array_equal(np.asarray(method.act(method.policy_params(state), obs, None, jax.random.PRNGKey(0), True)),
                                  np.asarray(lineage.act(lineage.policy_params(state), obs, None, jax.random.PRNGKey(0), True)))


def test_lineage_is_a_no_op_for_discrete_actions():
    spec = LearnerSpec(num_agents=2, obs_dim=4, state_dim=3, action_sizes=(5, 5), discrete=True)
    method, lineage = (make_learner("bcq-ma", spec, compat=c, **SMALL) for c in ("none", "lineage"))
    state, batch = method.init(jax.random.PRNGKey(0)), random_batch(spec, 32, seed=4)
    a, _ = jax.jit(method.update)(state, batch, jax.random.PRNGKey(1))
    b, _ = jax.jit(lineage.update)(state, batch, jax.random.PRNGKey(1))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
