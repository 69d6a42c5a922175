"""SMAC-style StarCraft micromanagement through JaxMARL's SMAX, as a vectorised, auto-resetting environment.

SMAX (``jaxmarl``) re-implements SMAC's unit combat in JAX; the enemy team is SMAX's heuristic AI
(``HeuristicEnemySMAX``, JaxMARL's own setting for SMAC-like tasks). Two layers live here:

* :class:`SmaxTask` - pure functions on one copy (``reset(key)``, ``step(key, env_state, actions)``) that
  jit, vmap and ``lax.scan`` freely; the jitted MAPPO behaviour trainer scans over them.
* :class:`SmaxVecEnv` - E copies behind omiga's numpy :class:`~omiga.envs.base.VecEnv`, for evaluation and
  dataset rollouts.

What the adapter adds to SMAX, and why:

* **SMAC's reward.** SMAX pays the enemy team's mean fraction of health lost plus 1 for a win (a won
  episode returns 2, half of it for winning). The adapter pays SMAC's reward instead (:func:`smac_reward`):
  the enemy health dealt + 10 per kill + 200 for a win, times 20 / max_reward, where max_reward = 10 x
  enemies + 200 + the enemies' total health. A won episode returns 20 either way, but the share of winning
  is SMAC's (2.7 of the 20 on 6h_vs_8z), so returns, and the dataset quality bins on them, are SMAC's.
* **Episode limits.** SMAC's own limits (``MAPS[...].episode_limit``: 70 for 5m_vs_6m, 150 for 6h_vs_8z,
  400 for corridor and 2c_vs_64zg) replace SMAX's default of 100 steps; an episode has at most that many
  steps (SMAX's ``max_steps`` is one less: it checks its counter before incrementing it). An episode that
  reaches the limit with both teams alive is *truncated*, not terminal (SMAC reports it as ``episode_limit``).
* **Final rows.** JaxMARL's ``step`` resets a finished copy and returns only the new episode's first
  observation; the adapter calls ``step_env`` and ``reset`` itself with exactly the same key split, so
  observations equal JaxMARL's while the last observation of a finished episode is kept (``final_*``).
* **Win flag.** ``info["won"]`` is true where an episode just ended with every enemy dead and an ally
  alive (SMAX's won-battle condition); evaluation turns it into a win rate.

Maps (:data:`MAPS`): SMAX ships 5m_vs_6m and 6h_vs_8z. It has no colossus and no terrain, so SMAC's
corridor and 2c_vs_64zg cannot be rebuilt; ``corridor-standin`` and ``2c_vs_64zg-standin`` are the
closest honest stand-ins, described in ``docs/smax.md``.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache, cached_property
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from omiga.envs.base import EnvSpec, StepResult
from omiga.errors import OmigaInputError

# SMAC's reward settings (StarCraft2Env's defaults, smac/env/starcraft2/starcraft2.py: reward_death_value,
# reward_win, reward_defeat = 0, reward_scale_rate, reward_only_positive = True).
SMAC_DEATH_VALUE = 10.0
SMAC_WIN_VALUE = 200.0
SMAC_SCALE_RATE = 20.0
"""A won episode returns this much: SMAC divides its reward by max_reward / reward_scale_rate."""


def smac_max_reward(enemy_max_health: Sequence[float]) -> float:
    """SMAC's ``max_reward``: 10 per enemy + 200 for the win + every enemy's full health and shields (SMAX
    has no shields: a unit's health is the sum of SC2's hit points and shields)."""
    return SMAC_DEATH_VALUE * len(enemy_max_health) + SMAC_WIN_VALUE + float(sum(enemy_max_health))


def smac_reward(health_before: jax.Array, health_after: jax.Array, won: jax.Array, max_reward: float) -> jax.Array:
    """One step's reward as SMAC's ``reward_battle`` + ``step`` compute it with their default settings:
    ``(|damage dealt + 10 x kills| + 200 x won) x 20 / max_reward``.

    ``health_before`` / ``health_after``: the enemies' health [M] before and after the step. A kill is an
    enemy whose health went from positive to zero; its damage is the health it had left, as in SMAC.
    """
    damage = jnp.sum(health_before - health_after)
    kills = jnp.sum((health_before > 0) & (health_after <= 0))
    battle = jnp.abs(damage + SMAC_DEATH_VALUE * kills)   # reward_only_positive: SMAC takes the absolute value
    return ((battle + SMAC_WIN_VALUE * won) * (SMAC_SCALE_RATE / max_reward)).astype(jnp.float32)

# SMAX's six unit types (its constructor defaults, kept in this order) plus the colossus-like unit of the
# 2c_vs_64zg stand-in. The last row's numbers are SC2's colossus: 200 hit points + 150 shields, range 7,
# 2 x (10 + 5 vs light) damage every 1.07 s (zerglings are light), speed 3.15, radius 1.0. SMAX has no
# splash damage and no cliffs, the two things that let colossi beat 64 zerglings in SMAC.
_UNIT_TYPES = {
    # name:            (shorthand, velocity, attack, range, sight, radius, health, cooldown)
    "marine": ("m", 3.15, 9.0, 5.0, 9.0, 0.375, 45.0, 0.61),
    "marauder": ("M", 2.25, 10.0, 6.0, 10.0, 0.5625, 125.0, 1.07),
    "stalker": ("s", 4.13, 13.0, 6.0, 10.0, 0.625, 160.0, 1.87),
    "zealot": ("Z", 3.15, 8.0, 2.0, 9.0, 0.5, 150.0, 0.86),
    "zergling": ("z", 4.13, 5.0, 2.0, 8.0, 0.375, 35.0, 0.5),
    "hydralisk": ("h", 3.15, 12.0, 5.0, 9.0, 0.625, 80.0, 0.59),
    "colossus_like": ("c", 3.15, 30.0, 7.0, 10.0, 1.0, 350.0, 1.07),
}
_SMAX_TYPES = tuple(_UNIT_TYPES)[:6]


@dataclass(frozen=True)
class SmaxMap:
    """One SMAX task: the units of each team, SMAC's episode limit, and the SMAC map it stands for."""

    name: str
    allies: tuple[tuple[str, int], ...]
    enemies: tuple[tuple[str, int], ...]
    episode_limit: int
    smac_map: str
    standin: bool = False
    """True where SMAX cannot rebuild the SMAC map and this is a stand-in (see docs/smax.md)."""

    @property
    def enemy_max_health(self) -> tuple[float, ...]:
        """Each enemy's full health (SMAX's unit health: SC2's hit points plus shields)."""
        return tuple(_UNIT_TYPES[unit][6] for unit, count in self.enemies for _ in range(count))

    @property
    def unit_type_names(self) -> tuple[str, ...]:
        used = {unit for unit, _ in self.allies + self.enemies}
        return _SMAX_TYPES + tuple(u for u in _UNIT_TYPES if u not in _SMAX_TYPES and u in used)


MAPS: dict[str, SmaxMap] = {m.name: m for m in (
    SmaxMap("5m_vs_6m", (("marine", 5),), (("marine", 6),), 70, "5m_vs_6m"),
    SmaxMap("6h_vs_8z", (("hydralisk", 6),), (("zealot", 8),), 150, "6h_vs_8z"),
    SmaxMap("corridor-standin", (("zealot", 6),), (("zergling", 24),), 400, "corridor", standin=True),
    SmaxMap("2c_vs_64zg-standin", (("colossus_like", 2),), (("zergling", 64),), 400, "2c_vs_64zg", standin=True),
)}


@contextlib.contextmanager
def _stdout_silenced():
    """Importing jaxmarl prints a notice about optional submodules to stdout, and its MABrax module resets
    ``sys.stdout`` / ``sys.stderr`` to the interpreter's original streams (undoing any redirection, a test
    runner's capture included). So: silence file descriptor 1 meanwhile, then put both streams back. The
    notice would otherwise precede every one-line CLI error and every progress line."""
    saved_out, saved_err = sys.stdout, sys.stderr
    saved_out.flush()
    saved_fd, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved_fd, 1)
        os.close(saved_fd)
        os.close(devnull)
        sys.stdout, sys.stderr = saved_out, saved_err


def _import_jaxmarl():
    try:
        with _stdout_silenced():
            import jaxmarl
            from jaxmarl.environments.smax import Scenario
    except ImportError as error:
        raise OmigaInputError("env", f"SMAX needs the 'jaxmarl' package ({error}); install omiga with its dependencies") from None
    return jaxmarl, Scenario


def make_smax(map_name: str, episode_limit: int | None = None):
    """JaxMARL's ``HeuristicEnemySMAX`` for one of :data:`MAPS` (SMAX's defaults otherwise)."""
    if map_name not in MAPS:
        raise OmigaInputError("scenario", f"unknown SMAX map '{map_name}' (known: {', '.join(MAPS)})")
    if episode_limit is not None and episode_limit < 1:
        raise OmigaInputError("episode_limit", f"must be >= 1, got {episode_limit}")
    smax_map = MAPS[map_name]
    jaxmarl, Scenario = _import_jaxmarl()
    names = smax_map.unit_type_names
    index = {name: i for i, name in enumerate(names)}
    types = [index[u] for u, count in smax_map.allies for _ in range(count)]
    types += [index[u] for u, count in smax_map.enemies for _ in range(count)]
    num_allies = sum(count for _, count in smax_map.allies)
    scenario = Scenario(jnp.asarray(types, jnp.uint8), num_allies, len(types) - num_allies, False, False)
    column = lambda k: jnp.asarray([_UNIT_TYPES[n][k] for n in names], jnp.float32)
    limit = smax_map.episode_limit if episode_limit is None else episode_limit
    # SMAX checks its step counter before incrementing it, so max_steps=L ends episodes after L + 1 steps.
    return jaxmarl.make("HeuristicEnemySMAX", scenario=scenario, max_steps=limit - 1,
                        unit_type_names=list(names), unit_type_shorthands=[_UNIT_TYPES[n][0] for n in names],
                        unit_type_velocities=column(1), unit_type_attacks=column(2),
                        unit_type_attack_ranges=column(3), unit_type_sight_ranges=column(4),
                        unit_type_radiuses=column(5), unit_type_health=column(6),
                        unit_type_weapon_cooldowns=column(7))


class TaskView(NamedTuple):
    """What the agents and the mixer see of one copy."""

    obs: jax.Array    # [N, O] float32
    state: jax.Array  # [S] float32, SMAX's world state
    avail: jax.Array  # [N, K] bool


class TaskStep(NamedTuple):
    env_state: Any      # the next episode's state where this one ended
    view: TaskView      # likewise
    reward: jax.Array   # [] float32, SMAC's reward (a won episode returns 20)
    terminal: jax.Array  # [] bool: a team was wiped out
    truncated: jax.Array  # [] bool: the episode limit was reached with both teams alive
    won: jax.Array      # [] bool
    final_view: TaskView  # the view after this step, before any reset


class SmaxTask:
    """Pure functions on one copy of a SMAX map (jit, vmap and scan them freely)."""

    def __init__(self, map_name: str, episode_limit: int | None = None):
        self.map = MAPS.get(map_name)
        self.env = make_smax(map_name, episode_limit)
        self.num_agents = self.env.num_allies
        self.num_actions = int(self.env.num_ally_actions)
        self.episode_limit = int(self.env.max_steps) + 1  # see make_smax
        self.max_reward = smac_max_reward(self.map.enemy_max_health)

    @cached_property
    def spec(self) -> EnvSpec:
        obs, _ = jax.eval_shape(self.env.reset, jax.random.PRNGKey(0))
        return EnvSpec(env="smax", scenario=self.map.name, agent_conf="", num_agents=self.num_agents,
                       obs_sizes=(int(obs[self.env.agents[0]].shape[0]),) * self.num_agents,
                       state_dim=int(obs["world_state"].shape[0]), action_sizes=(self.num_actions,) * self.num_agents,
                       discrete=True, episode_limit=self.episode_limit, agent_obsk=None)

    def _view(self, obs: dict[str, jax.Array], env_state: Any) -> TaskView:
        avail = self.env.get_avail_actions(env_state)
        return TaskView(obs=jnp.stack([obs[a] for a in self.env.agents]).astype(jnp.float32),
                        state=obs["world_state"].astype(jnp.float32),
                        avail=jnp.stack([avail[a] for a in self.env.agents]).astype(bool))

    def reset(self, key: jax.Array) -> tuple[Any, TaskView]:
        obs, env_state = self.env.reset(key)
        # JaxMARL's initial enemy-policy state holds a Python int (a weakly typed int32) where every later state
        # holds a strong one: a jitted step would be traced twice, once for a fresh state and once for the rest.
        env_state = jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), env_state)
        return env_state, self._view(obs, env_state)

    def step(self, key: jax.Array, env_state: Any, actions: jax.Array) -> TaskStep:
        """One step of every ally (``actions [N]`` ints); resets the copy when the episode ends.

        The key is split as JaxMARL's ``MultiAgentEnv.step`` splits it, so the result equals JaxMARL's.
        """
        key, key_reset = jax.random.split(key)
        action_dict = {a: actions[i] for i, a in enumerate(self.env.agents)}
        obs, after, _, dones, _ = self.env.step_env(key, env_state, action_dict)
        final_view = self._view(obs, after)
        alive = after.state.unit_alive
        allies_alive = alive[: self.num_agents].any()
        enemies_alive = alive[self.num_agents:].any()
        done = dones["__all__"]
        truncated = done & allies_alive & enemies_alive
        won = done & allies_alive & ~enemies_alive
        reward = smac_reward(env_state.state.unit_health[self.num_agents:], after.state.unit_health[self.num_agents:],
                             won, self.max_reward)
        reset_state, reset_view = self.reset(key_reset)
        pick = lambda new, old: jax.tree.map(lambda x, y: jax.lax.select(done, x, y), new, old)
        return TaskStep(env_state=pick(reset_state, after), view=pick(reset_view, final_view),
                        reward=reward, terminal=done & ~truncated, truncated=truncated, won=won,
                        final_view=final_view)


def copy_keys(seeds: Sequence[int]) -> jax.Array:
    """The PRNG key of each copy after ``reset(seeds)``: copy e starts from ``PRNGKey(seeds[e])``."""
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))


@cache
def _vec_programs(map_name: str, episode_limit: int | None) -> tuple[SmaxTask, Callable[..., Any], Callable[..., Any]]:
    """(task, jitted vmapped reset, jitted vmapped step) of a map, shared by every :class:`SmaxVecEnv` of it:
    tracing SMAX's step takes seconds, and evaluations and rollouts make a new environment each."""
    task = SmaxTask(map_name, episode_limit)

    def reset_copy(key: jax.Array):
        key, reset_key = jax.random.split(key)
        env_state, view = task.reset(reset_key)
        return key, env_state, view

    def step_copy(key: jax.Array, env_state: Any, view: TaskView, actions: jax.Array, active: jax.Array):
        next_key, step_key = jax.random.split(key)
        out = task.step(step_key, env_state, actions)
        keep = lambda new, old: jax.tree.map(lambda x, y: jax.lax.select(active, x, y), new, old)
        return (keep(next_key, key), keep(out.env_state, env_state), keep(out.view, view),
                jnp.where(active, out.reward, 0.0), out.terminal & active, out.truncated & active,
                out.won & active, keep(out.final_view, view))

    return task, jax.jit(jax.vmap(reset_copy)), jax.jit(jax.vmap(step_copy))


class SmaxVecEnv:
    """E auto-resetting copies of a SMAX map (see :class:`omiga.envs.base.VecEnv`).

    Copy e's key starts as ``PRNGKey(seed_e)``; ``reset`` splits it into (key, reset key) and every step
    into (key, step key), so each copy's randomness depends on its seed alone, never on E.
    """

    def __init__(self, map_name: str, num_envs: int = 1, episode_limit: int | None = None):
        if num_envs < 1:
            raise OmigaInputError("num_envs", f"must be >= 1, got {num_envs}")
        self.task, self._reset, self._step = _vec_programs(map_name, episode_limit)
        self.spec = self.task.spec
        self.num_envs = num_envs
        self._keys = self._env_state = self._view = None

    def reset(self, seed: int | Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        seeds = [seed + e for e in range(self.num_envs)] if isinstance(seed, int) else list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} copies")
        self._keys, self._env_state, self._view = self._reset(copy_keys(seeds))
        return tuple(np.asarray(x) for x in self._view)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        if self._keys is None:
            raise RuntimeError("step() before reset()")
        active = np.ones(self.num_envs, bool) if active is None else np.asarray(active, bool)
        actions = jnp.asarray(np.asarray(actions).reshape(self.num_envs, self.spec.num_agents), jnp.int32)
        (self._keys, self._env_state, self._view, reward, terminal, truncated, won,
         final_view) = self._step(self._keys, self._env_state, self._view, actions, jnp.asarray(active))
        obs, state, avail = (np.asarray(x) for x in self._view)
        final_obs, final_state, final_avail = (np.asarray(x) for x in final_view)
        return StepResult(obs=obs, state=state, avail=avail, reward=np.asarray(reward), terminal=np.asarray(terminal),
                          truncated=np.asarray(truncated), final_obs=final_obs, final_state=final_state,
                          final_avail=final_avail, info={"won": np.asarray(won)})

    def close(self) -> None:
        self._keys = self._env_state = self._view = None


def smax_spec(map_name: str, episode_limit: int | None = None) -> EnvSpec:
    """The sizes of a SMAX map (no environment is stepped)."""
    return _vec_programs(map_name, episode_limit)[0].spec
