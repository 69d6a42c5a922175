"""BC's loss on hand-computed examples, its update, and the lineage's missing optimiser step (continuous only)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_batch, reference_gaussian_log_prob

from omiga.algos import LearnerSpec, make_learner
from omiga.algos.bc import bc_loss
from omiga.nets import policies

CONTINUOUS = LearnerSpec(num_agents=2, obs_dim=3, state_dim=2, action_sizes=(1, 2), discrete=False)
DISCRETE = LearnerSpec(num_agents=2, obs_dim=3, state_dim=2, action_sizes=(3, 3), discrete=True)


def test_bc_loss_on_a_hand_computed_example():
    assert float(bc_loss(jnp.array([[-1.0, -2.0], [-3.0, 0.0]]))) == pytest.approx(1.5)


@pytest.mark.parametrize("distribution", ["gaussian", "tanh-gaussian", "laplace"])
def test_continuous_loss_is_the_negative_log_likelihood(distribution: str):
    """The logged loss is -mean log pi, summed over each agent's real action dimensions (agent 0's padded
    dimension is ignored), under either policy distribution; saturated data actions (+-1) are included."""
    learner = make_learner("bc", CONTINUOUS, hidden=(8,), policy_distribution=distribution)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(CONTINUOUS, 16, seed=1)
    batch = batch.replace(actions=batch.actions.at[:4].set(jnp.sign(batch.actions[:4])) * CONTINUOUS.action_mask())
    _, metrics = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(0))
    out = learner.actor.apply(state.params["policy"], batch.obs)
    log_prob = reference_gaussian_log_prob(distribution, out, batch.actions, CONTINUOUS.action_mask())
    # float32's 1 - a^2 at a = 1 - 1.2e-7 keeps few digits: the tanh-Gaussian's Jacobian term agrees to ~1e-3 there
    assert float(metrics["policy_loss"]) == pytest.approx(-log_prob.mean(), rel=2e-3 if distribution == "tanh-gaussian" else 1e-5)


def test_gaussian_likelihood_of_a_saturated_action_is_a_squared_error():
    """Under 'gaussian', a data action at +1 costs (1 - tanh mu)^2 / (2 sigma^2) + log sigma + log(2 pi)/2, however
    far mu is; under 'tanh-gaussian' it is scored at atanh(1 - 1e-7) = 8.1, so a mean of 0 is penalised ~33 / sigma^2."""
    mean, log_std, a = jnp.array([[0.0]]), jnp.array([[0.0]]), jnp.array([[1.0]])
    mask = jnp.ones((1, 1))
    assert float(policies.gaussian_log_prob(mean, log_std, a, mask)[0]) == pytest.approx(-0.5 - 0.5 * np.log(2 * np.pi))
    u = np.arctanh(np.float32(1 - 1e-7))
    tanh_nll = -float(policies.tanh_gaussian_log_prob(mean, log_std, a, mask)[0])
    assert tanh_nll == pytest.approx(0.5 * u**2 + 0.5 * np.log(2 * np.pi) + np.log(1 - np.float32(1 - 1e-7) ** 2 + 1e-6),
                                     rel=1e-3)
    assert tanh_nll > 20


def test_gaussian_samples_stay_in_the_action_box():
    mean, log_std = jnp.full((1000, 2, 2), 0.9), jnp.full((1000, 2, 2), 0.5)
    mask = jnp.array([[1.0, 0.0], [1.0, 1.0]])
    a = np.asarray(policies.gaussian_sample(jax.random.PRNGKey(0), mean, log_std, mask))
    assert a.min() >= -1 and a.max() <= 1 and np.all(a[:, 0, 1] == 0)
    assert 0.2 < np.mean(a[:, 1, 0] == 1.0) < 0.6    # P(N(tanh 0.9, e^0.5) > 1) = 0.43: the clip holds real mass
    assert np.mean(a[:, 1, 0]) == pytest.approx(0.32, abs=0.08)   # E clip(N(0.72, 1.65^2), -1, 1)


def test_laplace_samples_stay_in_the_action_box_around_the_mean():
    mean, log_std = jnp.full((4000, 2, 2), 0.4), jnp.full((4000, 2, 2), np.log(0.2))
    mask = jnp.array([[1.0, 0.0], [1.0, 1.0]])
    a = np.asarray(policies.laplace_sample(jax.random.PRNGKey(0), mean, log_std, mask))
    assert a.min() >= -1 and a.max() <= 1 and np.all(a[:, 0, 1] == 0)
    assert np.median(a[:, 1, 0]) == pytest.approx(np.tanh(0.4), abs=0.02)
    assert np.mean(np.abs(a[:, 1, 0] - np.tanh(0.4))) == pytest.approx(0.2, abs=0.02)   # E|X - m| = b, barely clipped


def test_laplace_fit_of_an_expert_uniform_mixture_finds_the_expert_and_the_gaussian_does_not():
    """Half the data's actions are the expert's 0.8, half uniform on [-1, 1]: the absolute error the Laplace policy
    minimises is smallest at the data's median, the expert's action; the Gaussian's squared error at the mean, 0.4.
    With saturated actions clipped from Gaussian noise (N(0.7, 0.5) clipped to [-1, 1]), the median stays 0.7."""
    rng = np.random.default_rng(0)
    mixture = np.where(rng.random(4000) < 0.5, 0.8, rng.uniform(-1, 1, 4000))
    clipped = np.clip(rng.normal(0.7, 0.5, 4000), -1, 1)
    centres = np.linspace(-0.99, 0.99, 199)
    for data, median in ((mixture, 0.8), (clipped, 0.7)):
        a = jnp.asarray(data, jnp.float32)[:, None, None]
        mask = jnp.ones((1, 1))

        def best(log_prob):
            totals = [float(log_prob(jnp.full_like(a, np.arctanh(c)), jnp.zeros_like(a), a, mask).sum()) for c in centres]
            return centres[int(np.argmax(totals))]

        assert best(policies.laplace_log_prob) == pytest.approx(median, abs=0.03)
        assert best(policies.gaussian_log_prob) == pytest.approx(np.mean(data), abs=0.01)
    assert np.mean(mixture) < 0.45


def test_discrete_loss_is_the_masked_cross_entropy():
    learner = make_learner("bc", DISCRETE, hidden=(8,))
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(DISCRETE, 16, seed=2)
    _, metrics = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(0))
    logits = np.asarray(learner.actor.apply(state.params["policy"], batch.obs), np.float64)
    avail = np.asarray(batch.avail)
    logits = np.where(avail, logits, -np.inf)
    log_softmax = logits - np.log(np.sum(np.exp(logits - logits.max(-1, keepdims=True)), -1, keepdims=True)) \
        - logits.max(-1, keepdims=True)
    expected = -np.mean(np.take_along_axis(log_softmax, np.asarray(batch.actions)[..., None], -1))
    assert float(metrics["policy_loss"]) == pytest.approx(expected, rel=1e-5)


def test_lineage_never_steps_the_optimiser():
    """Continuous 'lineage' logs the same loss as BC but leaves the policy at its initial parameters."""
    spec = CONTINUOUS
    update = {compat: jax.jit(make_learner("bc", spec, hidden=(8,), compat=compat).update) for compat in ("none", "lineage")}
    learner = make_learner("bc", spec, hidden=(8,))
    init = learner.init(jax.random.PRNGKey(0))
    states = {compat: init for compat in update}
    for i in range(5):
        batch = random_batch(spec, 16, seed=i)
        losses = {}
        for compat in update:
            states[compat], metrics = update[compat](states[compat], batch, jax.random.PRNGKey(i))
            losses[compat] = float(metrics["policy_loss"])
        if i == 0:  # same parameters, same loss
            assert losses["lineage"] == pytest.approx(losses["none"])
    for a, b in zip(jax.tree_util.tree_leaves(init.params), jax.tree_util.tree_leaves(states["lineage"].params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    moved = [not np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(init.params),
                                                       jax.tree_util.tree_leaves(states["none"].params))]
    assert any(moved)
    assert int(states["lineage"].step) == 5


def test_discrete_lineage_is_bc():
    """The public discrete BC steps its optimiser: on discrete actions 'lineage' trains exactly as 'none'."""
    states, metrics = {}, {}
    for compat in ("none", "lineage"):
        learner = make_learner("bc", DISCRETE, hidden=(8,), compat=compat)
        update, state = jax.jit(learner.update), learner.init(jax.random.PRNGKey(0))
        for i in range(3):
            state, metrics[compat] = update(state, random_batch(DISCRETE, 16, seed=i), jax.random.PRNGKey(i))
        states[compat] = state
    leaves = {compat: jax.tree_util.tree_leaves((state.params, state.opt)) for compat, state in states.items()}
    for a, b in zip(leaves["none"], leaves["lineage"]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(metrics["lineage"]["policy_loss"]) == float(metrics["none"]["policy_loss"])
    init = make_learner("bc", DISCRETE, hidden=(8,)).init(jax.random.PRNGKey(0))
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(init.params),
                                                         jax.tree_util.tree_leaves(states["lineage"].params)))


def test_bc_imitates_a_constant_action():
    """A few hundred steps on data whose actions are 0.3 (agent 0) and (-0.5, 0.2) (agent 1): tanh(mean) fits them."""
    learner = make_learner("bc", CONTINUOUS, hidden=(16, 16), policy_lr=3e-3)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(CONTINUOUS, 64, seed=3)
    target = jnp.array([[0.3, 0.0], [-0.5, 0.2]])
    noise = 0.05 * jax.random.normal(jax.random.PRNGKey(1), batch.actions.shape)
    batch = batch.replace(actions=jnp.clip(target + noise, -1, 1) * CONTINUOUS.action_mask())

    def steps(state, _):
        state, metrics = learner.update(state, batch, jax.random.PRNGKey(0))
        return state, metrics["policy_loss"]

    state, _ = jax.jit(lambda s: jax.lax.scan(steps, s, None, length=600))(state)
    acted = learner.act(learner.policy_params(state), batch.obs, None, jax.random.PRNGKey(0), True)
    np.testing.assert_allclose(np.asarray(acted).mean(axis=0), np.asarray(target), atol=0.05)
