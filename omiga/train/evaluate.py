"""Policy evaluation in the real environment: every seed's policy, many episodes, one vectorised env.

The copies of one :class:`~omiga.envs.base.VecEnv` are laid out seed-major ([S * episodes]); episode j
of every seed starts from the same environment seed, so seeds are compared on common starts. Actions
are the learner's deterministic ones (tanh(mean) / greedy over available actions), computed for all
seeds in one jitted call per environment step. Where the environment reports ``info["won"]`` (SMAX,
SMAC) the result also holds which episodes were won, and the summary a win rate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from omiga.algos.base import Learner
from omiga.data.views import agent_inputs
from omiga.envs.base import VecEnv

EnvFactory = Callable[[int], VecEnv]


@dataclass
class EvaluationResult:
    returns: np.ndarray   # [S, episodes] undiscounted team returns
    lengths: np.ndarray   # [S, episodes]
    wins: np.ndarray | None = None  # [S, episodes] bool, where the environment reports battles won

    def summary(self) -> dict[str, list[float]]:
        out = {"return_mean": self.returns.mean(axis=1).tolist(), "return_std": self.returns.std(axis=1).tolist(),
               "length_mean": self.lengths.mean(axis=1).tolist()}
        if self.wins is not None:
            out["win_rate"] = self.wins.mean(axis=1).tolist()
        return out


class Evaluator:
    """Runs ``num_episodes`` deterministic episodes per seed; ``env_seed`` fixes the episodes' starts."""

    def __init__(self, make_env: EnvFactory, obs_mode: str, num_episodes: int = 32, env_seed: int = 10_000):
        self.make_env, self.obs_mode = make_env, obs_mode
        self.num_episodes, self.env_seed = num_episodes, env_seed
        self._env: VecEnv | None = None
        self._act_cache: dict[int, Callable[..., jnp.ndarray]] = {}

    def _env_for(self, num_seeds: int) -> VecEnv:
        needed = num_seeds * self.num_episodes
        if self._env is None or self._env.num_envs != needed:
            if self._env is not None:
                self._env.close()
            self._env = self.make_env(needed)
        return self._env

    def _act_fn(self, learner: Learner) -> Callable[..., jnp.ndarray]:
        key = id(learner)
        if key not in self._act_cache:
            mode, n = self.obs_mode, learner.spec.num_agents

            def act(params: Any, obs: jnp.ndarray, state: jnp.ndarray, avail: jnp.ndarray | None) -> jnp.ndarray:
                inputs = agent_inputs(mode, "local", state, obs, n)
                return learner.act(params, inputs, avail, jax.random.PRNGKey(0), True)

            self._act_cache[key] = jax.jit(jax.vmap(act))
        return self._act_cache[key]

    def evaluate(self, learner: Learner, policy_params: Any,
                 observe: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None) -> EvaluationResult:
        """``policy_params`` carry a leading seed axis [S, ...]. ``observe(state, actions, active)``, where given,
        sees every step before it is taken: the global states [S * episodes, ...], the actions chosen for them
        and which copies are still in their first episode (diagnostics; scripts/mamujoco_gait.py)."""
        num_seeds = int(jax.tree_util.tree_leaves(policy_params)[0].shape[0])
        env, act = self._env_for(num_seeds), self._act_fn(learner)
        E = self.num_episodes
        obs, state, avail = env.reset([self.env_seed + (i % E) for i in range(env.num_envs)])
        total = np.zeros(env.num_envs)
        length = np.zeros(env.num_envs, np.int64)
        active = np.ones(env.num_envs, bool)
        wins: np.ndarray | None = None
        while active.any():
            split = lambda x: None if x is None else jnp.asarray(x).reshape(num_seeds, E, *x.shape[1:])
            seed_major = np.asarray(act(policy_params, split(obs), split(state), split(avail)))
            actions = seed_major.reshape(env.num_envs, *seed_major.shape[2:])
            if observe is not None:
                observe(state, actions, active)
            result = env.step(actions, active)
            total += np.where(active, result.reward, 0.0)
            length += active
            if "won" in result.info:
                wins = (np.zeros(env.num_envs, bool) if wins is None else wins) | (active & result.info["won"])
            active &= ~(result.terminal | result.truncated)
            obs, state, avail = result.obs, result.state, result.avail
        return EvaluationResult(returns=total.reshape(num_seeds, E), lengths=length.reshape(num_seeds, E),
                                wins=None if wins is None else wins.reshape(num_seeds, E))

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
