"""On-policy cooperative MARL: HAPPO and MAPPO in one module.

Both use decentralised Gaussian actors (one MLP per agent, acting on its own local observation, with a
state-independent log-std) and a centralised critic V(s) on the global state. They differ only in how the
actors are updated from one batch:

* **MAPPO** (``sequential=False``): every agent takes its clipped-surrogate step at the same time,
  ``L_i = E[min(r_i A, clip(r_i) A)]``.
* **HAPPO** (``sequential=True``, Kuba et al. 2022): agents are updated one after another in a fresh
  random order; agent ``i_m`` maximises ``E[min(r_{i_m} M, clip(r_{i_m}) M)]`` with
  ``M = A * prod_{j<m} pi_new_{i_j}(a|o) / pi_old_{i_j}(a|o)``, the importance-ratio correction factor of
  the agents updated before it (detached).

The whole update (GAE, critic epochs x minibatches, and the actor updates) is one jitted function built on
``lax.scan``; environment stepping stays in numpy (:class:`omiga.envs.mamujoco.MaMuJoCoVecEnv`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Annotated, Any

import annotated_types as at
import numpy as np

from omiga.behaviour.common import (PPOSchedule, RunLogger, RunningMeanStd, SaveSchedule, actor_init, actor_mean, clean_obs,
                                    clipped_surrogate, gae_advantages, obs_pad_mask, open_run, parse_task, policy_path,
                                    recent_mean, save_msgpack, save_policy, task_key)
from omiga.config import Activation, NonNegativeFloat, PositiveFloat, PositiveInt, UnitInterval, Widths, config_class
from omiga.errors import OmigaInputError

LOG_2PI = math.log(2 * math.pi)


@config_class
class PPOConfig(PPOSchedule):
    """Hyper-parameters of HAPPO / MAPPO (MuJoCo PPO defaults)."""

    sequential: bool = True
    """True: HAPPO (sequential agent updates in random order); false: MAPPO."""
    actor_lr: UnitInterval = 3e-4
    """Adam learning rate of the actors, annealed linearly to lr_final_frac of it."""
    critic_lr: UnitInterval = 5e-4
    """Adam learning rate of the critic, annealed linearly to lr_final_frac of it."""
    entropy_coef: NonNegativeFloat = 0.0
    """Entropy bonus of the actors."""
    max_grad_norm: PositiveFloat = 0.5
    """Global-norm gradient clip of each optimiser."""
    actor_hidden: Widths = (64, 64)
    """Actor MLP widths."""
    critic_hidden: Widths = (256, 256)
    """Critic MLP widths."""
    activation: Activation = "tanh"
    """Actor activation."""
    log_std_init: Annotated[float, at.Interval(ge=-20, le=2)] = -0.5
    """Initial state-independent log-std of every action dimension."""
    scale_rewards: bool = True
    """Divide rewards by the running std of the discounted return."""
    checkpoint_every: PositiveInt = 100_000
    """Environment steps between full checkpoints."""
    policy_every: PositiveInt = 25_000
    """Environment steps between saved policy files."""

    def __post_init__(self) -> None:
        if self.minibatches > self.num_envs * self.rollout_len:
            raise OmigaInputError("--minibatches", f"must be at most num_envs x rollout_len = "
                                                   f"{self.num_envs * self.rollout_len}, got {self.minibatches}")

    @property
    def algo(self) -> str:
        return "happo" if self.sequential else "mappo"


# ------------------------------------------------------------------------------------ jax pieces
_FUNCTION_CACHE: dict[str, Any] = {}


def _build_functions(cfg: PPOConfig, num_agents: int, obs_dim: int, state_dim: int, act_dim: int,
                     action_mask: np.ndarray):
    """The jitted init / act / value / update functions, cached per (config, shapes) so a resumed run in
    the same process does not compile again."""
    key = json.dumps([dataclasses.asdict(cfg), num_agents, obs_dim, state_dim, act_dim, action_mask.tolist()])
    if key not in _FUNCTION_CACHE:
        _FUNCTION_CACHE[key] = _make_functions(cfg, num_agents, obs_dim, state_dim, act_dim, action_mask)
    return _FUNCTION_CACHE[key]


def _make_functions(cfg: PPOConfig, num_agents: int, obs_dim: int, state_dim: int, act_dim: int,
                    action_mask: np.ndarray):
    import jax
    import jax.numpy as jnp
    import optax

    from omiga.nets.layers import MLP

    mask = jnp.asarray(action_mask, jnp.float32)  # [N, A]
    critic = MLP(tuple(cfg.critic_hidden), 1)
    actor_opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.scale_by_adam(eps=1e-5))
    critic_opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.scale_by_adam(eps=1e-5))

    def value(cp, s):
        return critic.apply(cp, s)[..., 0]

    def log_prob(params, obs, act, m):
        """One agent (unstacked params) or all agents (stacked); obs [..., O], act [..., A], m [A] or [N, A]."""
        mean = actor_mean(params, obs, cfg.activation)
        log_std = params["log_std"]
        z = (act - mean) / jnp.exp(log_std)
        return jnp.sum(m * (-0.5 * z ** 2 - log_std - 0.5 * LOG_2PI), axis=-1)

    def init(key):
        ka, kc = jax.random.split(key)
        ap = actor_init(int(jax.random.randint(ka, (), 0, 2**31 - 1)), num_agents, obs_dim, act_dim,
                        tuple(cfg.actor_hidden), cfg.log_std_init)
        ap = jax.tree_util.tree_map(jnp.asarray, ap)
        cp = jax.jit(critic.init)(kc, jnp.zeros((1, state_dim)))
        return {"actor": ap, "critic": cp, "actor_opt": jax.jit(jax.vmap(actor_opt.init))(ap), "critic_opt": jax.jit(critic_opt.init)(cp)}

    @jax.jit
    def act(ap, cp, obs, state, key):
        mean = actor_mean(ap, obs, cfg.activation)                     # [E, N, A]
        std = jnp.exp(ap["log_std"])
        a = mean + std * jax.random.normal(key, mean.shape) * mask
        return a, log_prob(ap, obs, a, mask), value(cp, state)

    value_jit = jax.jit(value)

    def minibatch_indices(key, batch):
        perm = jax.random.permutation(key, batch)
        return perm.reshape(cfg.minibatches, batch // cfg.minibatches)

    def agent_update(params, opt_state, obs, act_, old_logp, adv, factor, m, lr, key):
        """PPO epochs x minibatches for one agent; obs [B, O], act_ [B, A], the rest [B]."""
        def loss_fn(p, idx):
            logp = log_prob(p, obs[idx], act_[idx], m)
            ratio = jnp.exp(logp - old_logp[idx])
            weighted = factor[idx] * adv[idx]
            surrogate = clipped_surrogate(ratio, weighted, cfg.clip)
            entropy = jnp.sum(m * (p["log_std"] + 0.5 * (LOG_2PI + 1)))
            loss = -surrogate.mean() - cfg.entropy_coef * entropy
            return loss, {"actor_loss": loss, "clip_frac": jnp.mean(jnp.abs(ratio - 1) > cfg.clip),
                          "approx_kl": jnp.mean((ratio - 1) - (logp - old_logp[idx]))}

        def step(carry, idx):
            p, o = carry
            (_, info), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, idx)
            updates, o = actor_opt.update(grads, o, p)
            p = jax.tree_util.tree_map(lambda x, u: x - lr * u, p, updates)
            return (p, o), info

        def epoch(carry, k):
            return jax.lax.scan(step, carry, minibatch_indices(k, obs.shape[0]))

        (params, opt_state), info = jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, cfg.epochs))
        return params, opt_state, jax.tree_util.tree_map(jnp.mean, info)

    @jax.jit
    def update(ts, batch, lr_frac, key):
        """batch: obs [T,E,N,O], state [T,E,S], actions [T,E,N,A], logp [T,E,N], value [T,E], reward [T,E],
        done [T,E] (episode ended after the step; truncations already bootstrapped into reward), last_value [E]."""
        T, E = batch["reward"].shape

        adv = gae_advantages(batch["reward"], batch["value"], batch["done"], batch["last_value"], cfg.gamma, cfg.gae_lambda)
        returns = adv + batch["value"]
        B = T * E
        flat = lambda x: x.reshape(B, *x.shape[2:])
        obs, state, acts, old_logp = flat(batch["obs"]), flat(batch["state"]), flat(batch["actions"]), flat(batch["logp"])
        returns, adv = flat(returns), flat(adv)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        k_critic, k_perm, k_actor = jax.random.split(key, 3)

        # critic
        def critic_loss(cp, idx):
            return 0.5 * jnp.mean((value(cp, state[idx]) - returns[idx]) ** 2)

        def critic_step(carry, idx):
            cp, o = carry
            loss, grads = jax.value_and_grad(critic_loss)(cp, idx)
            updates, o = critic_opt.update(grads, o, cp)
            cp = jax.tree_util.tree_map(lambda x, u: x - cfg.critic_lr * lr_frac * u, cp, updates)
            return (cp, o), loss

        def critic_epoch(carry, k):
            return jax.lax.scan(critic_step, carry, minibatch_indices(k, B))

        (cp, copt), vloss = jax.lax.scan(critic_epoch, (ts["critic"], ts["critic_opt"]), jax.random.split(k_critic, cfg.epochs))

        # actors
        ap, aopt = ts["actor"], ts["actor_opt"]
        lr = cfg.actor_lr * lr_frac
        obs_n = jnp.swapaxes(obs, 0, 1)         # [N, B, O]
        acts_n = jnp.swapaxes(acts, 0, 1)       # [N, B, A]
        logp_n = jnp.swapaxes(old_logp, 0, 1)   # [N, B]
        agent_keys = jax.random.split(k_actor, num_agents)
        if cfg.sequential:
            order = jax.random.permutation(k_perm, num_agents)

            def agent_step(carry, i):
                ap, aopt, factor = carry
                take = lambda tree: jax.tree_util.tree_map(lambda x: x[i], tree)
                p_i, o_i, info = agent_update(take(ap), take(aopt), obs_n[i], acts_n[i], logp_n[i], adv, factor,
                                              mask[i], lr, agent_keys[i])
                put = lambda tree, new: jax.tree_util.tree_map(lambda x, y: x.at[i].set(y), tree, new)
                new_logp = log_prob(p_i, obs_n[i], acts_n[i], mask[i])
                factor = jax.lax.stop_gradient(factor * jnp.exp(new_logp - logp_n[i]))
                return (put(ap, p_i), put(aopt, o_i), factor), info

            (ap, aopt, factor), info = jax.lax.scan(agent_step, (ap, aopt, jnp.ones(B)), order)
            info = jax.tree_util.tree_map(jnp.mean, info)
            info["factor_std"] = factor.std()
        else:
            ones = jnp.ones(B)
            ap, aopt, info = jax.vmap(agent_update, in_axes=(0, 0, 0, 0, 0, None, None, 0, None, 0))(
                ap, aopt, obs_n, acts_n, logp_n, adv, ones, mask, lr, agent_keys)
            info = jax.tree_util.tree_map(jnp.mean, info)
        info["value_loss"] = vloss.mean()
        info["std"] = jnp.sum(jnp.exp(ap["log_std"]) * mask) / jnp.sum(mask)
        return {"actor": ap, "critic": cp, "actor_opt": aopt, "critic_opt": copt}, info

    return init, act, value_jit, update


# ------------------------------------------------------------------------------------------ trainer
def train(task: str, out: str | Path, steps: int, config: PPOConfig | None = None, resume: bool = False,
          quiet: bool = False, resume_overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train HAPPO / MAPPO on a MaMuJoCo task for ``steps`` env steps in total, writing into ``out``:
    ``checkpoint.msgpack`` (full state, every ``checkpoint_every`` steps and at the end), ``policies/`` (a
    policy file every ``policy_every`` steps, the start included), ``progress.csv`` and ``tb/``.
    With ``resume`` the run continues from ``checkpoint.msgpack`` (its stored config wins)."""
    import jax
    from flax import serialization

    from omiga.envs.mamujoco import MaMuJoCoVecEnv

    scenario, conf = parse_task(task)
    out, ckpt_path, raw, cfg = open_run(out, task_key(scenario, conf), PPOConfig, config, resume, resume_overrides)
    if (cfg.num_envs * cfg.rollout_len) % cfg.minibatches:
        raise OmigaInputError("config", "num_envs * rollout_len must be divisible by minibatches")
    out.mkdir(parents=True, exist_ok=True)
    (out / "policies").mkdir(exist_ok=True)

    env = MaMuJoCoVecEnv(scenario, conf, cfg.num_envs)
    spec = env.spec
    N, O, A, S, E = spec.num_agents, spec.obs_dim, spec.action_dim, spec.state_dim, cfg.num_envs
    action_mask = spec.action_mask()
    init, act, value_fn, update = _build_functions(cfg, N, O, S, A, action_mask)

    key = jax.random.PRNGKey(cfg.seed)
    key, k_init = jax.random.split(key)
    ts = init(k_init)
    obs_rms, state_rms, ret_rms = RunningMeanStd((N, O)), RunningMeanStd((S,)), RunningMeanStd(())
    step, update_idx = 0, 0
    recent: list[float] = []
    if raw is not None:
        ts = serialization.from_state_dict(ts, raw["train_state"])
        obs_rms.load_state_dict(raw["obs_rms"]); state_rms.load_state_dict(raw["state_rms"]); ret_rms.load_state_dict(raw["ret_rms"])
        step, update_idx = int(raw["step"]), int(raw["update_idx"])
        key = np.asarray(raw["key"], np.uint32)
        recent = [float(x) for x in np.asarray(raw["recent_returns"]).reshape(-1)]
    header = {"task": task_key(scenario, conf), "scenario": scenario, "agent_conf": conf, "trainer": cfg.algo,
              "activation": cfg.activation, "hidden": list(cfg.actor_hidden), "obs_sizes": list(spec.obs_sizes),
              "action_sizes": list(spec.action_sizes), "squash": "none"}

    def save_policy_file(at_step: int) -> None:
        h = dict(header, env_steps=at_step, train_return_mean=recent_mean(recent) if recent else None)
        save_policy(policy_path(out, at_step), ts["actor"], obs_rms, h)

    def save_checkpoint() -> None:
        save_msgpack(ckpt_path, {"train_state": serialization.to_state_dict(ts), "obs_rms": obs_rms.state_dict(),
                                 "state_rms": state_rms.state_dict(), "ret_rms": ret_rms.state_dict(),
                                 "step": step, "update_idx": update_idx, "key": np.asarray(key),
                                 **schedule.state(), "recent_returns": np.asarray(recent[-100:], np.float64),
                                 "config": json.dumps(dataclasses.asdict(cfg)), "task": task_key(scenario, conf)})

    schedule = SaveSchedule(out, cfg.policy_every, cfg.checkpoint_every, save_policy_file, save_checkpoint, raw)
    logger = RunLogger(out, steps, step, quiet)
    pad = obs_pad_mask(spec.obs_sizes, O)
    obs, state, _ = env.reset(seed=cfg.seed * 100_003 + update_idx * 977)
    obs = clean_obs(obs, pad)
    ep_ret, disc_ret = np.zeros(E), np.zeros(E)
    batch_size = E * cfg.rollout_len
    T = cfg.rollout_len
    buf = {"obs": np.zeros((T, E, N, O), np.float32), "state": np.zeros((T, E, S), np.float32),
           "actions": np.zeros((T, E, N, A), np.float32), "logp": np.zeros((T, E, N), np.float32),
           "value": np.zeros((T, E), np.float32), "reward": np.zeros((T, E), np.float32), "done": np.zeros((T, E), np.float32)}
    t_start = time.time()
    try:
        while step < steps:
            schedule.before_update(step)
            raw_obs, raw_state = [], []
            ret_std = math.sqrt(ret_rms.var + 1e-8) if cfg.scale_rewards else 1.0
            for t in range(T):
                obs_n = obs_rms.normalise(obs).astype(np.float32)
                state_n = state_rms.normalise(state).astype(np.float32)
                key, k = jax.random.split(key)
                a, logp, v = act(ts["actor"], ts["critic"], obs_n, state_n, k)
                a = np.asarray(a)
                res = env.step(np.clip(a, -1.0, 1.0))
                raw_obs.append(obs); raw_state.append(state)
                r = res.reward.astype(np.float64)
                ep_ret += r
                disc_ret = disc_ret * cfg.gamma + r
                ret_rms.update(disc_ret)
                r_scaled = r / ret_std
                if res.truncated.any():
                    fs = state_rms.normalise(res.final_state).astype(np.float32)
                    v_final = np.asarray(value_fn(ts["critic"], fs))
                    r_scaled = r_scaled + cfg.gamma * v_final * res.truncated
                done = res.terminal | res.truncated
                for e in np.flatnonzero(done):
                    recent.append(float(ep_ret[e]))
                ep_ret[done] = 0.0
                disc_ret[done] = 0.0
                buf["obs"][t], buf["state"][t], buf["actions"][t] = obs_n, state_n, a
                buf["logp"][t], buf["value"][t] = np.asarray(logp), np.asarray(v)
                buf["reward"][t], buf["done"][t] = r_scaled, done
                obs, state = clean_obs(res.obs, pad), res.state
            last_v = np.asarray(value_fn(ts["critic"], state_rms.normalise(state).astype(np.float32)))
            obs_rms.update(np.stack(raw_obs))
            state_rms.update(np.stack(raw_state))
            lr_frac = max(cfg.lr_final_frac, 1.0 - (1.0 - cfg.lr_final_frac) * step / max(steps, 1))
            key, k = jax.random.split(key)
            ts, info = update(ts, dict(buf, last_value=last_v), np.float32(lr_frac), k)
            step += batch_size
            update_idx += 1
            recent = recent[-100:]
            metrics = {k: float(v) for k, v in info.items()}
            metrics["return_mean"] = recent_mean(recent)
            metrics["lr_frac"] = lr_frac
            logger.log(step, metrics)
            schedule.after_update(step)
        schedule.finish(step)
    finally:
        logger.close()
        env.close()
    return {"env_steps": step, "return_mean": recent_mean(recent),
            "wall_s": time.time() - t_start}
