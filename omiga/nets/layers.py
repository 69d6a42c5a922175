"""Building blocks: a dense layer with an optional bf16 matmul, an MLP, and agent-batched MLPs.

``compute_dtype="bfloat16"`` runs each matmul on bf16 inputs with float32 accumulation
(``preferred_element_type``), keeping float32 master weights, biases and activations; on CPUs with
AMX this is several times faster than a float32 matmul.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

# PyTorch's default nn.Linear weight init (kaiming-uniform, a = sqrt(5)), as in the paper's code.
torch_default_kernel = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


class Dense(nn.Module):
    """y = x W + b, with the matmul done in ``compute_dtype`` and accumulated in float32."""

    features: int
    compute_dtype: str = "float32"
    kernel_init: nn.initializers.Initializer = torch_default_kernel

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        dtype = jnp.dtype(self.compute_dtype)
        y = jnp.dot(x.astype(dtype), kernel.astype(dtype), preferred_element_type=jnp.float32)
        return y + bias


class MLP(nn.Module):
    """ReLU MLP: ``hidden`` layers, then a linear output of size ``out``."""

    hidden: Sequence[int]
    out: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for width in self.hidden:
            x = nn.relu(Dense(width, self.compute_dtype)(x))
        return Dense(self.out, self.compute_dtype)(x)


class AgentMLP(nn.Module):
    """An MLP applied to every agent of ``x [..., N, D]`` -> ``[..., N, out]``.

    ``shared=True``: one set of parameters, with a one-hot agent id appended to each input (the paper's
    choice). ``shared=False``: separate parameters per agent, evaluated as one batched matmul.
    """

    hidden: Sequence[int]
    out: int
    num_agents: int
    shared: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        if self.shared:
            ids = jnp.broadcast_to(jnp.eye(self.num_agents, dtype=x.dtype), (*x.shape[:-2], self.num_agents, self.num_agents))
            return MLP(self.hidden, self.out, self.compute_dtype)(jnp.concatenate([x, ids], axis=-1))
        per_agent = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                            in_axes=-2, out_axes=-2, axis_size=self.num_agents)
        return per_agent(self.hidden, self.out, self.compute_dtype)(x)
