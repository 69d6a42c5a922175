"""A diagnostic cooperative game: continuous actions, a known optimum, and a data mean that provably scores nothing.

N agents each choose an action a_i in [-1, 1]^A at each of H steps; the team's reward depends on the joint action
a (N x A entries) alone, through two separated peaks ("modes") m_k whose every entry is c_k:

    r(a) = max_k  v_k max(0, 1 - d(a, m_k) / rho^2),     d(a, m) = mean over the N x A entries of (a_ij - m)^2

Peak k is an inverted paraboloid of height v_k and root-mean-square radius rho, and the reward is 0 outside both.
The game is fully cooperative and needs coordination: a joint action scores only where *every* agent is near the
*same* peak, so miscoordination (one agent at +c, the other at -c) scores 0, and so does the per-agent average of
the two modes (every entry 0, at distance |c_k| > rho from both peaks). The optimum is every agent at the higher
peak, H v_max per episode. Observations and state are the elapsed fraction of the episode, t / H: the reward does
not depend on them, so the optimal policy is the same at every step and for every gamma, and a multi-step game is
H independent rounds whose returns add up (which keeps a return filter from isolating the good rounds; docs in
docs/datasets/diagnostic-game.md).

The scripted joint strategies of :data:`STRATEGIES` (all agents at peak A, all at peak B, or split between them)
are the game's behaviour policies; ``omiga.datasets.recipes.polygame_rollout`` mixes them into datasets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from omiga.envs.base import EnvSpec, StepResult
from omiga.errors import OmigaInputError

ENV = "polygame"
TASK_PREFIX = "polygame-"


@dataclass(frozen=True)
class Game:
    """One scenario of the game (module docstring): sizes, horizon and the two peaks."""

    num_agents: int
    action_dim: int
    horizon: int
    centres: tuple[float, float]
    """c_k: every entry of peak k's joint action (peak A first)."""
    heights: tuple[float, float]
    """v_k: the reward at peak k's centre."""
    radius: float
    """rho: the root-mean-square distance from a peak's centre at which its reward reaches 0."""

    def reward(self, actions: np.ndarray) -> np.ndarray:
        """r(a) of joint actions [..., N, A] (clipped to [-1, 1], as the environment plays them) -> [...]."""
        a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
        peaks = [v * np.maximum(0.0, 1.0 - np.mean(np.square(a - c), axis=(-2, -1)) / self.radius ** 2)
                 for c, v in zip(self.centres, self.heights)]
        return np.maximum(*peaks)

    def peak_actions(self, peaks: Sequence[int]) -> np.ndarray:
        """[N, A]: agent i at the centre of peak ``peaks[i]`` (0: A, 1: B)."""
        return np.repeat(np.asarray([self.centres[k] for k in peaks], np.float64)[:, None], self.action_dim, axis=1)

    @property
    def optimum_return(self) -> float:
        """The best episode return: every agent at the higher peak's centre, every step."""
        return float(self.horizon * max(self.heights))


SCENARIOS: dict[str, Game] = {
    "twopeaks": Game(num_agents=2, action_dim=1, horizon=1, centres=(0.5, -0.5), heights=(1.0, 0.5), radius=0.4),
    "twopeaks-h10": Game(num_agents=2, action_dim=1, horizon=10, centres=(0.5, -0.5), heights=(1.0, 0.5), radius=0.4),
}
"""Peaks at +-0.5 with rho 0.4: their balls are disjoint (centres 1.0 apart), and the per-agent average of the two
modes (0) lies 0.5 > rho from both. ``twopeaks`` is one round; ``twopeaks-h10`` ten rounds per episode."""


STRATEGIES: dict[str, tuple[int, int]] = {
    "coordinated-a": (0, 0),
    "coordinated-b": (1, 1),
    "miscoordinated-ab": (0, 1),
    "miscoordinated-ba": (1, 0),
}
"""The scripted joint strategies: the peak (0: A, 1: B) of even-numbered agents, then of odd-numbered ones."""


def strategy_actions(game: Game, strategy: str) -> np.ndarray:
    """[N, A]: the noise-free joint action of a scripted strategy (:data:`STRATEGIES`)."""
    if strategy not in STRATEGIES:
        raise OmigaInputError("policy", f"unknown {ENV} strategy '{strategy}' (known: {', '.join(STRATEGIES)})")
    even, odd = STRATEGIES[strategy]
    return game.peak_actions([even if i % 2 == 0 else odd for i in range(game.num_agents)])


def scenario_of(task: str) -> str | None:
    """The scenario a task names, ``polygame-twopeaks`` or (as a run's metadata does) ``twopeaks``; None for a
    task of another environment family."""
    name = task[len(TASK_PREFIX):] if task.startswith(TASK_PREFIX) else task
    return name if name in SCENARIOS else None


def game_of(scenario: str) -> Game:
    if scenario not in SCENARIOS:
        raise OmigaInputError("scenario", f"unknown {ENV} scenario '{scenario}' (known: {', '.join(SCENARIOS)})")
    return SCENARIOS[scenario]


class PolygameVecEnv:
    """E auto-resetting copies of a scenario (see :class:`omiga.envs.base.VecEnv`). The game is deterministic: the
    seeds of ``reset`` are accepted for the interface's sake and change nothing. An episode ends as terminal after
    its H rounds; an ``episode_limit`` below H truncates it there instead."""

    def __init__(self, scenario: str, agent_conf: str = "", num_envs: int = 1, episode_limit: int | None = None):
        self.game = game_of(scenario)
        if agent_conf:
            raise OmigaInputError("agent_conf", f"{ENV} scenarios have no agent layout, got '{agent_conf}'")
        if num_envs < 1:
            raise OmigaInputError("num_envs", f"must be >= 1, got {num_envs}")
        if episode_limit is not None and episode_limit < 1:
            raise OmigaInputError("episode_limit", f"must be >= 1, got {episode_limit}")
        g = self.game
        limit = g.horizon if episode_limit is None else min(g.horizon, episode_limit)
        self.spec = EnvSpec(env=ENV, scenario=scenario, agent_conf="", num_agents=g.num_agents,
                            obs_sizes=(1,) * g.num_agents, state_dim=1, action_sizes=(g.action_dim,) * g.num_agents,
                            discrete=False, episode_limit=limit, agent_obsk=None)
        self.num_envs = num_envs
        self._t = np.zeros(num_envs, np.int64)
        self._started = False

    def _views(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(obs [E, N, 1], state [E, 1]) at elapsed rounds ``t`` [E]."""
        state = (t / self.game.horizon).astype(np.float32)[:, None]
        return np.repeat(state[:, None, :], self.game.num_agents, axis=1), state

    def reset(self, seed: int | Sequence[int]) -> tuple[np.ndarray, np.ndarray, None]:
        seeds = [seed + e for e in range(self.num_envs)] if isinstance(seed, int) else list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} copies")
        self._t[:] = 0
        self._started = True
        return (*self._views(self._t), None)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        if not self._started:
            raise RuntimeError("step() before reset()")
        g, E = self.game, self.num_envs
        actions = np.asarray(actions, np.float64).reshape(E, g.num_agents, -1)[..., :g.action_dim]
        active = np.ones(E, bool) if active is None else np.asarray(active, bool)
        reward = np.where(active, g.reward(actions), 0.0).astype(np.float32)
        t = np.where(active, self._t + 1, self._t)
        terminal = active & (t >= g.horizon)
        truncated = active & ~terminal & (t >= self.spec.episode_limit)
        final_obs, final_state = self._views(t)
        self._t = np.where(terminal | truncated, 0, t)
        obs, state = self._views(self._t)
        return StepResult(obs=obs, state=state, avail=None, reward=reward, terminal=terminal, truncated=truncated,
                          final_obs=final_obs, final_state=final_state, final_avail=None, info={})

    def close(self) -> None:
        self._started = False
