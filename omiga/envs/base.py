"""What every environment adapter offers: a spec of its sizes and a vectorised step over E copies."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


def action_mask(action_sizes: Sequence[int]) -> np.ndarray:
    """[N, A] float mask of each agent's real action dimensions, A the largest size (continuous actions are
    zero-padded to A)."""
    sizes = np.asarray(action_sizes)
    return (np.arange(sizes.max())[None, :] < sizes[:, None]).astype(np.float32)


@dataclass(frozen=True)
class EnvSpec:
    """Sizes of a multi-agent task, shared by environments, datasets and learners.

    Attributes:
        env: environment family (``"mamujoco"``, ``"smax"``).
        scenario: task name, e.g. ``"Hopper"``.
        agent_conf: agent layout, e.g. ``"3x1"``.
        num_agents: N.
        obs_sizes: true local observation size per agent; observations are zero-padded to the max.
        state_dim: size of the global state S.
        action_sizes: action size per agent (continuous) or number of discrete actions per agent.
        discrete: whether actions are discrete indices.
        episode_limit: time limit of an episode.
        agent_obsk: MaMuJoCo observation depth of the local view.
    """

    env: str
    scenario: str
    agent_conf: str
    num_agents: int
    obs_sizes: tuple[int, ...]
    state_dim: int
    action_sizes: tuple[int, ...]
    discrete: bool
    episode_limit: int
    agent_obsk: int | None = 1

    @property
    def obs_dim(self) -> int:
        return max(self.obs_sizes)

    @property
    def action_dim(self) -> int:
        return max(self.action_sizes)

    def action_mask(self) -> np.ndarray:
        """[N, A] float mask of each agent's real action dimensions (:func:`action_mask`)."""
        return action_mask(self.action_sizes)

    @property
    def name(self) -> str:
        return f"{self.scenario}-{self.agent_conf}" if self.agent_conf else self.scenario


@dataclass
class StepResult:
    """One vectorised step. After an episode ends its copy is reset at once: ``obs``/``state``/``avail``
    then show the new episode, and ``final_obs``/``final_state``/``final_avail`` the end of the old one."""

    obs: np.ndarray          # [E, N, O]
    state: np.ndarray        # [E, S]
    avail: np.ndarray | None  # [E, N, K]
    reward: np.ndarray       # [E]
    terminal: np.ndarray     # [E] bool
    truncated: np.ndarray    # [E] bool
    final_obs: np.ndarray    # [E, N, O] (equal to obs where the episode goes on)
    final_state: np.ndarray  # [E, S]
    final_avail: np.ndarray | None
    info: dict[str, Any]


class VecEnv(Protocol):
    """E copies of a multi-agent task stepped together (numpy in, numpy out)."""

    spec: EnvSpec
    num_envs: int

    def reset(self, seed: int | Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Reset every copy (copy e seeded with ``seed + e``, or with ``seed[e]`` for a sequence);
        returns (obs [E,N,O], state [E,S], avail)."""
        ...

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """Apply actions [E, N, A] (continuous) or [E, N] (discrete) to every copy, or only to the copies
        where ``active [E]`` is true (the others stay as they are and report zero reward)."""
        ...

    def close(self) -> None: ...
