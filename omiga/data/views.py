"""Observation modes: how the per-agent inputs of a learner are derived from stored data.

``local``: MaMuJoCo's ``agent_obsk`` partial view, as stored in ``obs``.
``global``: what the paper's code fed every agent: the full environment state with the agent's one-hot
id appended, z-scored within the vector. It is derived from ``state`` on the fly (inside the jitted
sampler and policy), so datasets store the raw state once.
"""

from __future__ import annotations

import jax.numpy as jnp

OBS_MODES = ("global", "local")


def global_view(state: jnp.ndarray, num_agents: int) -> jnp.ndarray:
    """state [..., S] -> [..., N, S + N]: zscore(concat(state, onehot(i))) for every agent i."""
    tiled = jnp.broadcast_to(state[..., None, :], (*state.shape[:-1], num_agents, state.shape[-1]))
    ids = jnp.broadcast_to(jnp.eye(num_agents, dtype=state.dtype), (*state.shape[:-1], num_agents, num_agents))
    x = jnp.concatenate([tiled, ids], axis=-1)
    mean = x.mean(axis=-1, keepdims=True)
    std = x.std(axis=-1, keepdims=True)
    return (x - mean) / jnp.maximum(std, 1e-8)


def agent_inputs(mode: str, stored_mode: str, state: jnp.ndarray, obs: jnp.ndarray | None, num_agents: int) -> jnp.ndarray:
    """The learner's per-agent inputs [..., N, D] for observation ``mode`` from stored ``state``/``obs``.

    ``stored_mode`` says what ``obs`` already holds (imported paper files store the global view).
    """
    if mode == stored_mode:
        return obs
    if mode == "global":
        return global_view(state, num_agents)
    raise ValueError(f"cannot derive observation mode '{mode}' from stored '{stored_mode}' observations")


def input_dim(mode: str, stored_mode: str, state_dim: int, obs_dim: int, num_agents: int) -> int:
    """Size D of :func:`agent_inputs`' last axis."""
    if mode == stored_mode:
        return obs_dim
    return state_dim + num_agents
