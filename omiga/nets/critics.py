"""Per-agent value networks and the actor, each applied to all agents at once ([..., N, *])."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from omiga.config import PolicyDistribution
from omiga.nets import policies
from omiga.nets.layers import AgentMLP


class LocalQ(nn.Module):
    """Q_i(o_i, a_i) -> [..., N]. Continuous: the action is an input. Discrete: one output per action,
    read at ``actions`` (or all K values returned when ``actions`` is None).

    Continuous actions with extra leading axes, ``[*S, B.., N, A]`` at ``obs [B.., N, D]``, are that many sampled
    actions per observation -> ``[*S, B.., N]``: the observation's part of the first layer is computed once for
    all of them (:func:`omiga.nets.layers.mlp_forward_sampled`), as if ``obs`` were broadcast to every sample."""

    hidden: Sequence[int]
    num_agents: int
    num_actions: int
    discrete: bool
    shared: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jnp.ndarray, actions: jnp.ndarray | None) -> jnp.ndarray:
        if not self.discrete:
            mlp = AgentMLP(self.hidden, 1, self.num_agents, self.shared, self.compute_dtype)
            if actions.ndim == obs.ndim:
                return mlp(jnp.concatenate([obs, actions], axis=-1))[..., 0]
            samples = actions.shape[:actions.ndim - obs.ndim]
            if actions.shape[len(samples):-1] != obs.shape[:-1]:
                raise ValueError(f"sampled actions {actions.shape} do not end in the observations' rows {obs.shape[:-1]}")
            flat = actions.reshape(-1, *obs.shape[:-1], actions.shape[-1])
            return mlp(obs, flat)[..., 0].reshape(*samples, *obs.shape[:-1])
        q_all = AgentMLP(self.hidden, self.num_actions, self.num_agents, self.shared, self.compute_dtype)(obs)
        if actions is None:
            return q_all
        return jnp.take_along_axis(q_all, actions[..., None].astype(jnp.int32), axis=-1)[..., 0]


class TwinLocalQ(nn.Module):
    """Two independent :class:`LocalQ` heads (clipped double Q: BCQ, ICQ, OMAR) -> [2, ..., N].

    Both heads are evaluated in one batched call (their parameters are stacked on a leading axis of 2).
    """

    hidden: Sequence[int]
    num_agents: int
    num_actions: int
    discrete: bool
    shared: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jnp.ndarray, actions: jnp.ndarray | None) -> jnp.ndarray:
        twin = nn.vmap(LocalQ, variable_axes={"params": 0}, split_rngs={"params": True},
                       in_axes=None, out_axes=0, axis_size=2)
        return twin(self.hidden, self.num_agents, self.num_actions, self.discrete, self.shared,
                    self.compute_dtype, name="heads")(obs, actions)


def twin_head_params(params: dict, index: int) -> dict:
    """The parameters of head ``index`` of a :class:`TwinLocalQ`, usable with :class:`LocalQ` of the same
    settings: evaluates one head alone (e.g. OMAR's actor and action search read only Q1)."""
    return {"params": jax.tree_util.tree_map(lambda x: x[index], params["params"]["heads"])}


class LocalV(nn.Module):
    """V_i(o_i) -> [..., N]."""

    hidden: Sequence[int]
    num_agents: int
    shared: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        return AgentMLP(self.hidden, 1, self.num_agents, self.shared, self.compute_dtype)(obs)[..., 0]


class Actor(nn.Module):
    """pi_i(a_i | o_i): tanh-Gaussian parameters [..., N, 2A] or categorical logits [..., N, K]."""

    hidden: Sequence[int]
    num_agents: int
    action_dim: int
    discrete: bool
    shared: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        width = self.action_dim if self.discrete else 2 * self.action_dim
        return AgentMLP(self.hidden, width, self.num_agents, self.shared, self.compute_dtype)(obs)


class DeterministicActor(nn.Module):
    """mu_i(o_i) = tanh(MLP(o_i)) in [-1, 1]^A (TD3-style deterministic policy, OMAR) -> [..., N, A];
    padded action dimensions are the caller's to zero."""

    hidden: Sequence[int]
    num_agents: int
    action_dim: int
    shared: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        return jnp.tanh(AgentMLP(self.hidden, self.action_dim, self.num_agents, self.shared, self.compute_dtype)(obs))


_LOG_PROB = {"gaussian": policies.gaussian_log_prob, "laplace": policies.laplace_log_prob,
             "tanh-gaussian": policies.tanh_gaussian_log_prob}
_SAMPLE = {"gaussian": policies.gaussian_sample, "laplace": policies.laplace_sample,
           "tanh-gaussian": policies.tanh_gaussian_sample}
"""Each continuous :data:`omiga.config.PolicyDistribution`'s log-density and sampler (:mod:`omiga.nets.policies`)."""


def actor_log_prob(discrete: bool, out: jnp.ndarray, actions: jnp.ndarray, avail: jnp.ndarray | None,
                   action_mask: jnp.ndarray, distribution: PolicyDistribution = "tanh-gaussian") -> jnp.ndarray:
    """log pi_i(a_i | o_i) [..., N] from the actor's output (continuous: under ``distribution``)."""
    if discrete:
        return policies.categorical_log_prob(out, avail, actions)
    mean, log_std = policies.split_gaussian_head(out)
    return _LOG_PROB[distribution](mean, log_std, actions, action_mask)


def actor_sample(out: jnp.ndarray, action_mask: jnp.ndarray, key: jax.Array,
                 distribution: PolicyDistribution = "tanh-gaussian") -> jnp.ndarray:
    """A continuous action sampled from the actor's output under ``distribution``."""
    mean, log_std = policies.split_gaussian_head(out)
    return _SAMPLE[distribution](key, mean, log_std, action_mask)


def actor_action(discrete: bool, out: jnp.ndarray, avail: jnp.ndarray | None, action_mask: jnp.ndarray,
                 key: jax.Array, deterministic: bool, distribution: PolicyDistribution = "tanh-gaussian") -> jnp.ndarray:
    """Greedy / tanh(mean) when ``deterministic`` (every continuous distribution), else a sample."""
    if discrete:
        return policies.categorical_mode(out, avail) if deterministic else policies.categorical_sample(key, out, avail)
    if deterministic:
        return policies.tanh_gaussian_mode(policies.split_gaussian_head(out)[0], action_mask)
    return actor_sample(out, action_mask, key, distribution)
