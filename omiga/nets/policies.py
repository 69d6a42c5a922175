"""Policy distributions over per-agent actions: three continuous ones and the masked categorical (discrete).

Continuous policies (:data:`omiga.config.PolicyDistribution`), all read from one network head (mean, log_std) and all
acting with tanh(mean) when deterministic:

* ``tanh-gaussian``: a = tanh(u), u ~ N(mean, std) (SAC's squashed Gaussian; the OMIGA authors' code).
* ``gaussian``: a ~ N(tanh(mean), std), samples clipped to [-1, 1] (IQL's policy class: the mean is squashed,
  the distribution is not). Its likelihood of a data action at exactly +-1 is finite and smooth in the mean;
  the tanh-Gaussian's needs atanh(+-(1 - 1e-7)) = +-8.3 in float32, which pulls the mean far out (docs/algorithms/policy.md).
* ``laplace``: a ~ Laplace(tanh(mean), b), b = exp(log_std), samples clipped to [-1, 1]. Its likelihood is an absolute
  error, so the (weighted) fit puts tanh(mean) at the data's (weighted) median action rather than its mean: a share
  of outlying actions (uniform random ones) does not move it, nor does clipping at +-1 (docs/algorithms/policy.md).

All work on ``[..., N, *]`` arrays; padded action dimensions (agents with fewer actions than the
widest) are excluded through ``action_mask [N, A]``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
MEAN_LIMIT = 9.0
ACTION_EPS = 1e-7  # data actions are clamped to +-(1 - eps) before atanh, as in the paper's code
_LOG_2PI = math.log(2.0 * math.pi)  # a Python float: computing it with jnp would start JAX's backend at import
_LOG_2 = math.log(2.0)
UNAVAILABLE_LOGIT = -1e9


def split_gaussian_head(raw: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Network output [..., 2A] -> clamped (mean, log_std), each [..., A]."""
    mean, log_std = jnp.split(raw, 2, axis=-1)
    return jnp.clip(mean, -MEAN_LIMIT, MEAN_LIMIT), jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def tanh_gaussian_log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, action: jnp.ndarray,
                           action_mask: jnp.ndarray) -> jnp.ndarray:
    """log pi(a | o) of a = tanh(u), u ~ N(mean, std), summed over valid action dims -> [..., N].

    log pi(a) = log N(atanh(a); mean, std) - log(1 - a^2)   (change of variables through tanh).
    """
    a = jnp.clip(action, -1.0 + ACTION_EPS, 1.0 - ACTION_EPS)
    u = jnp.arctanh(a)
    gaussian = -0.5 * (((u - mean) / jnp.exp(log_std)) ** 2 + 2.0 * log_std + _LOG_2PI)
    jacobian = jnp.log(1.0 - a**2 + 1e-6)
    return jnp.sum((gaussian - jacobian) * action_mask, axis=-1)


def gaussian_log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, action: jnp.ndarray,
                      action_mask: jnp.ndarray) -> jnp.ndarray:
    """log pi(a | o) of a ~ N(tanh(mean), std), summed over valid action dims -> [..., N].

    log pi(a) = log N(a; tanh(mean), std): no atanh, so saturated data actions (a = +-1) cost a finite,
    smooth squared error. Clipping samples to [-1, 1] puts mass on the bounds that this density leaves out,
    as IQL's policy does; only data actions are ever scored.
    """
    gaussian = -0.5 * (((action - jnp.tanh(mean)) / jnp.exp(log_std)) ** 2 + 2.0 * log_std + _LOG_2PI)
    return jnp.sum(gaussian * action_mask, axis=-1)


def laplace_log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, action: jnp.ndarray,
                     action_mask: jnp.ndarray) -> jnp.ndarray:
    """log pi(a | o) of a ~ Laplace(tanh(mean), b), b = exp(log_std), summed over valid action dims -> [..., N].

    log pi(a) = -|a - tanh(mean)| / b - log(2 b): the absolute error is minimised, in tanh(mean), at the median
    of the actions it is fitted to (their weighted median under weights), as in quantile regression.
    """
    laplace = -jnp.abs(action - jnp.tanh(mean)) * jnp.exp(-log_std) - log_std - _LOG_2
    return jnp.sum(laplace * action_mask, axis=-1)


def _clipped_sample(noise: jnp.ndarray, mean: jnp.ndarray, log_std: jnp.ndarray, action_mask: jnp.ndarray) -> jnp.ndarray:
    """a = clip(tanh(mean) + exp(log_std) * noise, -1, 1); padded dims are zero."""
    return jnp.clip(jnp.tanh(mean) + jnp.exp(log_std) * noise, -1.0, 1.0) * action_mask


def laplace_sample(key: jax.Array, mean: jnp.ndarray, log_std: jnp.ndarray, action_mask: jnp.ndarray) -> jnp.ndarray:
    """a = clip(tanh(mean) + b * Laplace(0, 1), -1, 1); padded dims are zero."""
    return _clipped_sample(jax.random.laplace(key, mean.shape), mean, log_std, action_mask)


def gaussian_sample(key: jax.Array, mean: jnp.ndarray, log_std: jnp.ndarray, action_mask: jnp.ndarray) -> jnp.ndarray:
    """a = clip(tanh(mean) + std * eps, -1, 1); padded dims are zero."""
    return _clipped_sample(jax.random.normal(key, mean.shape), mean, log_std, action_mask)


def tanh_gaussian_sample(key: jax.Array, mean: jnp.ndarray, log_std: jnp.ndarray, action_mask: jnp.ndarray) -> jnp.ndarray:
    """a = tanh(mean + std * eps); padded dims are zero."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return jnp.tanh(u) * action_mask


def tanh_gaussian_sample_with_log_prob(key: jax.Array, mean: jnp.ndarray, log_std: jnp.ndarray,
                                       action_mask: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """A reparameterised sample a = tanh(u) and its log pi(a | o) [..., N], computed from u.

    Same density as :func:`tanh_gaussian_log_prob` (Jacobian term log(1 - a^2 + 1e-6)), but without the
    atanh round trip, so saturated samples keep exact Gaussian terms and gradients (SAC-style updates).
    """
    std = jnp.exp(log_std)
    noise = jax.random.normal(key, mean.shape)
    u = mean + std * noise
    a = jnp.tanh(u)
    gaussian = -0.5 * (noise**2 + 2.0 * log_std + _LOG_2PI)
    jacobian = jnp.log(1.0 - a**2 + 1e-6)
    return a * action_mask, jnp.sum((gaussian - jacobian) * action_mask, axis=-1)


def tanh_gaussian_mode(mean: jnp.ndarray, action_mask: jnp.ndarray) -> jnp.ndarray:
    """The deterministic evaluation action tanh(mean)."""
    return jnp.tanh(mean) * action_mask


def masked_logits(logits: jnp.ndarray, avail: jnp.ndarray | None) -> jnp.ndarray:
    """Unavailable actions get a logit of -1e9 so they are never chosen and carry no probability."""
    return logits if avail is None else jnp.where(avail, logits, UNAVAILABLE_LOGIT)


def categorical_log_prob(logits: jnp.ndarray, avail: jnp.ndarray | None, action: jnp.ndarray) -> jnp.ndarray:
    """log pi(a | o) over available actions only -> [..., N]."""
    log_probs = jax.nn.log_softmax(masked_logits(logits, avail), axis=-1)
    return jnp.take_along_axis(log_probs, action[..., None].astype(jnp.int32), axis=-1)[..., 0]


def categorical_sample(key: jax.Array, logits: jnp.ndarray, avail: jnp.ndarray | None) -> jnp.ndarray:
    return jax.random.categorical(key, masked_logits(logits, avail), axis=-1)


def categorical_mode(logits: jnp.ndarray, avail: jnp.ndarray | None) -> jnp.ndarray:
    """Greedy action among the available ones."""
    return jnp.argmax(masked_logits(logits, avail), axis=-1)
