"""The compiled core of training: many updates per dispatch (lax.scan) for many seeds at once (vmap).

Every learner state and RNG key carries a leading seed axis [S, ...]. One call of the function made by
:func:`make_train_chunk` runs ``num_updates`` gradient steps for every seed, sampling its minibatches
on the device, and returns the per-seed mean of each metric over the chunk.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from omiga.algos.base import Learner, Metrics
from omiga.train.sampler import DeviceData, sample_batch

TrainChunk = Callable[[Any, jax.Array, DeviceData], tuple[Any, jax.Array, Metrics]]


def seed_keys(seeds: list[int] | tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """Per-seed (init_keys, train_keys), each [S, 2]: seed s always gives the same run."""
    keys = jnp.stack([jax.random.split(jax.random.PRNGKey(seed)) for seed in seeds])
    return keys[:, 0], keys[:, 1]


@functools.lru_cache(maxsize=16)
def _batched_init(learner: Learner) -> Callable[[jax.Array], Any]:
    return jax.jit(jax.vmap(learner.init))


def init_states(learner: Learner, init_keys: jax.Array) -> Any:
    """Initial learner states for every seed, stacked on a leading axis."""
    return _batched_init(learner)(init_keys)


def state_template(learner: Learner, init_keys: jax.Array) -> Any:
    """The shapes and dtypes of :func:`init_states`' result, traced but neither compiled nor run: what a
    checkpoint is restored into (compiling a learner's init costs seconds, more than reading the checkpoint)."""
    return jax.eval_shape(_batched_init(learner), init_keys)


@functools.lru_cache(maxsize=16)
def make_train_chunk(learner: Learner, batch_size: int, num_updates: int) -> TrainChunk:
    """A jitted ``(states, keys, data) -> (states, keys, mean_metrics)`` running ``num_updates`` steps per seed.

    Cached per learner object, so fitting the same learner again (or resuming) reuses the compiled code.
    """

    def one_seed(state: Any, key: jax.Array, data: DeviceData) -> tuple[Any, jax.Array, Metrics]:
        def step(carry: tuple[Any, jax.Array], _: None) -> tuple[tuple[Any, jax.Array], Metrics]:
            state, key = carry
            key, batch_key, update_key = jax.random.split(key, 3)
            state, metrics = learner.update(state, sample_batch(data, batch_key, batch_size), update_key)
            return (state, key), metrics

        (state, key), metrics = jax.lax.scan(step, (state, key), None, length=num_updates)
        return state, key, jax.tree_util.tree_map(jnp.mean, metrics)

    return jax.jit(jax.vmap(one_seed, in_axes=(0, 0, None)), donate_argnums=(0, 1))
