"""OMIGA's equations and its update (its recovery of the optimal joint action from poor data is checked in
tests/test_learning.py, beside the other algorithms' learning checks)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import random_batch, reference_gaussian_log_prob

from omiga.algos import LearnerSpec, make_learner
from omiga.algos.omiga import auto_temperature, policy_weights, td_target, v_objective, weighted_log_likelihood
from omiga.nets.mixer import mix
from omiga.nets.policies import tanh_gaussian_log_prob


def test_v_objective_minimiser_self_normalises():
    """argmin_V E[exp(w (Q - V)/alpha) + w V / alpha] satisfies E_mu[exp(w (Q - V)/alpha)] = 1."""
    rng = np.random.default_rng(0)
    states, samples, alpha = 6, 400, 2.0
    q = jnp.asarray(rng.normal(size=(states, samples)) * 1.5 + rng.normal(size=(states, 1)))
    w = jnp.asarray(rng.uniform(0.3, 2.0, size=(states, 1)))
    v = jnp.zeros((states, 1))
    opt = optax.adam(0.05)
    opt_state = opt.init(v)
    loss = jax.jit(jax.value_and_grad(lambda v: sum(v_objective(w[s], q[s], v[s], alpha) for s in range(states))))
    for _ in range(3000):
        _, grad = loss(v)
        update, opt_state = opt.update(grad, opt_state)
        v = v + update
    normaliser = jnp.mean(jnp.exp(w * (q - v) / alpha), axis=1)
    np.testing.assert_allclose(np.asarray(normaliser), 1.0, atol=2e-3)
    closed_form = alpha / w[:, 0] * jnp.log(jnp.mean(jnp.exp(w * q / alpha), axis=1))
    np.testing.assert_allclose(np.asarray(v[:, 0]), np.asarray(closed_form), atol=5e-3)


def test_equations_on_a_hand_computed_example():
    w = jnp.array([[1.0, 2.0]])
    q = jnp.array([[3.0, 1.0]])
    v = jnp.array([[1.0, 2.0]])
    alpha = 2.0
    # z = w (q - v) / alpha = [1, -1]; m = max(1, -1) = 1
    expected_v = np.mean([np.exp(1 - 1) + np.exp(-1) * 1 * 1 / 2, np.exp(-1 - 1) + np.exp(-1) * 2 * 2 / 2])
    assert float(v_objective(w, q, v, alpha)) == pytest.approx(expected_v, rel=1e-6)
    np.testing.assert_allclose(np.asarray(policy_weights(w, q, v, alpha)), [[np.e, np.exp(-1)]], rtol=1e-6)
    # exponents beyond +-10 are clipped
    np.testing.assert_allclose(np.asarray(policy_weights(w, q + 100, v, alpha)), [[np.exp(10), np.exp(10)]], rtol=1e-6)
    assert float(td_target(jnp.array(1.0), jnp.array(0.0), 0.9, jnp.array(5.0))) == pytest.approx(5.5)
    assert float(td_target(jnp.array(1.0), jnp.array(1.0), 0.9, jnp.array(5.0))) == pytest.approx(1.0)
    assert float(mix(w, q, jnp.array([0.5]))[0]) == pytest.approx(1 * 3 + 2 * 1 + 0.5)
    assert float(weighted_log_likelihood(jnp.array([2.0, 1.0]), jnp.array([-1.0, -3.0]))) == pytest.approx(2.5)


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean, log_std, a = 0.3, np.log(0.7), 0.5
    u = np.arctanh(a)
    gaussian = -0.5 * ((u - mean) / 0.7) ** 2 - np.log(0.7) - 0.5 * np.log(2 * np.pi)
    expected = gaussian - np.log(1 - a**2 + 1e-6)
    got = tanh_gaussian_log_prob(jnp.array([[mean]]), jnp.array([[log_std]]), jnp.array([[a]]), jnp.ones((1, 1)))
    assert float(got[0]) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("algo, shared, distribution, alpha", [
    (algo, shared, distribution, 3.0) for algo in ("omiga", "omiga-w/o-w", "omiga-local-w") for shared in (True, False)
    for distribution in ("gaussian", "tanh-gaussian", "laplace")] + [
    ("omiga", True, "gaussian", "auto"), ("omiga-w/o-w", False, "tanh-gaussian", "auto")])
def test_update_reports_the_losses_it_minimises(algo, shared, distribution, alpha):
    """The update's q_loss / v_loss / policy_loss equal the losses recomputed from the networks by hand; with
    alpha 'auto' the first update's alpha is alpha_0 x the batch's reward std, and it is logged."""
    spec = LearnerSpec(num_agents=3, obs_dim=5, state_dim=4, action_sizes=(1, 2, 2), discrete=False)
    learner = make_learner(algo, spec, hidden=(16, 16), mixer_hidden=8, alpha=alpha, alpha_auto_base=0.7,
                           shared_params=shared, policy_distribution=distribution)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(spec, 32, seed=1)
    new_state, metrics = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(1))

    p, t = state.params, state.target
    q_t = learner.q_net.apply(t["q"], batch.obs, batch.actions)
    w_t, _ = learner.mixer.apply(t["mixer"], batch.state, batch.obs)
    w_reg = jnp.ones_like(w_t) if algo == "omiga-w/o-w" else w_t
    w_next, b_next = learner.mixer.apply(t["mixer"], batch.next_state, batch.next_obs)
    y = batch.reward + 0.99 * (1 - batch.terminal) * (jnp.sum(w_next * learner.v_net.apply(t["v"], batch.next_obs), -1) + b_next)
    w, b = learner.mixer.apply(p["mixer"], batch.state, batch.obs)
    q_tot = jnp.sum(w * learner.q_net.apply(p["q"], batch.obs, batch.actions), -1) + b
    v = learner.v_net.apply(p["v"], batch.obs)
    x = np.asarray(w_reg * (q_t - v), np.float64)
    used_alpha = 0.7 * np.asarray(batch.reward, np.float64).std() if alpha == "auto" else alpha
    assert ("alpha" in metrics) == (alpha == "auto")   # a fixed-alpha run's metrics keep their columns
    if alpha == "auto":
        assert float(metrics["alpha"]) == pytest.approx(used_alpha, rel=1e-4)
    z = np.clip(x / used_alpha, -10, 10)
    m = max(z.max(), -1.0)
    expected_v_loss = np.mean(np.exp(z - m) + np.exp(-m) * np.asarray(w_reg * v) / used_alpha)
    out = learner.actor.apply(p["policy"], batch.obs)
    log_prob = reference_gaussian_log_prob(distribution, out, batch.actions, spec.action_mask())
    expected_pi_loss = -np.mean(np.exp(z) * np.asarray(log_prob))

    assert float(metrics["q_loss"]) == pytest.approx(float(jnp.mean((y - q_tot) ** 2)), rel=1e-4)
    assert float(metrics["v_loss"]) == pytest.approx(float(expected_v_loss), rel=1e-4)
    assert float(metrics["policy_loss"]) == pytest.approx(float(expected_pi_loss), rel=1e-4)
    assert int(new_state.step) == 1
    # targets moved by exactly tau towards the new online parameters
    leaf = lambda tree: jax.tree_util.tree_leaves(tree)[0]
    np.testing.assert_allclose(np.asarray(leaf(new_state.target["v"])),
                               np.asarray(0.995 * leaf(t["v"]) + 0.005 * leaf(new_state.params["v"])), rtol=1e-5, atol=1e-7)


def test_auto_temperature_is_the_data_reward_std_and_scales_with_the_rewards():
    """alpha 'auto' is alpha_0 x the root of the mean of the batches' reward variances so far; rewards x 10 give
    alpha x 10 at every step, and with Q and V x 10 (w unchanged) the same policy weights and the same V loss."""
    rng = np.random.default_rng(4)
    w = jnp.asarray(rng.uniform(0.2, 2.0, size=(64, 3)), jnp.float32)
    var = {1: jnp.zeros(()), 10: jnp.zeros(())}
    batch_vars = []
    for step in range(6):
        reward = jnp.asarray(rng.normal(size=64) * 1.5 + 3.0, jnp.float32)
        alpha, var[1] = auto_temperature(reward, var[1], jnp.asarray(step), 0.8)
        alpha10, var[10] = auto_temperature(10 * reward, var[10], jnp.asarray(step), 0.8)
        batch_vars.append(float(np.var(np.asarray(reward, np.float64))))
        assert float(alpha) == pytest.approx(0.8 * np.sqrt(np.mean(batch_vars)), rel=1e-5)
        assert float(alpha10) == pytest.approx(10 * float(alpha), rel=1e-5)
        q = jnp.asarray(rng.normal(size=(64, 3)) * 3, jnp.float32)
        v = jnp.asarray(rng.normal(size=(64, 3)), jnp.float32)
        np.testing.assert_allclose(np.asarray(policy_weights(w, 10 * q, 10 * v, alpha10)),
                                   np.asarray(policy_weights(w, q, v, alpha)), rtol=1e-5)
        assert float(v_objective(w, 10 * q, 10 * v, alpha10)) == pytest.approx(float(v_objective(w, q, v, alpha)), rel=1e-5)
    # a constant added to every reward (an alive bonus) does not move it
    shifted, _ = auto_temperature(reward + 5.0, jnp.zeros(()), jnp.asarray(0), 0.8)
    first, _ = auto_temperature(reward, jnp.zeros(()), jnp.asarray(0), 0.8)
    assert float(shifted) == pytest.approx(float(first), rel=1e-5)


def test_auto_alpha_is_the_same_in_reward_units_in_training(tmp_path):
    """Training on a dataset and on the same dataset with rewards x 10, same seeds: every logged alpha is x 10 (it
    reads the same minibatches' rewards), in each seed of a vmapped pair."""
    import csv
    import dataclasses

    from helpers import make_synthetic_dataset

    from omiga.train.fit import TrainConfig, fit
    from omiga.train.sampler import learner_spec

    dataset = make_synthetic_dataset(num_agents=2, episodes=6, seed=3)
    logged = {}
    for scale in (1.0, 10.0):
        data = dataclasses.replace(dataset, reward=dataset.reward * np.float32(scale))
        learner = make_learner("omiga", learner_spec(data, "global"), hidden=(8,), mixer_hidden=4, alpha="auto")
        config = TrainConfig(steps=60, batch_size=16, seeds=(0, 1), obs_mode="global", eval_every=0, log_every=20,
                             checkpoint_every=60, out_dir=str(tmp_path / str(scale)), tensorboard=False, progress=False)
        fit(learner, data, config)
        logged[scale] = [(r["step"], r["seed"], float(r["alpha"])) for r in csv.DictReader((tmp_path / str(scale) / "metrics.csv").open())]
    assert len(logged[1.0]) == 6 and len({a for *_, a in logged[1.0]}) == 6   # every step and seed its own
    for (step, seed, alpha), (step10, seed10, alpha10) in zip(logged[1.0], logged[10.0], strict=True):
        assert (step, seed) == (step10, seed10) and alpha10 == pytest.approx(10 * alpha, rel=1e-5)
    # and it is the data's reward std: 3 (the default alpha_0) x the std of the rewards, to the batches' noise
    assert logged[1.0][-1][2] == pytest.approx(3.0 * float(dataset.reward.std()), rel=0.25)


class _Scaled:
    """A critic network whose outputs are ``scale`` x the wrapped one's (the mixer's b, not its weights w): a
    critic of the same parameters on rewards x scale, which identically initialised networks are not."""

    def __init__(self, net, scale: float, mixer: bool = False):
        self.net, self.scale, self.mixer = net, scale, mixer

    def apply(self, params, *inputs):
        out = self.net.apply(params, *inputs)
        return (out[0], self.scale * out[1]) if self.mixer else self.scale * out


@pytest.mark.parametrize("alpha", ["auto", 0.1])
def test_auto_alpha_training_is_invariant_to_the_reward_scale(alpha):
    """Rewards x 10, same seed and batches: under alpha 'auto' every update's alpha is 10 x the other run's and the
    policy weights, and so the policy, stay the same; under a fixed alpha they do not.

    Networks initialised alike do not make a critic x 10 (their outputs start at the same scale, and Adam's steps do
    not grow with the loss), so the x10 run's Q, V and b are the same networks with outputs scaled by 10: the critic
    that rewards x 10 ask for. Their losses are then 100 x (Q, mixer) and, with alpha x 10, 1 x (V) the first run's
    as functions of the parameters, which Adam (without gradient clipping, whose threshold is not scale-free)
    follows along the same parameter path."""
    spec = LearnerSpec(num_agents=3, obs_dim=5, state_dim=4, action_sizes=(1, 2, 2), discrete=False)
    # alpha_0 0.1: weights well away from 1 (at 3 they start near 1, where any alpha would leave them alike)
    options = dict(hidden=(16, 16), mixer_hidden=8, alpha=alpha, alpha_auto_base=0.1, grad_clip=None,
                   compute_dtype="float32")
    plain, scaled = make_learner("omiga", spec, **options), make_learner("omiga", spec, **options)
    scaled.q_net, scaled.v_net = _Scaled(scaled.q_net, 10.0), _Scaled(scaled.v_net, 10.0)
    scaled.mixer = _Scaled(scaled.mixer, 10.0, mixer=True)
    states = dict.fromkeys(("plain", "scaled"), plain.init(jax.random.PRNGKey(5)))   # the same parameters
    updates = {"plain": jax.jit(plain.update), "scaled": jax.jit(scaled.update)}
    same_weights = []
    for step in range(30):
        batch = random_batch(spec, 64, seed=step)
        batches = {"plain": batch, "scaled": batch.replace(reward=10.0 * batch.reward)}
        metrics = {}
        for run in states:
            states[run], metrics[run] = updates[run](states[run], batches[run], jax.random.PRNGKey(step))
        if alpha == "auto":
            assert float(metrics["scaled"]["alpha"]) == pytest.approx(10 * float(metrics["plain"]["alpha"]), rel=1e-5)
        same_weights.append(all(float(metrics["scaled"][k]) == pytest.approx(float(metrics["plain"][k]), rel=1e-4)
                                for k in ("weight_mean", "weight_max")))
    leaves = {run: jax.tree_util.tree_leaves(states[run].params["policy"]) for run in states}
    same_policy = all(np.allclose(a, b, rtol=1e-4, atol=1e-6) for a, b in zip(leaves["plain"], leaves["scaled"]))
    if alpha == "auto":
        assert all(same_weights) and same_policy
    else:
        assert not any(same_weights) and not same_policy


def test_fixed_alpha_state_keeps_its_layout():
    """A fixed-alpha learner's state is the one its checkpoints hold (they load as before); 'auto' adds its
    running variance."""
    from flax import serialization

    spec = LearnerSpec(num_agents=2, obs_dim=3, state_dim=4, action_sizes=(1, 1), discrete=False)
    fixed = make_learner("omiga", spec, hidden=(8,), mixer_hidden=4).init(jax.random.PRNGKey(0))
    auto = make_learner("omiga", spec, hidden=(8,), mixer_hidden=4, alpha="auto").init(jax.random.PRNGKey(0))
    assert set(serialization.to_state_dict(fixed)) == {"params", "target", "opt", "step"}
    assert set(serialization.to_state_dict(auto)) == {"params", "target", "opt", "step", "reward_var"}


def test_alpha_auto_from_the_command_line():
    """``--alpha auto`` reaches the config as 'auto', a number as a float, anything else is one line naming --alpha."""
    from omiga.algos import make_config
    from omiga.cli.main import build_parser
    from omiga.cli.options import given
    from omiga.cli.train import ALGO_PREFIX
    from omiga.errors import OmigaInputError

    parse = lambda *flags: given(build_parser().parse_args(["train", "--dataset", "x.h5", *flags]), ALGO_PREFIX)
    assert parse("--alpha", "auto", "--alpha-auto-base", "2") == {"alpha": "auto", "alpha_auto_base": 2.0}
    assert parse("--alpha", "3") == {"alpha": 3.0}
    assert make_config("omiga", **parse("--alpha", "auto")).alpha == "auto"
    with pytest.raises(OmigaInputError, match=r"^--alpha: must be > 0 or 'auto', got 'fast'$"):
        make_config("omiga", **parse("--alpha", "fast"))


@pytest.mark.parametrize("weighting", ["global", "local"])
def test_mixer_weights_are_non_negative(weighting):
    spec = LearnerSpec(num_agents=4, obs_dim=6, state_dim=9, action_sizes=(2,) * 4, discrete=False)
    learner = make_learner("omiga", spec, hidden=(16,), mixer_hidden=8, weighting=weighting, q_lr=0.05)
    state = learner.init(jax.random.PRNGKey(3))
    update = jax.jit(learner.update)
    for i in range(20):  # large steps push the heads' raw outputs to both signs
        state, _ = update(state, random_batch(spec, 64, seed=i), jax.random.PRNGKey(i))
    batch = random_batch(spec, 512, seed=99)
    w, _ = learner.mixer.apply(state.params["mixer"], batch.state * 10, batch.obs * 10)
    assert w.shape == (512, 4)
    assert bool(jnp.all(w >= 0))


@pytest.mark.parametrize("inputs", ["state", "zscored-state", "views"])
@pytest.mark.parametrize("shared_hidden", [False, True])
def test_mixer_reads_the_chosen_input(inputs, shared_hidden):
    """w and b are a function of the raw state, the state z-scored within the vector, or the agents' views
    concatenated, and of nothing else; the shared layout has one hidden layer and one pair of heads."""
    spec = LearnerSpec(num_agents=3, obs_dim=5, state_dim=4, action_sizes=(2,) * 3, discrete=False)
    learner = make_learner("omiga", spec, hidden=(16,), mixer_hidden=8, mixer_input=inputs,
                           mixer_shared_hidden=shared_hidden, compute_dtype="float32")
    params = learner.init(jax.random.PRNGKey(0)).params["mixer"]
    assert set(params["params"]) == ({"hidden", "heads"} if shared_hidden else {"w", "b"})
    first_layer = params["params"]["hidden" if shared_hidden else "w"]["Dense_0"]["kernel"]
    assert first_layer.shape[0] == (15 if inputs == "views" else 4)
    batch = random_batch(spec, 16, seed=2)
    apply = lambda state, obs: learner.mixer.apply(params, state, obs)
    w, b = apply(batch.state, batch.obs)
    assert w.shape == (16, 3) and b.shape == (16,) and bool(jnp.all(w >= 0))
    moved_state = apply(3.0 * batch.state + 1.0, batch.obs)       # an affine change of the state...
    moved_obs = apply(batch.state, batch.obs + 1.0)                # ... or of the views
    same = lambda x, y: np.allclose(np.asarray(x[0]), np.asarray(y[0]), atol=1e-5) and np.allclose(x[1], y[1], atol=1e-5)
    assert same(moved_state, (w, b)) == (inputs != "state")        # z-scoring and the views ignore it
    assert same(moved_obs, (w, b)) == (inputs != "views")


def test_mixer_views_match_the_authors_layout():
    """'views' with the shared hidden layer computes |W2 relu(W1 [o_1, ..., o_N] + c1) + c2| and the b head
    from the same hidden layer, as the authors' MixNet does (agents' views in agent order)."""
    spec = LearnerSpec(num_agents=2, obs_dim=3, state_dim=4, action_sizes=(1, 1), discrete=False)
    learner = make_learner("omiga", spec, hidden=(8,), mixer_hidden=5, mixer_input="views", mixer_shared_hidden=True,
                           compute_dtype="float32")
    params = learner.init(jax.random.PRNGKey(1)).params["mixer"]["params"]
    batch = random_batch(spec, 7, seed=3)
    w, b = learner.mixer.apply({"params": params}, batch.state, batch.obs)
    x = np.concatenate([np.asarray(batch.obs[:, 0]), np.asarray(batch.obs[:, 1])], axis=-1)
    h = np.maximum(x @ np.asarray(params["hidden"]["Dense_0"]["kernel"]) + np.asarray(params["hidden"]["Dense_0"]["bias"]), 0)
    out = h @ np.asarray(params["heads"]["Dense_0"]["kernel"]) + np.asarray(params["heads"]["Dense_0"]["bias"])
    np.testing.assert_allclose(np.asarray(w), np.abs(out[:, :2]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(b), out[:, 2], rtol=1e-5, atol=1e-6)


def test_mixer_input_is_validated():
    from omiga.algos.config import OmigaConfig
    from omiga.errors import OmigaInputError

    with pytest.raises(OmigaInputError, match="mixer-input: must be one of .state., .zscored-state., .views."):
        OmigaConfig(mixer_input="obs")
