"""The fast MLP path (feature-major, hand-written backward, optional bf16 matmuls) computes the plain formula."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_batch

import omiga.nets.layers as layers
from omiga.nets.layers import MLP, AgentMLP, Dense, mlp_forward, mlp_reference


class PlainMLP(nn.Module):
    """The straightforward stack of Dense layers the fast path replaces."""

    hidden: tuple[int, ...]
    out: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(Dense(width, self.compute_dtype)(x))
        return Dense(self.out, self.compute_dtype)(x)


def value_and_grads(module, params, x):
    def loss(p, x):
        return jnp.sum(jnp.sin(module.apply(p, x)))

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, x)


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


SHAPES = [((16, 8), 1), ((16, 8), 5), ((16,), 3), ((), 2), ((40, 24), 1)]


@pytest.mark.parametrize("hidden,out", SHAPES)
def test_same_parameters_as_dense_stack(hidden, out):
    x = jnp.ones((3, 7))
    fast = MLP(hidden, out).init(jax.random.PRNGKey(0), x)
    plain = PlainMLP(hidden, out).init(jax.random.PRNGKey(0), x)
    assert jax.tree_util.tree_structure(fast) == jax.tree_util.tree_structure(plain)
    for a, b in zip(jax.tree_util.tree_leaves(fast), jax.tree_util.tree_leaves(plain)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("hidden,out", SHAPES)
def test_float32_outputs_and_gradients_match_plain_formula(hidden, out):
    x = jax.random.normal(jax.random.PRNGKey(1), (4, 9, 7))
    params = MLP(hidden, out).init(jax.random.PRNGKey(0), x)
    (v_fast, (g_fast, gx_fast)) = value_and_grads(MLP(hidden, out), params, x)
    (v_plain, (g_plain, gx_plain)) = value_and_grads(PlainMLP(hidden, out), params, x)
    np.testing.assert_allclose(v_fast, v_plain, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(g_fast), jax.tree_util.tree_leaves(g_plain)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(gx_fast, gx_plain, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("hidden,out", [((256, 256), 1), ((256, 256), 8), ((64,), 6)])
def test_bfloat16_as_accurate_as_plain_bf16_formula(hidden, out):
    """Paper-sized layers: the fast bf16 path is as close to the float32 formula as the plain bf16 one.

    (bf16 rounding of the inputs and of ReLU pre-activations near 0 gives ~0.5-3% relative error on the
    weight gradients and ~6% on the input gradient, for either path.)
    """
    x = jax.random.normal(jax.random.PRNGKey(1), (128, 3, 30))
    params = MLP(hidden, out).init(jax.random.PRNGKey(0), x)
    assert MLP(hidden, out, "bfloat16").apply(params, x).dtype == jnp.float32
    fast = jax.tree_util.tree_leaves(value_and_grads(MLP(hidden, out, "bfloat16"), params, x))
    plain = jax.tree_util.tree_leaves(value_and_grads(PlainMLP(hidden, out, "bfloat16"), params, x))
    exact = jax.tree_util.tree_leaves(value_and_grads(PlainMLP(hidden, out, "float32"), params, x))
    for f, p, e in zip(fast, plain, exact):
        assert rel_err(f, e) <= 1.25 * rel_err(p, e) + 1e-3
        assert rel_err(f, e) < 0.1


def test_functional_forms_agree_and_vmap_over_seeds():
    """mlp_forward == mlp_reference, also under vmap over stacked (per-seed) parameters."""
    dims = [11, 32, 32, 4]
    keys = jax.random.split(jax.random.PRNGKey(0), 2 * len(dims))
    kernels = [jax.random.normal(keys[i], (5, a, b)) / np.sqrt(a) for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))]
    biases = [0.1 * jax.random.normal(keys[-1 - i], (5, b)) for i, b in enumerate(dims[1:])]
    x = jax.random.normal(jax.random.PRNGKey(2), (5, 64, 11))

    def loss(fn, ks, bs, x):
        return jnp.sum(fn(x, ks, bs) ** 2)

    grads = {name: jax.jit(jax.vmap(jax.grad(lambda ks, bs, x, fn=fn: loss(fn, ks, bs, x), argnums=(0, 1))))(kernels, biases, x)
             for name, fn in (("fast", mlp_forward), ("plain", mlp_reference))}
    for a, b in zip(jax.tree_util.tree_leaves(grads["fast"]), jax.tree_util.tree_leaves(grads["plain"])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_agent_mlp_unshared_uses_fast_path():
    x = jax.random.normal(jax.random.PRNGKey(1), (6, 3, 5))
    net = AgentMLP((16,), 2, num_agents=3, shared=False)
    params = net.init(jax.random.PRNGKey(0), x)
    y = net.apply(params, x)
    manual = jnp.stack([mlp_reference(x[:, i], [params["params"]["VmapMLP_0"][f"Dense_{j}"]["kernel"][i] for j in range(2)],
                                      [params["params"]["VmapMLP_0"][f"Dense_{j}"]["bias"][i] for j in range(2)])
                        for i in range(3)], axis=1)
    np.testing.assert_allclose(y, manual, rtol=1e-5, atol=1e-6)


def test_omiga_update_same_with_fast_and_plain_layers(monkeypatch):
    """One full OMIGA update (float32) gives the same metrics and parameters through either MLP path,
    and the bfloat16 update runs and stays close."""
    from omiga.algos import LearnerSpec, make_learner

    spec = LearnerSpec(num_agents=2, obs_dim=6, state_dim=6, action_sizes=(2, 2), discrete=False)
    batch = random_batch(spec, 16, seed=0)

    def run(dtype):
        learner = make_learner("omiga", spec, hidden=(32, 32), mixer_hidden=8, compute_dtype=dtype)
        state = learner.init(jax.random.PRNGKey(0))
        return jax.jit(learner.update)(state, batch, jax.random.PRNGKey(1))

    fast_state, fast = run("float32")
    monkeypatch.setattr(layers, "mlp_forward", layers.mlp_reference)
    plain_state, plain = run("float32")
    monkeypatch.undo()
    for k in plain:
        np.testing.assert_allclose(fast[k], plain[k], rtol=1e-4, atol=1e-5, err_msg=k)
    for a, b in zip(jax.tree_util.tree_leaves(fast_state.params), jax.tree_util.tree_leaves(plain_state.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    _, bf16 = run("bfloat16")
    for k in ("q_loss", "v_loss", "policy_loss"):
        assert np.isfinite(bf16[k]) and rel_err(bf16[k], plain[k]) < 5e-2, k
