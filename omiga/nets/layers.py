"""Building blocks: a dense layer with an optional bf16 matmul, an MLP, and agent-batched MLPs.

``compute_dtype="bfloat16"`` runs each matmul on bf16 inputs with float32 accumulation
(``preferred_element_type``), keeping float32 master weights, biases and losses; on CPUs with AMX
this is several times faster than a float32 matmul.

Speed (XLA on CPU): :class:`MLP` evaluates its layers with :func:`mlp_forward`, a feature-major
formulation with a hand-written backward pass. XLA:CPU runs a matmul through its fast YNNPACK kernels
(bf16 on AMX) only when neither operand contracts over its leading axis; the weight gradient of a
row-major dense layer, ``dW = X^T G``, does, and falls back to a float32 Eigen matmul several times
slower than the bf16 kernel. Keeping the hidden activations as ``[features, rows]`` makes every matmul
of the forward and backward pass one of the fast layouts, with transposes only of the (small) weight
matrices, materialised by :func:`_materialised_transpose` so that XLA cannot fold them back into the
matmul. The parameters, their names and initial values are exactly those of the plain
``Dense``-per-layer MLP; the outputs and gradients equal the plain formula up to float rounding
(``tests/test_speed_paths.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import flax.linen as nn
import jax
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


class _DenseParams(nn.Module):
    """The parameters of a :class:`Dense` layer (same names, shapes and initialisers), returned unused."""

    features: int
    kernel_init: nn.initializers.Initializer = torch_default_kernel

    @nn.compact
    def __call__(self, in_features: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        kernel = self.param("kernel", self.kernel_init, (in_features, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return kernel, bias


# ------------------------------------------------------------------------------ feature-major MLP
_F32 = jnp.float32
_NN = (((1,), (0,)), ((), ()))  # a [m, k] . b [k, n]
_NT = (((1,), (1,)), ((), ()))  # a [m, k] . b [n, k]


def _dot(a: jnp.ndarray, b: jnp.ndarray, dims) -> jnp.ndarray:
    return jax.lax.dot_general(a, b, dims, preferred_element_type=_F32)


def _materialised_transpose(a: jnp.ndarray) -> jnp.ndarray:
    """``a.T`` as a real row-major array.

    XLA folds a plain transpose into the consuming matmul's dimension numbers (turning a fast layout
    into the slow one), and a transposed array keeps a column-major layout through elementwise ops;
    going through a flat vector behind an optimisation barrier prevents both.
    """
    rows, cols = a.shape
    return jax.lax.optimization_barrier(a.T.reshape(rows * cols)).reshape(cols, rows)


def _mlp_fm_forward(x, kernels, biases, dtype):
    """Forward pass; returns the output [R, out] and the residuals of the backward pass."""
    cast = [k.astype(dtype) for k in kernels]
    x_fm = _materialised_transpose(x.astype(dtype))            # [in, R]
    h, hidden = x_fm, [x_fm]
    for i, (k, b) in enumerate(zip(cast, biases)):
        kt = _materialised_transpose(k)                        # [out, in]
        if kt.shape[0] == 1:
            # A one-row lhs would be folded into a slow matrix-vector product: pad it to two rows.
            y = _dot(jnp.concatenate([kt, jnp.zeros_like(kt)]), h, _NN)[:1]
        else:
            y = _dot(kt, h, _NN)                               # [out, R]
        y = y + b[:, None]
        if i < len(cast) - 1:
            h = jnp.maximum(y, 0.0).astype(dtype)
            hidden.append(h)
    out = y.reshape(y.shape[1], 1) if y.shape[0] == 1 else _materialised_transpose(y)  # [R, out]
    return out, (cast, hidden, kernels[0])


def _mlp_fm_backward(dtype, res, g):
    cast, hidden, first_kernel = res
    g = g.astype(_F32)
    g = g.reshape(1, g.shape[0]) if g.shape[1] == 1 else g.T     # [out, R]
    dks, dbs = [], []
    ones = jnp.ones((g.shape[1], 2), dtype)
    for i in range(len(cast) - 1, -1, -1):
        gc = g.astype(dtype)
        if i == len(cast) - 1 or gc.dtype == g.dtype:
            dbs.append(jnp.sum(g, axis=1))
        else:  # bias gradient as a matmul with ones: the masked gradient is then written once, in dtype
            dbs.append(_dot(gc, ones, _NN)[:, 0])
        if gc.shape[0] == 1:
            dks.append(_dot(hidden[i], jnp.concatenate([gc, jnp.zeros_like(gc)]), _NT)[:, :1])
        else:
            dks.append(_dot(hidden[i], gc, _NT))                      # [in, out]
        if i > 0:
            g = jnp.where(hidden[i] > 0, _dot(cast[i], gc, _NN), 0.0)  # [in, R]
    # Input gradient (rarely needed, dropped by XLA when unused): float32, any layout is supported.
    dx = jax.lax.dot_general(g, first_kernel.astype(_F32), (((0,), (1,)), ((), ())))  # [R, in]
    return dx, dks[::-1], dbs[::-1]


def _mlp_row_major(x, kernels, biases, dtype):
    """The plain forward pass (no transposes at all): used when nothing is differentiated."""
    h = x
    for i, (k, b) in enumerate(zip(kernels, biases)):
        k = k.astype(dtype)
        if k.shape[1] == 1:  # a matrix-vector product would leave the fast kernels: pad to two columns
            y = _dot(h.astype(dtype), jnp.concatenate([k, jnp.zeros_like(k)], axis=1), _NN)[:, :1]
        else:
            y = _dot(h.astype(dtype), k, _NN)
        y = y + b
        h = jnp.maximum(y, 0.0) if i < len(kernels) - 1 else y
    return h


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def _mlp_fm(x, kernels, biases, dtype):
    return _mlp_row_major(x, kernels, biases, dtype)


def _mlp_fm_fwd(x, kernels, biases, dtype):
    out, res = _mlp_fm_forward(x, kernels, biases, dtype)
    return out, (res, jnp.zeros((0,), x.dtype))


def _mlp_fm_bwd(dtype, saved, g):
    res, x_like = saved
    dx, dks, dbs = _mlp_fm_backward(dtype, res, g)
    return dx.astype(x_like.dtype), dks, dbs


_mlp_fm.defvjp(_mlp_fm_fwd, _mlp_fm_bwd)


def mlp_forward(x: jnp.ndarray, kernels: Sequence[jnp.ndarray], biases: Sequence[jnp.ndarray],
                compute_dtype: str = "float32") -> jnp.ndarray:
    """ReLU MLP ``x [..., D] -> [..., out]``: the feature-major fast path of :class:`MLP`.

    Same result as :func:`mlp_reference` (up to float rounding), for any number of layers; every matmul
    takes ``compute_dtype`` inputs and accumulates in float32; biases, ReLU and outputs are float32.
    """
    kernels, biases = list(kernels), list(biases)
    lead = x.shape[:-1]
    rows = 1
    for n in lead:
        rows *= n
    x2 = x.reshape(rows, x.shape[-1])
    out = _mlp_fm(x2, kernels, biases, str(jnp.dtype(compute_dtype)))
    return out.reshape(*lead, kernels[-1].shape[1])


def mlp_reference(x: jnp.ndarray, kernels: Sequence[jnp.ndarray], biases: Sequence[jnp.ndarray],
                  compute_dtype: str = "float32") -> jnp.ndarray:
    """The plain formula (a :class:`Dense` per layer, ReLU between), for tests and comparison."""
    dtype = jnp.dtype(compute_dtype)
    for i, (k, b) in enumerate(zip(kernels, biases)):
        x = jnp.dot(x.astype(dtype), k.astype(dtype), preferred_element_type=_F32) + b
        if i < len(kernels) - 1:
            x = nn.relu(x)
    return x


class MLP(nn.Module):
    """ReLU MLP: ``hidden`` layers, then a linear output of size ``out``.

    Parameters are ``Dense_0 .. Dense_L`` (``kernel [in, out]``, ``bias [out]``), as a stack of
    :class:`Dense` layers would have; evaluated by :func:`mlp_forward`.
    """

    hidden: Sequence[int]
    out: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        widths = [*self.hidden, self.out]
        kernels, biases = [], []
        in_features = x.shape[-1]
        for i, width in enumerate(widths):
            kernel, bias = _DenseParams(width, name=f"Dense_{i}")(in_features)
            kernels.append(kernel)
            biases.append(bias)
            in_features = width
        return mlp_forward(x, kernels, biases, self.compute_dtype)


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
