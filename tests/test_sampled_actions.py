"""A critic at many sampled actions per observation (CQL's proposals, OMAR's search) computes the observation's
part of its first layer once (``mlp_forward_sampled``): the same values and gradients as repeating the observation
for every sample, and OMAR's and CQL-MA's updates equal those of the per-sample formula."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_batch

import omiga.nets.layers as layers
from omiga.algos import LearnerSpec, make_learner
from omiga.nets.critics import LocalQ, TwinLocalQ
from omiga.nets.layers import mlp_forward_sampled, mlp_sampled_reference


def _mlp_params(dims: list[int], key: int, stack: tuple[int, ...] = ()) -> tuple[list, list]:
    keys = jax.random.split(jax.random.PRNGKey(key), 2 * len(dims))
    kernels = [jax.random.normal(keys[i], (*stack, a, b)) / np.sqrt(a) for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))]
    biases = [0.1 * jax.random.normal(keys[-1 - i], (*stack, b)) for i, b in enumerate(dims[1:])]
    return kernels, biases


def _value_and_grads(fn, kernels, biases, x, sampled, at: int, dtype: str = "float32"):
    def loss(kernels, biases, x, sampled):
        return jnp.sum(jnp.sin(fn(x, sampled, kernels, biases, at, dtype)))

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))(kernels, biases, x, sampled)


def _assert_trees_close(a, b, rtol: float = 1e-5, atol: float = 1e-6) -> None:
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=rtol, atol=atol)


# (hidden, out, where the sampled features go in the input): inside, first, last; no hidden layer; 1-unit output
SHAPES = [((16, 8), 1, 5), ((16,), 3, 0), ((32, 32), 1, 7), ((), 2, 3), ((), 1, 7)]


@pytest.mark.parametrize("hidden,out,at", SHAPES)
def test_float32_outputs_and_gradients_match_the_definition(hidden, out, at):
    """Outputs, kernel, bias and both inputs' gradients, at 5 samples of 2 features for 4 x 3 rows."""
    kernels, biases = _mlp_params([7 + 2, *hidden, out], key=0)
    x = jax.random.normal(jax.random.PRNGKey(1), (4, 3, 7))
    sampled = jax.random.normal(jax.random.PRNGKey(2), (5, 4, 3, 2))
    forward = jax.jit(mlp_forward_sampled, static_argnums=(4,))(x, sampled, kernels, biases, at)
    assert forward.shape == (5, 4, 3, out)
    np.testing.assert_allclose(forward, mlp_sampled_reference(x, sampled, kernels, biases, at), rtol=1e-5, atol=1e-6)
    _assert_trees_close(_value_and_grads(mlp_forward_sampled, kernels, biases, x, sampled, at),
                        _value_and_grads(mlp_sampled_reference, kernels, biases, x, sampled, at))


def test_vmapped_over_stacked_parameters():
    """As twin critic heads call it: one vmap over two stacked parameter sets."""
    kernels, biases = _mlp_params([6 + 3, 16, 16, 1], key=3, stack=(2,))
    x = jax.random.normal(jax.random.PRNGKey(4), (8, 6))
    sampled = jax.random.normal(jax.random.PRNGKey(5), (4, 8, 3))

    def grads(fn):
        loss = lambda ks, bs: jnp.sum(jnp.sin(jax.vmap(lambda k, b: fn(x, sampled, k, b, 6))(ks, bs)))
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(kernels, biases)

    _assert_trees_close(grads(mlp_forward_sampled), grads(mlp_sampled_reference))


def test_bfloat16_as_accurate_as_the_plain_bf16_formula():
    """Paper-sized layers: the bf16 sampled path is as close to the float32 formula as the plain bf16 formula is."""
    kernels, biases = _mlp_params([30 + 4, 256, 256, 1], key=6)
    x = jax.random.normal(jax.random.PRNGKey(7), (64, 3, 30))
    sampled = jnp.tanh(jax.random.normal(jax.random.PRNGKey(8), (6, 64, 3, 4)))
    exact = jax.tree_util.tree_leaves(_value_and_grads(mlp_sampled_reference, kernels, biases, x, sampled, 30))
    fast = jax.tree_util.tree_leaves(_value_and_grads(mlp_forward_sampled, kernels, biases, x, sampled, 30, "bfloat16"))
    plain = jax.tree_util.tree_leaves(_value_and_grads(mlp_sampled_reference, kernels, biases, x, sampled, 30, "bfloat16"))
    rel = lambda a, b: float(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64))
                             / max(np.linalg.norm(np.asarray(b, np.float64)), 1e-12))
    # the forward pass alone (nothing differentiated: the plain row-major path) too
    forward = [jax.jit(fn, static_argnums=(4, 5))(x, sampled, kernels, biases, 30, dtype)
               for fn, dtype in ((mlp_forward_sampled, "bfloat16"), (mlp_sampled_reference, "bfloat16"),
                                 (mlp_sampled_reference, "float32"))]
    for f, p, e in zip([*fast, forward[0]], [*plain, forward[1]], [*exact, forward[2]]):
        assert rel(f, e) <= 1.25 * rel(p, e) + 1e-3
        assert rel(f, e) < 0.1


@pytest.mark.parametrize("shared", [True, False], ids=["shared", "per-agent"])
@pytest.mark.parametrize("net", [LocalQ, TwinLocalQ])
def test_critic_at_sampled_actions_equals_repeated_observations(net, shared: bool):
    """Q at actions [2, 6, B, N, A] (two sample axes) and its parameter and action gradients, against the same
    critic given the observations repeated for every sample."""
    q = net((16, 8), 3, 2, False, shared)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 3, 4))
    actions = jax.random.uniform(jax.random.PRNGKey(2), (2, 6, 5, 3, 2), minval=-1.0, maxval=1.0)
    params = q.init(jax.random.PRNGKey(0), obs, actions[0, 0])
    repeated = jnp.broadcast_to(obs, (*actions.shape[:-1], 4))

    def value_and_grads(obs):
        loss = lambda p, a: jnp.sum(jnp.sin(q.apply(p, obs, a)))
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, actions)

    assert q.apply(params, obs, actions).shape == (*((2,) if net is TwinLocalQ else ()), 2, 6, 5, 3)
    _assert_trees_close(value_and_grads(obs), value_and_grads(repeated))


def test_sampled_actions_must_end_in_the_observations_rows():
    q = LocalQ((8,), 3, 2, False)
    obs = jnp.zeros((5, 3, 4))
    params = q.init(jax.random.PRNGKey(0), obs, jnp.zeros((5, 3, 2)))
    with pytest.raises(ValueError, match=r"sampled actions \(2, 4, 3, 2\) do not end in the observations' rows \(5, 3\)"):
        q.apply(params, obs, jnp.zeros((2, 4, 3, 2)))


CONTINUOUS = LearnerSpec(num_agents=3, obs_dim=4, state_dim=5, action_sizes=(1, 2, 2), discrete=False)


@pytest.mark.parametrize("algo,settings", [
    ("omar", {}), ("omar", {"compat": "lineage"}),
    ("cql-ma", {"bc_warm_start_steps": 0}), ("cql-ma", {"bc_warm_start_steps": 5}), ("cql-ma", {"compat": "lineage"}),
], ids=["omar", "omar-lineage", "cql-ma", "cql-ma-warm-start", "cql-ma-lineage"])
def test_update_equals_the_per_sample_formula(monkeypatch, algo: str, settings: dict):
    """One update (every metric and every new parameter) through the sampled-action path equals the update with
    each sampled action's critic input built in full (the observation repeated, then concatenated), which is
    what OMAR and CQL-MA computed before; and the update does go through that path."""
    learner = make_learner(algo, CONTINUOUS, hidden=(32, 32), cql_samples=4, **settings)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(CONTINUOUS, 16, seed=1)
    calls: list[int] = []

    def run(sampled_mlp):
        def counted(*args, **kwargs):
            calls.append(1)
            return sampled_mlp(*args, **kwargs)

        monkeypatch.setattr(layers, "mlp_forward_sampled", counted)
        new_state, metrics = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(2))
        monkeypatch.undo()
        return new_state, metrics

    fast_state, fast = run(mlp_forward_sampled)
    assert calls, "the update never evaluates a critic at sampled actions through mlp_forward_sampled"
    plain_state, plain = run(mlp_sampled_reference)
    for k in plain:
        np.testing.assert_allclose(fast[k], plain[k], rtol=1e-5, atol=1e-6, err_msg=k)
    _assert_trees_close(fast_state.params, plain_state.params, rtol=1e-5, atol=1e-6)
    _assert_trees_close(fast_state.target, plain_state.target, rtol=1e-5, atol=1e-6)
