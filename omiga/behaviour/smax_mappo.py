"""MAPPO for SMAX maps, fully jitted: every update (rollout of E copies x T steps, GAE, epochs x minibatches)
is one XLA program built on ``lax.scan`` over :class:`omiga.envs.smax.SmaxTask`'s pure step function.

The method is MAPPO as Yu et al. (2022, "The Surprising Effectiveness of PPO in Cooperative Multi-Agent
Games") run it on SMAC:

* one actor shared by all agents, on its local observation with a one-hot agent id, a categorical head
  masked to the available actions: ``pi(a_i | o_i, i)``;
* a centralised critic on the global state with the agent id, ``V(s, i)`` (the team reward is shared, so
  every agent's advantage is its own GAE of that reward);
* PPO's clipped surrogate ``E[min(r A, clip(r, 1 - eps, 1 + eps) A)]`` plus an entropy bonus, advantages
  normalised over the batch, Adam with a learning rate annealed linearly, global-norm gradient clipping.

SMAC-specific choices (all config fields, defaults set from the MAPPO paper's SMAC table and from the runs
recorded in ``docs/smax.md``): the reward is learnt on SMAX's own scale (``reward_scale`` 0.1 undoes the
adapter's x10), an episode cut by the time limit bootstraps ``gamma V(s_T)`` into its last reward rather than
treating the limit as a terminal, and dead agents (whose only available action is *stop*) contribute no
policy gradient because their masked policy is deterministic.

Two options of :class:`SmaxPPOConfig` follow the paper's SMAC recipe further (both off by default, which
keeps the feed-forward trainer, its checkpoints and its policy files exactly as they were):

* ``actor="gru"`` (with ``gru_hidden``): the recurrent actor of the paper's rMAPPO, which it uses on most
  SMAC maps, 5m_vs_6m among them (partially observed fights, where a unit's recent history says more than
  one frame): an MLP encoder (``actor_hidden``) -> a GRU cell (``flax.linen.GRUCell``, hidden state
  ``gru_hidden``, 64 in the paper) -> the masked categorical head. The hidden state is carried through the
  rollout's ``lax.scan`` per environment copy and agent, and reset to zeros at the first step of every
  episode (after a step that ended one). Training replays the rollout as sequences ("recurrent PPO": CleanRL's
  ppo_atari_lstm, JaxMARL's mappo_rnn): minibatches are split along environment copies, never along time,
  so each minibatch holds whole T-step rollouts of ``num_envs / minibatches`` copies and re-runs the GRU from
  the hidden state stored at the start of the rollout, with the same resets. (The paper's code cuts the
  rollout into chunks of 10 steps instead, each started from the hidden state stored during the rollout;
  whole rollouts re-run the GRU with the current parameters from the rollout's first step on.)
  ``minibatches`` must then divide ``num_envs``. The critic stays feed-forward. Policy files record the
  actor (header ``actor`` / ``gru_hidden``), and the ``smax-rollout`` recipe carries the hidden state.
* ``value_norm=True``: the critic learns normalised values. The running mean and variance of every value
  target seen (all agents' GAE returns of all updates, merged with Chan et al.'s parallel update) normalise
  the targets; the critic's outputs are denormalised for GAE and the time-limit bootstrap. The statistics
  are updated with each update's targets before its epochs, are part of the checkpoint, and the variance
  used is floored at 1e-2, as in MAPPO's ``ValueNorm`` (which the paper turns on for every SMAC map).

The paper's 5m_vs_6m settings are rMAPPO with 10 epochs, clip 0.05 and a single minibatch (of 8 x 400
steps), value normalisation on; ``docs/smax.md`` gives the matching command.

A run folder holds ``checkpoint.msgpack`` (networks, optimisers, environment states, RNG: a resumed run
continues bit for bit), ``policies/step_*.policy.msgpack`` (the actor and a JSON header, what the dataset
recipes roll out) and ``progress.csv`` / ``tb/`` with the return and win rate of the episodes finished in
each update.
"""

from __future__ import annotations

import dataclasses
import json
import time
from functools import cache, partial
from pathlib import Path
from typing import Any, Literal

import numpy as np

from omiga.behaviour.common import (PPOSchedule, RunLogger, SaveSchedule, clipped_surrogate, clipped_value_error, gae_advantages,
                                    load_msgpack, open_run, policy_path, save_msgpack)
from omiga.config import NonNegativeFloat, PositiveFloat, PositiveInt, UnitInterval, Widths, config_class
from omiga.errors import OmigaInputError

SMAX_TASK_PREFIX = "smax-"


@config_class
class SmaxPPOConfig(PPOSchedule):
    """Hyper-parameters of MAPPO on SMAX (defaults: the MAPPO paper's SMAC settings where they apply)."""

    num_envs: PositiveInt = 64
    """SMAX copies stepped together inside the jitted rollout (a batch is num_envs x rollout_len x agents rows)."""
    lr: UnitInterval = 5e-4
    """Adam learning rate of actor and critic (MAPPO's SMAC value), annealed linearly to lr_final_frac of it."""
    entropy_coef: NonNegativeFloat = 0.01
    """Entropy bonus of the actor (MAPPO's SMAC value; keeps the policy from collapsing early)."""
    max_grad_norm: PositiveFloat = 10.0
    """Global-norm gradient clip of each optimiser (MAPPO's SMAC value)."""
    actor_hidden: Widths = (128, 128)
    """Actor MLP widths (ReLU); with actor gru, the widths of the encoder before the GRU cell."""
    actor: Literal["mlp", "gru"] = "mlp"
    """Actor architecture: 'mlp' (feed-forward on the current observation) or 'gru' (MLP encoder -> GRU cell ->
    masked categorical head, the paper's recurrent rMAPPO: hidden state carried through each episode and
    trained on whole rollout sequences, minibatches split along environments)."""
    gru_hidden: PositiveInt = 64
    """Size of the GRU cell's hidden state with actor gru (the MAPPO paper's 64); unused by the MLP actor."""
    value_norm: bool = False
    """Normalise the critic's targets by the running mean / variance of all value targets seen (MAPPO's
    ValueNorm): the critic predicts normalised values, denormalised for GAE."""
    critic_hidden: Widths = (256, 256)
    """Critic MLP widths (ReLU)."""
    critic_input: Literal["state", "observation"] = "state"
    """What the critic sees, with the agent id: 'state' (the global state, V(s, i): MAPPO) or 'observation'
    (the agent's own view, V(o_i, i): IPPO's decentralised critic)."""
    orthogonal_init: bool = False
    """Initialise the MLP layers orthogonally with zero biases, as JaxMARL's PPO baselines do: gain sqrt(2) on
    hidden layers, 0.01 on the policy head (a near-uniform first policy), 1 on the value head. False keeps
    PyTorch's default initialisation (the MAPPO paper's code)."""
    value_clip: bool = False
    """Clip the critic's loss as PPO implementations do: the larger of the squared errors of the new value and
    of the old value moved by at most ``clip`` towards it (JaxMARL's baselines, MAPPO's use_clipped_value_loss)."""
    reward_scale: PositiveFloat = 0.1
    """Factor on the adapter's rewards for learning (0.1: a won episode's SMAC return of 20 becomes 2, the
    scale of SMAX's own reward that JaxMARL's baselines learn on)."""
    checkpoint_every: PositiveInt = 500_000
    """Environment steps between full checkpoints."""
    policy_every: PositiveInt = 250_000
    """Environment steps between saved policy files."""

    def __post_init__(self) -> None:
        if (self.num_envs * self.rollout_len) % self.minibatches:
            raise OmigaInputError("--minibatches", f"must divide num_envs x rollout_len = "
                                                   f"{self.num_envs * self.rollout_len}, got {self.minibatches}")
        if self.actor == "gru" and self.num_envs % self.minibatches:
            raise OmigaInputError("--minibatches", f"must divide num_envs = {self.num_envs} with actor gru (a minibatch "
                                                   f"is whole rollouts of some environments), got {self.minibatches}")


# JaxMARL's SMAX baselines (baselines/IPPO/config/ippo_rnn_smax.yaml, baselines/MAPPO/config/
# mappo_homogenous_rnn_smax.yaml): GRU actors of 128 after a 128-wide layer, 128 copies x 128 steps, 4 epochs
# of 4 minibatches, the learning rate annealed to 0, gradient-norm clip 0.25, orthogonal init, clipped value
# loss. Two differences remain (docs/smax.md): their actor has a 128-wide layer after the GRU, and their
# critic is recurrent too (IPPO's shares the actor's trunk); omiga's critic is a feed-forward MLP of two
# 128-wide layers. The entropy coefficients are the configs' own: 0.01 for IPPO, 0 for MAPPO.
_JAXMARL_COMMON: dict[str, Any] = dict(num_envs=128, rollout_len=128, epochs=4, minibatches=4, lr_final_frac=0.0,
                                       gamma=0.99, gae_lambda=0.95, max_grad_norm=0.25, actor="gru", gru_hidden=128,
                                       actor_hidden=(128,), critic_hidden=(128, 128), orthogonal_init=True,
                                       value_clip=True, value_norm=False)
PRESETS: dict[str, dict[str, Any]] = {
    "jaxmarl-ippo": {**_JAXMARL_COMMON, "lr": 4e-3, "clip": 0.05, "entropy_coef": 0.01, "critic_input": "observation"},
    "jaxmarl-mappo": {**_JAXMARL_COMMON, "lr": 2e-3, "clip": 0.2, "entropy_coef": 0.0, "critic_input": "state"},
}
"""Named settings of :class:`SmaxPPOConfig` (``omiga behaviour train --preset NAME``; flags override them)."""


def preset_config(name: str | None) -> SmaxPPOConfig:
    """The config of a preset (None: the defaults, the MAPPO paper's SMAC settings)."""
    if name is None:
        return SmaxPPOConfig()
    if name not in PRESETS:
        raise OmigaInputError("--preset", f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    return SmaxPPOConfig(**PRESETS[name])


def smax_map_of(task: str) -> str:
    """``"smax-5m_vs_6m"`` -> ``"5m_vs_6m"`` (one of :data:`omiga.envs.smax.MAPS`)."""
    from omiga.envs.smax import MAPS

    name = task[len(SMAX_TASK_PREFIX):] if task.startswith(SMAX_TASK_PREFIX) else None
    if name not in MAPS:
        raise OmigaInputError("--task", f"unknown SMAX task '{task}' (known: {', '.join(SMAX_TASK_PREFIX + m for m in MAPS)})")
    return name


# ------------------------------------------------------------------------------------ networks
@cache
def _gru_actor_class():
    """The recurrent actor module (defined on first use, so importing this module needs no flax)."""
    import flax.linen as nn

    from omiga.nets.layers import MLP, Dense

    class GRUActor(nn.Module):
        """``(hidden [..., H], x [..., D]) -> (hidden', logits [..., K])``: ReLU MLP encoder, GRU cell, linear head."""

        encoder: tuple[int, ...]
        hidden_size: int
        num_actions: int

        @nn.compact
        def __call__(self, hidden, x):
            z = nn.relu(MLP(self.encoder[:-1], self.encoder[-1], name="encoder")(x))
            hidden, y = nn.GRUCell(self.hidden_size, name="gru")(hidden, z)
            return hidden, Dense(self.num_actions, name="head")(y)

    return GRUActor


class SmaxActorCritic:
    """The shared actor pi(a | o_i, i) (feed-forward, or recurrent with ``gru_hidden``) and critic V(s, i),
    with their jitted helpers."""

    def __init__(self, num_agents: int, num_actions: int, actor_hidden: tuple[int, ...], critic_hidden: tuple[int, ...],
                 gru_hidden: int | None = None, critic_input: str = "state", orthogonal_init: bool = False):
        from omiga.nets.layers import MLP

        self.num_agents, self.num_actions = num_agents, num_actions
        self.gru_hidden = gru_hidden
        self.critic_input, self.orthogonal_init = critic_input, orthogonal_init
        self.recurrent = gru_hidden is not None
        if self.recurrent:
            self.actor = _gru_actor_class()(tuple(actor_hidden), int(gru_hidden), num_actions)
        else:
            self.actor = MLP(tuple(actor_hidden), num_actions)
        self.critic = MLP(tuple(critic_hidden), 1)

    def _with_id(self, x):
        import jax.numpy as jnp

        ids = jnp.broadcast_to(jnp.eye(self.num_agents, dtype=x.dtype), (*x.shape[:-2], self.num_agents, self.num_agents))
        return jnp.concatenate([x, ids], axis=-1)

    def logits(self, actor_params, obs):
        """obs [..., N, O] -> masked-head logits [..., N, K] (mask them with the available actions); MLP actor."""
        return self.actor.apply(actor_params, self._with_id(obs))

    def initial_hidden(self, batch_shape: tuple[int, ...] = ()):
        """The hidden state of a fresh episode: zeros [*batch_shape, N, H] (H = 0 for the MLP actor)."""
        import jax.numpy as jnp

        return jnp.zeros((*batch_shape, self.num_agents, self.gru_hidden or 0), jnp.float32)

    def actor_step(self, actor_params, hidden, obs):
        """One step of the recurrent actor: (hidden [..., N, H], obs [..., N, O]) -> (hidden', logits [..., N, K])."""
        return self.actor.apply(actor_params, hidden, self._with_id(obs))

    def sequence_logits(self, actor_params, hidden0, obs, resets):
        """Replay sequences: hidden0 [B, N, H] (the state before step 0), obs [T, B, N, O], resets [T, B] (True
        where step t begins an episode: the hidden state is zeroed before it) -> logits [T, B, N, K]."""
        import jax
        import jax.numpy as jnp

        def step(hidden, xs):
            o, reset = xs
            hidden = jnp.where(reset[:, None, None], 0.0, hidden)
            return self.actor_step(actor_params, hidden, o)

        return jax.lax.scan(step, hidden0, (obs, resets))[1]

    def value(self, critic_params, state, obs):
        """state [..., S], obs [..., N, O] -> V(s, i) or V(o_i, i) (``critic_input``) [..., N]."""
        import jax.numpy as jnp

        if self.critic_input == "observation":
            return self.critic.apply(critic_params, self._with_id(obs))[..., 0]
        per_agent = jnp.broadcast_to(state[..., None, :], (*state.shape[:-1], self.num_agents, state.shape[-1]))
        return self.critic.apply(critic_params, self._with_id(per_agent))[..., 0]

    def init(self, key, obs_dim: int, state_dim: int):
        import jax
        import jax.numpy as jnp

        ka, kc, ko = jax.random.split(key, 3)
        obs = jnp.zeros((1, obs_dim + self.num_agents))
        actor = (self.actor.init(ka, jnp.zeros((1, self.gru_hidden)), obs) if self.recurrent else self.actor.init(ka, obs))
        critic_in = obs_dim if self.critic_input == "observation" else state_dim
        params = {"actor": actor, "critic": self.critic.init(kc, jnp.zeros((1, critic_in + self.num_agents)))}
        return orthogonal_dense_init(ko, params) if self.orthogonal_init else params


#: Gains of :func:`orthogonal_dense_init` (JaxMARL's PPO baselines, after CleanRL / PureJaxRL).
HIDDEN_GAIN, POLICY_HEAD_GAIN, VALUE_HEAD_GAIN = 2 ** 0.5, 0.01, 1.0


def orthogonal_dense_init(key, params):
    """Re-initialise every dense layer of the actor and critic: orthogonal kernels, zero biases; gain
    ``POLICY_HEAD_GAIN`` on the actor's output layer, ``VALUE_HEAD_GAIN`` on the critic's, ``HIDDEN_GAIN``
    elsewhere. The GRU cell keeps flax's own initialisation (JaxMARL's baselines do too)."""
    import flax
    import jax
    import jax.numpy as jnp

    flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(params))
    kernels = sorted(path for path in flat if path[-1] == "kernel" and "gru" not in path)

    def gain(path) -> float:
        part, layer = path[0], path[-2]
        siblings = [p[-2] for p in kernels if p[:-2] == path[:-2]]
        is_output = layer == "head" or (layer.startswith("Dense_") and "encoder" not in path
                                        and layer == max(siblings, key=lambda n: int(n.split("_")[1])))
        if not is_output:
            return HIDDEN_GAIN
        return POLICY_HEAD_GAIN if part == "actor" else VALUE_HEAD_GAIN

    for path, k in zip(kernels, jax.random.split(key, len(kernels))):
        flat[path] = jax.nn.initializers.orthogonal(gain(path))(k, flat[path].shape, flat[path].dtype)
        flat[path[:-1] + ("bias",)] = jnp.zeros_like(flat[path[:-1] + ("bias",)])
    return flax.traverse_util.unflatten_dict(flat)


# ------------------------------------------------------------------------------ value normalisation
#: Floor of the variance the value targets are scaled by (MAPPO's ValueNorm clamps it at 1e-2 too), so that
#: nearly constant early targets (e.g. all zero) are not blown up.
VALUE_NORM_MIN_VAR = 1e-2


def value_norm_init():
    """Running statistics of the value targets before any is seen: mean 0, variance 1, count 0 (identity)."""
    import jax.numpy as jnp

    return {"mean": jnp.zeros((), jnp.float32), "var": jnp.ones((), jnp.float32), "count": jnp.zeros((), jnp.float32)}


def value_norm_update(stats, targets):
    """Merge a batch of targets (any shape, all entries count) into the running mean / variance (Chan et al.'s
    parallel update, as :class:`omiga.behaviour.common.RunningMeanStd`): after any sequence of batches the
    statistics are the mean and (population) variance of all targets seen."""
    import jax.numpy as jnp

    x = jnp.reshape(targets, -1).astype(jnp.float32)
    n = jnp.float32(x.shape[0])
    batch_mean, batch_var = jnp.mean(x), jnp.var(x)
    total = stats["count"] + n
    delta = batch_mean - stats["mean"]
    m2 = stats["var"] * stats["count"] + batch_var * n + delta ** 2 * stats["count"] * n / total
    return {"mean": stats["mean"] + delta * n / total, "var": m2 / total, "count": total}


def _value_scale(stats):
    import jax.numpy as jnp

    return jnp.sqrt(jnp.maximum(stats["var"], VALUE_NORM_MIN_VAR))


def value_normalise(stats, x):
    return (x - stats["mean"]) / _value_scale(stats)


def value_denormalise(stats, x):
    return x * _value_scale(stats) + stats["mean"]


# ------------------------------------------------------------------------------ recurrent minibatches
def env_minibatches(key, num_envs: int, minibatches: int):
    """A random split of the environment copies into ``minibatches`` equal groups -> indices [M, E / M]:
    a recurrent minibatch is the whole rollout of each copy in its group."""
    import jax

    return jax.random.permutation(key, num_envs).reshape(minibatches, -1)


def sequence_minibatch(batch: dict[str, Any], envs):
    """The rows of environment copies ``envs`` [B] of a time-major batch (every array [T, E, ...], and
    ``hidden0`` [E, N, H], the actor's hidden state before the rollout's first step) -> [T, B, ...] and [B, N, H]."""
    return {name: x[envs] if name == "hidden0" else x[:, envs] for name, x in batch.items()}


def masked_entropy(logits, avail):
    """Entropy of the categorical over the available actions -> [..., N]."""
    import jax
    import jax.numpy as jnp

    from omiga.nets.policies import masked_logits

    log_p = jax.nn.log_softmax(masked_logits(logits, avail), axis=-1)
    return -jnp.sum(jnp.where(avail, jnp.exp(log_p) * log_p, 0.0), axis=-1)


# ---------------------------------------------------------------------------------- one update
def make_update(task, net: SmaxActorCritic, cfg: SmaxPPOConfig, total_updates: int):
    """The jitted ``update(runner) -> (runner, metrics)``: one rollout of E x T steps and the PPO epochs."""
    import jax
    import jax.numpy as jnp
    import optax

    from omiga.nets.policies import categorical_log_prob, categorical_sample

    E, T = cfg.num_envs, cfg.rollout_len
    recurrent, norm = net.recurrent, cfg.value_norm
    optimiser = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.scale_by_adam(eps=1e-5))
    step_all = jax.vmap(task.step)

    def rollout_step(carry, _):
        params, env_state, view, ep_return, hidden, stats, key = carry
        key, k_act, k_env = jax.random.split(key, 3)
        if recurrent:
            hidden, logits = net.actor_step(params["actor"], hidden, view.obs)
        else:
            logits = net.logits(params["actor"], view.obs)
        actions = categorical_sample(k_act, logits, view.avail)
        log_prob = categorical_log_prob(logits, view.avail, actions)
        prediction = net.value(params["critic"], view.state, view.obs)
        out = step_all(jax.random.split(k_env, E), env_state, actions)
        done = out.terminal | out.truncated
        # A time-limit end is not a terminal: bootstrap gamma V(s_T) into the last reward.
        final_prediction = net.value(params["critic"], out.final_view.state, out.final_view.obs)
        # with value_norm the critic predicts normalised values: GAE and the bootstrap use them denormalised
        value, final_value = ((value_denormalise(stats, prediction), value_denormalise(stats, final_prediction)) if norm
                              else (prediction, final_prediction))
        reward = cfg.reward_scale * out.reward[:, None] + cfg.gamma * final_value * out.truncated[:, None]
        ep_return = ep_return + out.reward
        finished = (jnp.sum(jnp.where(done, ep_return, 0.0)), jnp.sum(done), jnp.sum(out.won))
        transition = {"obs": view.obs, "state": view.state, "avail": view.avail, "actions": actions,
                      "log_prob": log_prob, "value": value, "prediction": prediction, "reward": reward, "done": done}
        if recurrent:  # a new episode starts from a zero hidden state
            hidden = jnp.where(done[:, None, None], 0.0, hidden)
        return (params, out.env_state, out.view, jnp.where(done, 0.0, ep_return), hidden, stats, key), (transition, finished)

    def value_loss(prediction, old_prediction, target):
        """The critic's squared error (on the normalised scale where value_norm is on), clipped with value_clip."""
        if cfg.value_clip:
            return clipped_value_error(prediction, old_prediction, target, cfg.clip)
        return (prediction - target) ** 2

    def loss_fn(params, mb):
        """PPO's clipped surrogate with the entropy bonus, plus the critic's squared error, on a minibatch of
        positions [P] with all their agents: obs [P, N, O], state [P, S], the rest [P, N] (recurrent actor:
        sequences, obs [T, B, N, O], state [T, B, S], the rest [T, B, N], hidden0 [B, N, H], resets [T, B])."""
        if recurrent:
            logits = net.sequence_logits(params["actor"], mb["hidden0"], mb["obs"], mb["resets"])
        else:
            logits = net.logits(params["actor"], mb["obs"])
        log_prob = categorical_log_prob(logits, mb["avail"], mb["actions"])
        ratio = jnp.exp(log_prob - mb["log_prob"])
        entropy = masked_entropy(logits, mb["avail"])
        actor_loss = -jnp.mean(clipped_surrogate(ratio, mb["advantage"], cfg.clip)) - cfg.entropy_coef * jnp.mean(entropy)
        prediction = net.value(params["critic"], mb["state"], mb["obs"])
        critic_loss = 0.5 * jnp.mean(value_loss(prediction, mb["prediction"], mb["return"]))
        return actor_loss + critic_loss, {"actor_loss": actor_loss, "critic_loss": critic_loss, "entropy": jnp.mean(entropy),
                                           "approx_kl": jnp.mean((ratio - 1) - (log_prob - mb["log_prob"])),
                                           "clip_frac": jnp.mean(jnp.abs(ratio - 1) > cfg.clip)}

    def minibatch_step(carry, positions, batch, lr):
        params, opt_state = carry
        mb = sequence_minibatch(batch, positions) if recurrent else jax.tree.map(lambda x: x[positions], batch)
        (_, info), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
        # Actor and critic share no parameters; each has its own clipped Adam, as in MAPPO.
        new_params, new_opt = {}, {}
        for part in ("actor", "critic"):
            updates, new_opt[part] = optimiser.update(grads[part], opt_state[part], params[part])
            new_params[part] = jax.tree.map(lambda x, u: x - lr * u, params[part], updates)
        return (new_params, new_opt), info

    @jax.jit
    def update(runner):
        params, opt_state, key = runner["params"], runner["opt"], runner["key"]
        hidden0, stats = runner.get("hidden"), runner.get("value_norm")
        (_, env_state, view, ep_return, hidden, _, key), (traj, finished) = jax.lax.scan(
            rollout_step, (params, runner["env_state"], runner["view"], runner["ep_return"], hidden0, stats, key),
            None, length=T)
        last_value = net.value(params["critic"], view.state, view.obs)
        if norm:
            last_value = value_denormalise(stats, last_value)
        advantage = gae_advantages(traj["reward"], traj["value"], traj["done"][..., None].astype(jnp.float32),
                                   last_value, cfg.gamma, cfg.gae_lambda)         # [T, E, N]
        returns = advantage + traj["value"]
        if norm:  # the statistics take this update's targets in before the critic learns them, normalised
            stats = value_norm_update(stats, returns)
            returns = value_normalise(stats, returns)
        if recurrent:
            # Sequences: the batch stays time-major [T, E, ...]; minibatches take whole environments.
            batch = {name: traj[name] for name in ("obs", "state", "avail", "actions", "log_prob", "prediction")}
            batch["hidden0"] = hidden0
            batch["resets"] = jnp.concatenate([jnp.zeros((1, E), bool), traj["done"][:-1]])  # hidden0 is already reset
            batch["return"] = returns
        else:
            positions = lambda x: x.reshape(T * E, *x.shape[2:])
            batch = {name: positions(traj[name]) for name in ("obs", "state", "avail", "actions", "log_prob", "prediction")}
            batch["return"] = positions(returns)
            advantage = positions(advantage)
        batch["advantage"] = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
        progress = runner["update"] / total_updates
        lr = cfg.lr * jnp.maximum(cfg.lr_final_frac, 1.0 - (1.0 - cfg.lr_final_frac) * progress)

        def epoch(carry, k):
            if recurrent:
                order = env_minibatches(k, E, cfg.minibatches)
            else:
                order = jax.random.permutation(k, T * E).reshape(cfg.minibatches, -1)
            return jax.lax.scan(partial(minibatch_step, batch=batch, lr=lr), carry, order)

        key, k_epochs = jax.random.split(key)
        (params, opt_state), info = jax.lax.scan(epoch, (params, opt_state), jax.random.split(k_epochs, cfg.epochs))
        returned, episodes, wins = (jnp.sum(x) for x in finished)
        metrics = {name: jnp.mean(value) for name, value in info.items()}
        metrics.update(episodes=episodes, return_sum=returned, wins=wins, lr=lr)
        new_runner = {"params": params, "opt": opt_state, "env_state": env_state, "view": view, "ep_return": ep_return,
                      "key": key, "update": runner["update"] + 1}
        if recurrent:
            new_runner["hidden"] = hidden
        if norm:
            new_runner["value_norm"] = stats
            metrics.update(value_norm_mean=stats["mean"], value_norm_std=jnp.sqrt(stats["var"]))
        return new_runner, metrics

    return update, optimiser


# ------------------------------------------------------------------------------------ policy files
def policy_header(map_name: str, cfg: SmaxPPOConfig, spec, env_steps: int, win_rate: float | None,
                  return_mean: float | None) -> dict[str, Any]:
    """A policy file's JSON header. ``actor`` says whether the actor is recurrent ('gru', with ``gru_hidden``);
    files written before it existed have neither key and are MLP actors."""
    header = {"task": SMAX_TASK_PREFIX + map_name, "env": "smax", "scenario": map_name, "trainer": "mappo",
              "kind": "categorical", "hidden": list(cfg.actor_hidden), "obs_sizes": list(spec.obs_sizes),
              "action_sizes": list(spec.action_sizes), "env_steps": env_steps, "train_win_rate": win_rate,
              "train_return_mean": return_mean, "actor": cfg.actor}
    if cfg.actor == "gru":
        header["gru_hidden"] = cfg.gru_hidden
    return header


class SmaxPolicy:
    """A saved SMAX actor and its header. An MLP actor gives ``logits(obs [..., N, O])`` (jitted); every actor
    gives ``step(hidden, obs) -> (hidden', logits)``, with ``initial_hidden(*batch)`` the state of a fresh
    episode (size 0 for an MLP actor, which ignores it). A recurrent actor's hidden state must be carried
    from step to step and reset to ``initial_hidden`` where an episode starts."""

    def __init__(self, params: dict[str, Any], header: dict[str, Any]):
        import jax

        self.params, self.header = params, header
        kind = header.get("actor", "mlp")
        if kind not in ("mlp", "gru"):
            raise ValueError(f"unknown actor '{kind}'")
        self.recurrent = kind == "gru"
        self.gru_hidden = int(header["gru_hidden"]) if self.recurrent else None
        self.net = SmaxActorCritic(len(header["obs_sizes"]), int(header["action_sizes"][0]), tuple(header["hidden"]), (1,),
                                   gru_hidden=self.gru_hidden)
        # parameters as an argument, not compiled in as constants
        self._step = jax.jit(self.net.actor_step) if self.recurrent else None
        self._logits = None if self.recurrent else jax.jit(self.net.logits)

    def logits(self, obs):
        if self.recurrent:
            raise TypeError("a recurrent (gru) SMAX policy has no logits(obs): use step(hidden, obs)")
        return self._logits(self.params, obs)

    def initial_hidden(self, *batch_shape: int):
        """Zeros [*batch_shape, N, H]: the hidden state at the start of an episode."""
        return self.net.initial_hidden(tuple(batch_shape))

    def step(self, hidden, obs):
        """(hidden [..., N, H], obs [..., N, O]) -> (hidden', logits [..., N, K])."""
        if self.recurrent:
            return self._step(self.params, hidden, obs)
        return hidden, self._logits(self.params, obs)


def save_smax_policy(path: Path, actor_params, header: dict[str, Any]) -> None:
    save_msgpack(path, {"params": actor_params, "header": json.dumps(header, sort_keys=True)})


def load_smax_policy(path: str | Path) -> SmaxPolicy:
    raw = load_msgpack(path)
    try:
        header = json.loads(raw["header"])
        if header.get("kind") != "categorical" or header.get("env") != "smax":
            raise ValueError("not a SMAX policy")
        return SmaxPolicy(raw["params"], header)
    except (KeyError, TypeError, ValueError) as error:
        raise OmigaInputError(path, f"not an omiga SMAX policy file ({type(error).__name__}: {error})") from None


# ------------------------------------------------------------------------------------------ trainer
def _runner_template(task, net: SmaxActorCritic, cfg: SmaxPPOConfig, optimiser, key):
    import jax
    import jax.numpy as jnp

    k_init, k_env, key = jax.random.split(key, 3)
    spec = task.spec
    params = net.init(k_init, spec.obs_dim, spec.state_dim)
    env_state, view = jax.vmap(task.reset)(jax.random.split(k_env, cfg.num_envs))
    runner = {"params": params, "opt": {part: optimiser.init(params[part]) for part in ("actor", "critic")},
              "env_state": env_state, "view": view, "ep_return": jnp.zeros(cfg.num_envs), "key": key,
              "update": jnp.zeros((), jnp.int32)}
    if net.recurrent:   # the actor's hidden state per copy and agent, carried from update to update
        runner["hidden"] = net.initial_hidden((cfg.num_envs,))
    if cfg.value_norm:  # the running statistics of the value targets
        runner["value_norm"] = value_norm_init()
    return runner


@cache
def _training_programs(map_name: str, cfg: SmaxPPOConfig, total_updates: int):
    """(task, net, jitted update, optimiser) of a run, built once per process for each map, config and length
    (tracing the update, a whole rollout of SMAX steps, takes tens of seconds; a resumed run reuses it)."""
    from omiga.envs.smax import SmaxTask

    task = SmaxTask(map_name)
    net = SmaxActorCritic(task.spec.num_agents, task.spec.action_dim, cfg.actor_hidden, cfg.critic_hidden,
                          gru_hidden=cfg.gru_hidden if cfg.actor == "gru" else None, critic_input=cfg.critic_input,
                          orthogonal_init=cfg.orthogonal_init)
    return (task, net, *make_update(task, net, cfg, total_updates))


def train(task_name: str, out: str | Path, steps: int, config: SmaxPPOConfig | None = None, resume: bool = False,
          quiet: bool = False, resume_overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train MAPPO on ``smax-<map>`` for ``steps`` environment steps in total (rounded up to whole updates),
    writing ``checkpoint.msgpack``, ``policies/`` and ``progress.csv`` / ``tb/`` into ``out``. With ``resume``
    the run continues from its checkpoint exactly (its stored config wins, ``resume_overrides`` aside)."""
    import jax
    from flax import serialization

    map_name = smax_map_of(task_name)
    out, ckpt_path, raw, cfg = open_run(out, task_name, SmaxPPOConfig, config, resume, resume_overrides)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policies").mkdir(exist_ok=True)

    per_update = cfg.num_envs * cfg.rollout_len
    task, net, update, optimiser = _training_programs(map_name, cfg, -(-steps // per_update))
    spec = task.spec
    runner = _runner_template(task, net, cfg, optimiser, jax.random.PRNGKey(cfg.seed))
    step = 0
    recent: dict[str, list[float]] = {"return": [], "win": []}   # per-update figures of the last updates
    if raw is not None:
        runner = serialization.from_state_dict(runner, raw["runner"])
        step = int(raw["step"])
        recent = json.loads(raw["recent"])

    def summary() -> tuple[float | None, float | None]:
        """Return and win rate of the episodes finished in the last 10 updates."""
        if not recent["return"]:
            return None, None
        return float(np.mean(recent["return"][-10:])), float(np.mean(recent["win"][-10:]))

    def save_policy_file(at_step: int) -> None:
        ret, win = summary()
        save_smax_policy(policy_path(out, at_step), runner["params"]["actor"],
                         policy_header(map_name, cfg, spec, at_step, win, ret))

    def save_checkpoint() -> None:
        save_msgpack(ckpt_path, {"runner": serialization.to_state_dict(jax.device_get(runner)), "step": step,
                                 **schedule.state(), "recent": json.dumps(recent),
                                 "config": json.dumps(dataclasses.asdict(cfg)), "task": task_name})

    schedule = SaveSchedule(out, cfg.policy_every, cfg.checkpoint_every, save_policy_file, save_checkpoint, raw)
    logger = RunLogger(out, steps, step, quiet)
    started = time.time()
    try:
        while step < steps:
            schedule.before_update(step)
            runner, info = update(runner)
            info = {k: float(v) for k, v in jax.device_get(info).items()}
            step += per_update
            episodes = info.pop("episodes")
            returned, wins = info.pop("return_sum"), info.pop("wins")
            if episodes > 0:
                recent["return"].append(returned / episodes)
                recent["win"].append(wins / episodes)
                recent = {k: v[-50:] for k, v in recent.items()}
            ret, win = summary()
            logger.log(step, {**info, "episodes": episodes, "return_mean": float("nan") if ret is None else ret,
                              "win_rate": float("nan") if win is None else win})
            schedule.after_update(step)
        schedule.finish(step)
    finally:
        logger.close()
    ret, win = summary()
    return {"env_steps": step, "return_mean": ret, "win_rate": win, "wall_s": round(time.time() - started, 1)}
