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
import math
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


def _fm_dot(kernel: jnp.ndarray, h: jnp.ndarray) -> jnp.ndarray:
    """A layer's ``W^T H`` for feature-major ``h [in, R]`` -> ``[out, R]``."""
    kt = _materialised_transpose(kernel)                       # [out, in]
    if kt.shape[0] == 1:
        # A one-row lhs would be folded into a slow matrix-vector product: pad it to two rows.
        return _dot(jnp.concatenate([kt, jnp.zeros_like(kt)]), h, _NN)[:1]
    return _dot(kt, h, _NN)


def _fm_layers_forward(y, cast, biases, dtype, hidden):
    """Layers 1.. of the forward pass from layer 0's pre-activation ``y [out_0, R]``; appends each layer's input
    to ``hidden`` and returns the output [R, out]."""
    for k, b in zip(cast[1:], biases[1:]):
        h = jnp.maximum(y, 0.0).astype(dtype)
        hidden.append(h)
        y = _fm_dot(k, h) + b[:, None]
    return y.reshape(y.shape[1], 1) if y.shape[0] == 1 else _materialised_transpose(y)  # [R, out]


def _fm_weight_grads(h, g, dtype, last: bool):
    """(dW [in, out], db [out]) of a layer from its input ``h [in, R]`` and pre-activation cotangent ``g [out, R]``."""
    gc = g.astype(dtype)
    if last or gc.dtype == g.dtype:
        db = jnp.sum(g, axis=1)
    else:  # bias gradient as a matmul with ones: the masked gradient is then written once, in dtype
        db = _dot(gc, jnp.ones((g.shape[1], 2), dtype), _NN)[:, 0]
    if gc.shape[0] == 1:
        return _dot(h, jnp.concatenate([gc, jnp.zeros_like(gc)]), _NT)[:, :1], db
    return _dot(h, gc, _NT), db


def _fm_layers_backward(cast, hidden, g, dtype):
    """The backward pass through layers L..1: (layer 0's pre-activation cotangent [out_0, R] in float32, the
    kernel and bias gradients of layers 1..L)."""
    g = g.astype(_F32)
    g = g.reshape(1, g.shape[0]) if g.shape[1] == 1 else g.T     # [out, R]
    dks, dbs = [], []
    for i in range(len(cast) - 1, 0, -1):
        dk, db = _fm_weight_grads(hidden[i], g, dtype, i == len(cast) - 1)
        dks.append(dk)
        dbs.append(db)
        g = jnp.where(hidden[i] > 0, _dot(cast[i], g.astype(dtype), _NN), 0.0)  # [in, R]
    return g, dks[::-1], dbs[::-1]


def _mlp_fm_forward(x, kernels, biases, dtype):
    """Forward pass; returns the output [R, out] and the residuals of the backward pass."""
    cast = [k.astype(dtype) for k in kernels]
    x_fm = _materialised_transpose(x.astype(dtype))            # [in, R]
    hidden = [x_fm]
    out = _fm_layers_forward(_fm_dot(cast[0], x_fm) + biases[0][:, None], cast, biases, dtype, hidden)
    return out, (cast, hidden, kernels[0])


def _mlp_fm_backward(dtype, res, g):
    cast, hidden, first_kernel = res
    g, dks, dbs = _fm_layers_backward(cast, hidden, g, dtype)
    dk, db = _fm_weight_grads(hidden[0], g, dtype, len(cast) == 1)
    # Input gradient (rarely needed, dropped by XLA when unused): float32, any layout is supported.
    dx = jax.lax.dot_general(g, first_kernel.astype(_F32), (((0,), (1,)), ((), ())))  # [R, in]
    return dx, [dk, *dks], [db, *dbs]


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


# ------------------------------------------- the same MLP at many sampled inputs (e.g. actions) per row
# A critic evaluated at S sampled actions per observation (CQL's proposals, OMAR's search) would otherwise
# multiply the observation's part of its first layer S times. Here it is computed once per row and added to
# the sampled part, in the forward and the backward pass alike. The sampled part has few features (action
# dimensions): as multiply-adds fused with that broadcast, since a matmul with so short a contraction writes
# and re-reads its whole output.
def _split_first_kernel(kernel, at, width):
    """The rows of the first kernel that multiply the shared input (without ``[at, at + width)``) and those that
    multiply the sampled one."""
    return jnp.concatenate([kernel[:at], kernel[at + width:]]), kernel[at:at + width]


def _sampled_first_layer(shared, sampled, kernel):
    """``shared [..., H] + sum_a sampled[a] kernel[a]`` for the few rows ``a`` of ``kernel [A, H]``, where
    ``sampled [A, ...]`` carries the sampled input's features on its leading axis and broadcasts with ``shared``."""
    for a in range(kernel.shape[0]):
        shared = shared + sampled[a].astype(_F32) * kernel[a].astype(_F32)
    return shared


def _mlp_sampled_row_major(x, s, kernels, biases, at, dtype):
    """Plain forward of the MLP at ``x [R, Dx]`` with ``s [S, R, Ds]`` inserted at column ``at`` -> [S * R, out]."""
    kx, ks = _split_first_kernel(kernels[0].astype(dtype), at, s.shape[-1])
    shared = _mlp_row_major(x, [kx], biases[:1], dtype)                             # [R, H]
    y = _sampled_first_layer(shared, jnp.moveaxis(s.astype(dtype), -1, 0)[..., None], ks).reshape(-1, shared.shape[-1])
    return _mlp_row_major(jnp.maximum(y, 0.0), kernels[1:], biases[1:], dtype) if len(kernels) > 1 else y


def _mlp_sampled_fm_forward(x, s, kernels, biases, at, dtype):
    """Feature-major forward of :func:`_mlp_sampled_row_major`, with the residuals of its backward pass."""
    cast = [k.astype(dtype) for k in kernels]
    rows, samples, width = x.shape[0], s.shape[0], s.shape[-1]
    kx, ks = _split_first_kernel(cast[0], at, width)
    x_fm = _materialised_transpose(x.astype(dtype))                                 # [Dx, R]
    s_fm = _materialised_transpose(s.reshape(samples * rows, width).astype(dtype))  # [Ds, S * R], samples major
    shared = (_fm_dot(kx, x_fm) + biases[0][:, None])[:, None, :]                   # [H, 1, R]
    y = _sampled_first_layer(shared, s_fm.reshape(width, 1, samples, rows), ks[..., None, None])
    hidden = [None]   # layer 0's inputs, x_fm and s_fm, are kept apart
    out = _fm_layers_forward(y.reshape(y.shape[0], samples * rows), cast, biases, dtype, hidden)
    return out, (cast, hidden, x_fm, s_fm, kernels[0])


def _mlp_sampled_fm_backward(at, dtype, res, g):
    cast, hidden, x_fm, s_fm, first_kernel = res
    g, dks, dbs = _fm_layers_backward(cast, hidden, g, dtype)                      # [H, S * R]
    width, rows = s_fm.shape[0], x_fm.shape[1]
    g_shared = jnp.sum(g.reshape(g.shape[0], -1, rows), axis=1)                    # [H, R]: summed over the samples
    dkx, db = _fm_weight_grads(x_fm, g_shared, dtype, len(cast) == 1)
    dks_sampled, _ = _fm_weight_grads(s_fm, g, dtype, True)
    kx, ks = _split_first_kernel(first_kernel.astype(_F32), at, width)
    # Input gradients (dropped by XLA when unused), float32 as in the plain path.
    dx = jax.lax.dot_general(g_shared, kx, (((0,), (1,)), ((), ())))               # [R, Dx]
    ds = jax.lax.dot_general(g, ks, (((0,), (1,)), ((), ())))                      # [S * R, Ds]
    dk = jnp.concatenate([dkx[:at], dks_sampled, dkx[at:]])
    return dx, ds, [dk, *dks], [db, *dbs]


@partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _mlp_sampled(x, s, kernels, biases, at, dtype):
    return _mlp_sampled_row_major(x, s, kernels, biases, at, dtype)


def _mlp_sampled_fwd(x, s, kernels, biases, at, dtype):
    out, res = _mlp_sampled_fm_forward(x, s, kernels, biases, at, dtype)
    return out, (res, jnp.zeros((0,), x.dtype), jnp.zeros((*s.shape[:2], 0), s.dtype))


def _mlp_sampled_bwd(at, dtype, saved, g):
    res, x_like, s_like = saved
    dx, ds, dks, dbs = _mlp_sampled_fm_backward(at, dtype, res, g)
    return dx.astype(x_like.dtype), ds.reshape(*s_like.shape[:2], -1).astype(s_like.dtype), dks, dbs


_mlp_sampled.defvjp(_mlp_sampled_fwd, _mlp_sampled_bwd)


def mlp_forward_sampled(x: jnp.ndarray, sampled: jnp.ndarray, kernels: Sequence[jnp.ndarray],
                        biases: Sequence[jnp.ndarray], at: int, compute_dtype: str = "float32") -> jnp.ndarray:
    """The MLP of :func:`mlp_forward` at ``concat([x[..., :at], sampled[j], x[..., at:]])`` for every sample j:
    ``x [..., Dx]``, ``sampled [S, ..., Ds]`` -> ``[S, ..., out]``, with ``x``'s part of the first layer computed
    once for all S samples. Equals :func:`mlp_sampled_reference` up to float rounding."""
    kernels, biases = list(kernels), list(biases)
    lead, samples = x.shape[:-1], sampled.shape[0]
    rows = math.prod(lead)
    out = _mlp_sampled(x.reshape(rows, x.shape[-1]), sampled.reshape(samples, rows, sampled.shape[-1]), kernels, biases,
                       at, str(jnp.dtype(compute_dtype)))
    return out.reshape(samples, *lead, kernels[-1].shape[1])


def mlp_sampled_reference(x: jnp.ndarray, sampled: jnp.ndarray, kernels: Sequence[jnp.ndarray],
                          biases: Sequence[jnp.ndarray], at: int, compute_dtype: str = "float32") -> jnp.ndarray:
    """:func:`mlp_forward_sampled` by its definition: ``x`` repeated for every sample, the inputs concatenated."""
    repeated = jnp.broadcast_to(x, (sampled.shape[0], *x.shape))
    inputs = jnp.concatenate([repeated[..., :at], sampled, repeated[..., at:]], axis=-1)
    return mlp_reference(inputs, kernels, biases, compute_dtype)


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
    :class:`Dense` layers would have; evaluated by :func:`mlp_forward`. With ``sampled [S, ..., Ds]`` the input
    is ``x`` with each sample inserted at column ``sampled_at`` (default: appended), evaluated by
    :func:`mlp_forward_sampled` -> ``[S, ..., out]``.
    """

    hidden: Sequence[int]
    out: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jnp.ndarray, sampled: jnp.ndarray | None = None, sampled_at: int | None = None) -> jnp.ndarray:
        widths = [*self.hidden, self.out]
        kernels, biases = [], []
        in_features = x.shape[-1] + (0 if sampled is None else sampled.shape[-1])
        for i, width in enumerate(widths):
            kernel, bias = _DenseParams(width, name=f"Dense_{i}")(in_features)
            kernels.append(kernel)
            biases.append(bias)
            in_features = width
        if sampled is None:
            return mlp_forward(x, kernels, biases, self.compute_dtype)
        at = x.shape[-1] if sampled_at is None else sampled_at
        return mlp_forward_sampled(x, sampled, kernels, biases, at, self.compute_dtype)


class AgentMLP(nn.Module):
    """An MLP applied to every agent of ``x [..., N, D]`` -> ``[..., N, out]``; with ``sampled [S, ..., N, Ds]``, at
    ``x`` with each sample appended (as :class:`MLP`) -> ``[S, ..., N, out]``.

    ``shared=True``: one set of parameters, with a one-hot agent id appended to each input (the paper's
    choice). ``shared=False``: separate parameters per agent, evaluated as one batched matmul.
    """

    hidden: Sequence[int]
    out: int
    num_agents: int
    shared: bool = True
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jnp.ndarray, sampled: jnp.ndarray | None = None) -> jnp.ndarray:
        if self.shared:
            ids = jnp.broadcast_to(jnp.eye(self.num_agents, dtype=x.dtype), (*x.shape[:-2], self.num_agents, self.num_agents))
            # the id comes after the sample, as in concat([x, sample, id])
            return MLP(self.hidden, self.out, self.compute_dtype)(jnp.concatenate([x, ids], axis=-1), sampled,
                                                                   sampled_at=x.shape[-1])
        per_agent = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                            in_axes=-2, out_axes=-2, axis_size=self.num_agents)
        return per_agent(self.hidden, self.out, self.compute_dtype)(x, sampled)
