"""Value-decomposition mixers: Q_tot = sum_i w_i Q_i + b and V_tot = sum_i w_i V_i + b, with w_i >= 0.

w is the absolute value of a linear head (so the decomposition is monotone in every local value), b a
second head. Both read the global state (:class:`StateMixer`, OMIGA) or w_i reads only agent i's
observation (:class:`LocalWeightMixer`, the paper's ``omiga-local-w`` ablation).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from omiga.nets.layers import MLP, AgentMLP


class StateMixer(nn.Module):
    """w(s) = |MLP_w(s)| in R^N, b(s) = MLP_b(s), one hidden layer each."""

    num_agents: int
    hidden: int = 64
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, state: jnp.ndarray, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        del obs
        w = jnp.abs(MLP((self.hidden,), self.num_agents, self.compute_dtype, name="w")(state))
        b = MLP((self.hidden,), 1, self.compute_dtype, name="b")(state)[..., 0]
        return w, b


class LocalWeightMixer(nn.Module):
    """w_i(o_i) = |MLP_w(o_i, id_i)|, b(s) = MLP_b(s)."""

    num_agents: int
    hidden: int = 64
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, state: jnp.ndarray, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        w = jnp.abs(AgentMLP((self.hidden,), 1, self.num_agents, True, self.compute_dtype, name="w")(obs)[..., 0])
        b = MLP((self.hidden,), 1, self.compute_dtype, name="b")(state)[..., 0]
        return w, b


def mix(w: jnp.ndarray, local_values: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """sum_i w_i x_i + b over the agent axis: [..., N], [..., N], [...] -> [...]."""
    return jnp.sum(w * local_values, axis=-1) + b
