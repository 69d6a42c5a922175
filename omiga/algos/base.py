"""The learner interface every algorithm implements, and the pieces they share.

A learner is a small object holding its (frozen, hashable) config and the task's :class:`LearnerSpec`,
with pure functions over a pytree state:

* ``init(key) -> state``
* ``update(state, batch, key) -> (state, metrics)``  (one gradient step on one minibatch)
* ``act(policy_params, obs, avail, key, deterministic) -> actions``
* ``policy_params(state) -> params`` (what evaluation and ``act`` need)

Because the state is a pytree, :mod:`omiga.train` jits, scans (many updates per dispatch), vmaps
(seeds as a batch dimension) and checkpoints every algorithm the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from omiga.config import ComputeDtype, Discount, PositiveFloat, PositiveInt, UnitInterval, Widths, config_class
from omiga.envs.base import action_mask
from omiga.nets.critics import actor_action
from omiga.nets.policies import PolicyDistribution

Params = Any
Metrics = dict[str, jnp.ndarray]


@dataclass(frozen=True)
class LearnerSpec:
    """The sizes a learner is built for.

    Attributes:
        num_agents: N.
        obs_dim: size of each agent's learner input (after the observation view, without the agent id).
        state_dim: size of the global state S (mixer input).
        action_sizes: per-agent action size (continuous) or number of actions (discrete).
        discrete: discrete actions (with available-action masks) or continuous in [-1, 1].
    """

    num_agents: int
    obs_dim: int
    state_dim: int
    action_sizes: tuple[int, ...]
    discrete: bool

    @property
    def action_dim(self) -> int:
        return max(self.action_sizes)

    def action_mask(self) -> np.ndarray:
        """[N, A] float mask of each agent's real action dimensions (continuous actions)."""
        return action_mask(self.action_sizes)


# ------------------------------------------------------------------------------- shared config fields
@config_class
class NetworkConfig:
    """The fields every learner's config starts with (the OMIGA paper's shared settings as defaults)."""

    hidden: Widths = (256, 256)
    """Hidden layer widths of every per-agent network: Q, V and policy (ReLU)."""
    grad_clip: PositiveFloat | None = 1.0
    """Global gradient-norm clip of every optimiser (none: no clip)."""
    shared_params: bool = True
    """One network for all agents with a one-hot id appended (paper), or separate per-agent parameters
    evaluated as a batched matmul."""
    compute_dtype: ComputeDtype = "float32"
    """'float32'; 'bfloat16' for bf16 matmul inputs with float32 accumulation (float32 weights, optimiser
    and losses); or 'auto': bfloat16 where the device has bf16 matrix units (AMX / AVX512-BF16 CPUs, NVIDIA
    compute capability 8.0+, TPUs), float32 elsewhere, resolved when the config is built."""


@config_class
class LikelihoodPolicyConfig(NetworkConfig):
    """:class:`NetworkConfig` plus the policy of every learner that fits pi_i to the data's actions by (weighted)
    likelihood: BC, ICQ and OMIGA."""

    BEHAVIOUR_BEFORE: ClassVar[dict[str, Any]] = {"policy_distribution": "tanh-gaussian"}
    """Fields added after records were made, each with the value that trains as before it existed: a record
    without ``policy_distribution`` fitted a tanh-Gaussian, so it is stale (omiga.bench.suites.Cell)."""
    CONTINUOUS_ONLY: ClassVar[frozenset[str]] = frozenset({"policy_distribution"})
    """Fields that do not change training on discrete actions: a record on SMAX made before them is not stale."""

    policy_lr: UnitInterval = 5e-4
    """Adam learning rate of pi_i."""
    policy_distribution: PolicyDistribution = "gaussian"
    """Continuous pi_i: 'gaussian' (a ~ N(tanh(mean), std), IQL's policy class) or 'tanh-gaussian' (a = tanh(u),
    u ~ N(mean, std), the OMIGA authors' code). Both act with tanh(mean). MaMuJoCo behaviour data holds many actions
    at exactly +-1 (about half on HalfCheetah), where the tanh-Gaussian's likelihood needs atanh(+-(1 - 1e-7));
    BC fitted that way stayed far below its data there (docs/algorithms/policy.md)."""


class LikelihoodPolicyLearner:
    """What the learners on :class:`LikelihoodPolicyConfig` share: the actor pi_i (``self.actor``, an
    :class:`omiga.nets.critics.Actor`) kept in ``state.params["policy"]``, acting with tanh(mean) / the greedy
    action when deterministic and otherwise sampling its configured distribution."""

    actor: Any
    action_mask: jnp.ndarray
    spec: LearnerSpec
    config: LikelihoodPolicyConfig

    def policy_params(self, state: Any) -> Params:
        return state.params["policy"]

    def act(self, policy_params: Params, obs: jnp.ndarray, avail: jnp.ndarray | None, key: jax.Array,
            deterministic: bool) -> jnp.ndarray:
        out = self.actor.apply(policy_params, obs)
        return actor_action(self.spec.discrete, out, avail, self.action_mask, key, deterministic,
                            self.config.policy_distribution)


def recorded_config(config: type, recorded: dict[str, Any], discrete: bool) -> dict[str, Any]:
    """The config a run trained with, from its record's ``algo_config``: a field the record lacks takes the value
    its ``config`` class declares it trained with before the field existed (``BEHAVIOUR_BEFORE``); on ``discrete``
    actions the fields that only continuous policies use (``CONTINUOUS_ONLY``) are left out."""
    filled = {**getattr(config, "BEHAVIOUR_BEFORE", {}), **recorded}
    return {k: v for k, v in filled.items() if not (discrete and k in getattr(config, "CONTINUOUS_ONLY", ()))}


@config_class
class TDConfig(NetworkConfig):
    """:class:`NetworkConfig` plus what every learner with a TD-trained critic shares."""

    gamma: Discount = 0.99
    """Discount factor."""
    tau: UnitInterval = 0.005
    """Polyak rate of the target networks."""
    q_lr: UnitInterval = 5e-4
    """Adam learning rate of the local Q_i (and the mixer, where there is one)."""


@config_class
class MixedTDConfig(TDConfig):
    """:class:`TDConfig` plus the size of the value-decomposition mixer (w_i >= 0, b)."""

    mixer_hidden: PositiveInt = 64
    """Hidden width of the mixer's w and b heads."""


class Batch(struct.PyTreeNode):
    """A minibatch of transitions, B rows. ``obs`` are already the learner's inputs [B, N, D]."""

    obs: jnp.ndarray            # [B, N, D]
    state: jnp.ndarray          # [B, S]
    actions: jnp.ndarray        # [B, N, A] float or [B, N] int
    reward: jnp.ndarray         # [B]
    terminal: jnp.ndarray       # [B] float: 1 where the transition reached a true terminal state
    next_obs: jnp.ndarray       # [B, N, D]
    next_state: jnp.ndarray     # [B, S]
    avail: jnp.ndarray | None = None       # [B, N, K] bool
    next_avail: jnp.ndarray | None = None  # [B, N, K] bool
    # The data's action at the next row (in-sample methods bootstrap from it, e.g. ICQ). After an episode's
    # last transition there is no next action: next_actions_valid is 0 there and next_actions a placeholder.
    next_actions: jnp.ndarray | None = None        # like actions
    next_actions_valid: jnp.ndarray | None = None  # [B] float


class Learner(Protocol):
    """What :mod:`omiga.train` needs from an algorithm (see the module docstring)."""

    name: ClassVar[str]
    return_estimates: ClassVar[tuple[str, ...]]
    """Logged metrics that estimate the team's discounted return of the data's actions (a mean Q_tot over the
    batch), which the rewards bound (:mod:`omiga.train.health`); none for a learner without a critic."""
    spec: LearnerSpec
    config: Any

    def init(self, key: jax.Array) -> Any: ...

    def update(self, state: Any, batch: Batch, key: jax.Array) -> tuple[Any, Metrics]: ...

    def act(self, policy_params: Params, obs: jnp.ndarray, avail: jnp.ndarray | None, key: jax.Array,
            deterministic: bool) -> jnp.ndarray: ...

    def policy_params(self, state: Any) -> Params: ...


def adam(learning_rate: float, grad_clip: float | None) -> optax.GradientTransformation:
    """Adam with optional global gradient-norm clipping (the paper clips every optimiser at 1.0)."""
    steps = [optax.clip_by_global_norm(grad_clip)] if grad_clip else []
    return optax.chain(*steps, optax.adam(learning_rate))


def soft_update(target: Params, online: Params, tau: float) -> Params:
    """Polyak averaging: target <- tau * online + (1 - tau) * target."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def apply_gradients(optimiser: optax.GradientTransformation, params: Params, opt_state: Any,
                    grads: Params) -> tuple[Params, Any, jnp.ndarray]:
    """One optimiser step; also returns the (pre-clip) gradient norm for logging."""
    updates, opt_state = optimiser.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, optax.tree.norm(grads)
