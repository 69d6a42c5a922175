"""Test helpers shared by the whole suite (importable as ``helpers`` from any test module)."""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
from types import ModuleType
from pathlib import Path
from typing import Any

import h5py
import jax.numpy as jnp
import numpy as np

from omiga.algos import LearnerSpec
from omiga.algos.base import Batch
from omiga.data.format import DatasetMetadata, MultiAgentDataset

JAX_CACHE_DIR = Path(__file__).resolve().parents[1] / ".cache" / "jax-compilation"


def load_script(path: Path, name: str) -> ModuleType:
    """A script of the repository (benchmarks/, scripts/: files, not package modules) imported as module ``name``."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def registry_load_error(tmp_path: Path, registry: dict[str, Any]) -> tuple[Path, str]:
    """Write ``registry`` as a registry file under ``tmp_path`` and load it: (its path, the one-line error)."""
    import pytest

    from omiga.datasets import registry as reg
    from omiga.errors import OmigaInputError

    path = tmp_path / "datasets.json"
    path.write_text(json.dumps(registry))
    with pytest.raises(OmigaInputError) as error:
        reg.load_registry(path)
    return path, str(error.value)


def jax_cache_env() -> dict[str, str]:
    """Environment variables that give a child process (a CLI run, a Ray worker) the suite's persistent XLA
    compilation cache, as conftest.py gives it to the test processes."""
    return {"JAX_COMPILATION_CACHE_DIR": str(JAX_CACHE_DIR), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


LIMIT = 6  # episode limit of the paper-layout test files: small keeps them tiny


def make_synthetic_dataset(num_agents: int = 3, discrete: bool = False, episodes: int = 4, seed: int = 0,
                           episode_limit: int = 12, state_dim: int = 7, num_actions: int = 5) -> MultiAgentDataset:
    """A small valid dataset with random content.

    Agents get different observation sizes (zero-padded to the largest) and, when continuous, different
    action sizes (zero-padded). Episode lengths vary in ``[2, episode_limit]``; the first episode runs
    to the time limit and is ``truncated``, the others end ``terminal`` before it. Discrete datasets
    carry action masks in which the chosen action is always available; agent ``i`` has
    ``num_actions - i % 2`` actions.
    """
    if episodes < 1 or episode_limit < 2:
        raise ValueError("need at least one episode and episode_limit >= 2")
    rng = np.random.default_rng(seed)
    lengths = np.concatenate([[episode_limit], rng.integers(2, episode_limit, size=episodes - 1)]).astype(np.int64)
    T, E, N = int(lengths.sum()), episodes, num_agents
    obs_sizes = np.array([4 + i % 3 for i in range(N)], np.int64)
    O = int(obs_sizes.max())
    pad = np.arange(O)[None, :] < obs_sizes[:, None]  # [N, O] true entries

    def observations(rows: int) -> np.ndarray:
        return (rng.normal(size=(rows, N, O)) * pad).astype(np.float32)

    ends = np.cumsum(lengths) - 1
    terminal = np.zeros(T, bool)
    truncated = np.zeros(T, bool)
    terminal[ends] = lengths < episode_limit
    truncated[ends] = lengths == episode_limit
    avail = final_avail = None
    if discrete:
        action_sizes = np.array([num_actions - i % 2 for i in range(N)], np.int64)
        valid = np.arange(num_actions)[None, :] < action_sizes[:, None]  # [N, K]
        avail = (rng.random((T, N, num_actions)) < 0.6) & valid
        actions = np.stack([[rng.choice(np.flatnonzero(valid[i])) for i in range(N)] for _ in range(T)]).astype(np.int32)
        np.put_along_axis(avail, actions[..., None].astype(np.int64), True, axis=-1)
        final_avail = valid[None].repeat(E, axis=0)
    else:
        action_sizes = np.array([1 + i % 2 for i in range(N)], np.int64)
        A = int(action_sizes.max())
        action_pad = np.arange(A)[None, :] < action_sizes[:, None]
        actions = (rng.uniform(-1, 1, size=(T, N, A)) * action_pad).astype(np.float32)
    metadata = DatasetMetadata(env="smax" if discrete else "mamujoco", scenario="synthetic",
                               agent_conf="" if discrete else f"{N}x1", quality="random",
                               episode_limit=episode_limit, source="tests.helpers.make_synthetic_dataset",
                               extra={"seed": seed})
    return MultiAgentDataset(
        state=rng.normal(size=(T, state_dim)).astype(np.float32), obs=observations(T), actions=actions,
        reward=rng.normal(size=T).astype(np.float32), terminal=terminal, truncated=truncated,
        episode_lengths=lengths, final_state=rng.normal(size=(E, state_dim)).astype(np.float32),
        final_obs=observations(E), obs_sizes=obs_sizes, action_sizes=action_sizes, metadata=metadata,
        avail=avail, final_avail=final_avail,
    )


def random_batch(spec: LearnerSpec, rows: int, seed: int, *, next_actions: bool = False) -> Batch:
    """A minibatch of random rows shaped for ``spec`` like :func:`omiga.train.sampler.sample_batch`'s.

    Rows are 70% inside an episode, 20% terminal and 10% truncated (no data action follows). The next row's
    action and ``next_actions_valid``, which only in-sample methods read, are filled in with ``next_actions``.
    Continuous actions lie in (-1, 1) and are zero on each agent's padded dimensions. Discrete actions are
    drawn among each agent's real actions; about 60% of the real actions are available, always including the
    data's own (and action 0 in ``next_avail`` when no next action is given), never a padded one.
    """
    rng = np.random.default_rng(seed)
    n = spec.num_agents
    normal = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)
    kind = rng.choice(3, size=rows, p=[0.7, 0.2, 0.1])  # inside, terminal, truncated
    fields: dict[str, Any] = dict(obs=normal(rows, n, spec.obs_dim), state=normal(rows, spec.state_dim),
                                  reward=normal(rows), terminal=jnp.asarray(kind == 1, jnp.float32),
                                  next_obs=normal(rows, n, spec.obs_dim), next_state=normal(rows, spec.state_dim))
    if next_actions:
        fields["next_actions_valid"] = jnp.asarray(kind == 0, jnp.float32)
    if not spec.discrete:
        mask = jnp.asarray(spec.action_mask())
        fields["actions"] = jnp.tanh(normal(rows, n, spec.action_dim)) * mask
        if next_actions:
            fields["next_actions"] = jnp.tanh(normal(rows, n, spec.action_dim)) * mask
        return Batch(**fields)
    sizes = np.asarray(spec.action_sizes)
    real = np.arange(spec.action_dim)[None] < sizes[:, None]  # [N, K]

    def available(chosen: np.ndarray) -> np.ndarray:
        avail = (rng.random((rows, n, spec.action_dim)) < 0.6) & real
        np.put_along_axis(avail, chosen[..., None], True, axis=-1)
        return avail

    actions = (rng.random((rows, n)) * sizes).astype(np.int64)
    following = (rng.random((rows, n)) * sizes).astype(np.int64) if next_actions else np.zeros((rows, n), np.int64)
    fields.update(actions=jnp.asarray(actions, jnp.int32), avail=jnp.asarray(available(actions)),
                  next_avail=jnp.asarray(available(following)))
    if next_actions:
        fields["next_actions"] = jnp.asarray(following, jnp.int32)
    return Batch(**fields)


def save_hopper_shaped_dataset(path: Path, episode_limit: int = 20) -> Path:
    """A tiny random dataset with Hopper 3x1's sizes and metadata, so runs on it evaluate in real MaMuJoCo."""
    from omiga.data.format import save_dataset
    from omiga.envs import mamujoco_spec

    spec = mamujoco_spec("Hopper", "3x1", episode_limit=episode_limit)
    dataset = make_synthetic_dataset(num_agents=3, episodes=5, seed=5, episode_limit=episode_limit, state_dim=spec.state_dim)
    rng = np.random.default_rng(0)
    pad = (np.arange(spec.obs_dim)[None, :] < np.array(spec.obs_sizes)[:, None]).astype(np.float32)
    dataset.obs = rng.normal(size=(dataset.num_transitions, 3, spec.obs_dim)).astype(np.float32) * pad
    dataset.final_obs = rng.normal(size=(dataset.num_episodes, 3, spec.obs_dim)).astype(np.float32) * pad
    dataset.obs_sizes = np.array(spec.obs_sizes)
    dataset.metadata.scenario, dataset.metadata.agent_conf = "Hopper", "3x1"
    dataset.action_sizes = np.ones(3, np.int64)
    dataset.actions = dataset.actions[..., :1].copy()
    save_dataset(dataset, path)
    return path


def one_step_game(actions: np.ndarray, reward: np.ndarray, num_actions: int | None, avail: np.ndarray | None) -> MultiAgentDataset:
    """Each transition is a whole episode from one fixed state: a repeated cooperative matrix game."""
    T, N = actions.shape[:2]
    obs = np.ones((T, N, 2), np.float32)
    return MultiAgentDataset(
        state=np.ones((T, 3), np.float32), obs=obs, actions=actions, reward=reward.astype(np.float32),
        terminal=np.ones(T, bool), truncated=np.zeros(T, bool), episode_lengths=np.ones(T, np.int64),
        final_state=np.ones((T, 3), np.float32), final_obs=obs.copy(), obs_sizes=np.full(N, 2),
        action_sizes=np.full(N, num_actions if num_actions else actions.shape[2]),
        metadata=DatasetMetadata(env="game", scenario="matrix", obs_mode="local", episode_limit=1),
        avail=avail, final_avail=None if avail is None else avail.copy())

# Payoff of the cooperative matrix game: 10 for the joint action (2, 3), less elsewhere; agent 0's action 1
# (whose row would pay 20) is never available. Each agent's optimal action is also its best on average under
# the behaviour, so a monotone value decomposition can represent the optimum.
GAME_PAYOFF = np.array([[3.0, 1.0, 1.0, 3.0], [20.0, 20.0, 20.0, 20.0], [4.0, 2.0, 3.0, 10.0], [1.0, 0.0, 0.0, 4.0]])
GAME_BEHAVIOUR = (np.array([0.7, 0.0, 0.1, 0.2]), np.array([0.7, 0.1, 0.1, 0.1]))  # mostly (0, 0): a poor mixture


def matrix_game_dataset(transitions: int = 4000, seed: int = 0) -> MultiAgentDataset:
    """The discrete game played by :data:`GAME_BEHAVIOUR`, with a little reward noise."""
    rng = np.random.default_rng(seed)
    K = GAME_PAYOFF.shape[0]
    avail = np.ones((transitions, 2, K), bool)
    avail[:, 0, 1] = False
    actions = np.stack([rng.choice(K, size=transitions, p=p) for p in GAME_BEHAVIOUR], axis=1).astype(np.int32)
    reward = GAME_PAYOFF[actions[:, 0], actions[:, 1]] + rng.normal(scale=0.1, size=transitions)
    return one_step_game(actions, reward, K, avail)


def continuous_game_reward(a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """r = 10 (-(a1 + a2 - 0.8)^2 - (a1 - a2)^2): optimum 0 at (0.4, 0.4)."""
    return 10 * (-((a1 + a2 - 0.8) ** 2) - (a1 - a2) ** 2)


CONTINUOUS_BEHAVIOUR_MEAN, CONTINUOUS_BEHAVIOUR_STD = -0.3, 0.35


def continuous_game_dataset(transitions: int = 4000, seed: int = 1) -> MultiAgentDataset:
    """Two agents, one action each, acting around (-0.3, -0.3), far from the optimum (0.4, 0.4)."""
    rng = np.random.default_rng(seed)
    actions = np.clip(rng.normal(CONTINUOUS_BEHAVIOUR_MEAN, CONTINUOUS_BEHAVIOUR_STD, size=(transitions, 2, 1)),
                      -0.99, 0.99).astype(np.float32)
    return one_step_game(actions, continuous_game_reward(actions[:, 0, 0], actions[:, 1, 0]), None, None)


# ------------------------------------------------------------ the paper's file layouts (importer tests)
def write_paper_mujoco(path: Path, lengths: list[int], *, open_tail: int = 0, empty_after: int | None = None,
                       num_agents: int = 3, obs_dim: int = 5, act_dim: int = 2, seed: int = 0,
                       d_column: bool = True) -> dict[str, np.ndarray]:
    """Write a file in the paper's layout: per episode its transitions then one d = 1 final row.

    ``empty_after``: an extra d = 1 row right after that episode (an empty episode); ``open_tail``: rows
    after the last d = 1 row (an episode cut by the end of the file). Returns the arrays written.
    """
    done: list[float] = []
    for index, length in enumerate(lengths):
        done += [0.0] * length + [1.0]
        if index == empty_after:
            done.append(1.0)
    done += [0.0] * open_tail
    T = len(done)
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(T, obs_dim)).astype(np.float32)
    arrays = {
        "s": np.repeat(state[:, None], num_agents, axis=1),
        "o": rng.normal(size=(T, num_agents, obs_dim)).astype(np.float32),
        "a": (2.0 * rng.normal(size=(T, num_agents, act_dim))).astype(np.float32),  # unclipped, often outside [-1, 1]
        "r": rng.normal(size=(T, 1)).astype(np.float32),
        "d": np.asarray(done, np.float32).reshape(T, 1) if d_column else np.asarray(done, bool),
    }
    with h5py.File(path, "w") as f:
        for key, array in arrays.items():
            f.create_dataset(key, data=array)
    return arrays


N_AGENTS, G_DIM, OBS_DIM, N_ACTIONS = 3, 4, 5, 6


def make_smac_episode(rng: np.random.Generator, length: int, *, done_last: bool = True,
                      ragged: bool = False) -> list[list[list[Any]]]:
    """One episode as MADT stored it: per agent a list of steps [g, o, [a], [r], [done], avail].

    Each agent has its own global state (agent-specific states, as MAPPO's SMAC wrapper gives), agent 2
    dies (done) two steps before the end, and the chosen action is always available.
    """
    episode = []
    rewards = rng.normal(size=length).astype(np.float32)
    for agent in range(N_AGENTS):
        steps = []
        for t in range(length - (1 if ragged and agent == 1 else 0)):
            avail = (rng.random(N_ACTIONS) < 0.5).astype(np.int64)
            action = int(rng.integers(N_ACTIONS))
            avail[action] = 1
            dead = agent == 2 and t >= length - 2
            done = (t == length - 1 and done_last) or dead
            steps.append([rng.normal(size=G_DIM).astype(np.float32), rng.normal(size=OBS_DIM).astype(np.float32),
                          [np.int64(action)] if t % 2 else np.array([action]), np.array([rewards[t]]),
                          [done], avail])
        episode.append(steps)
    return episode


class Exploit:
    """Unpickling this runs a shell command that creates the file ``target``."""

    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return os.system, (f"touch {shlex.quote(str(self.target))}",)


def reference_gaussian_log_prob(distribution: str, out: np.ndarray, actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """log pi(a | o) [..., N] of an actor head ``out`` [..., N, 2A], written out in float64 from the definitions:
    'tanh-gaussian': log N(atanh a; mu, sigma) - log(1 - a^2 + 1e-6), with a clamped to +-(1 - 1e-7) in float32;
    'gaussian': log N(a; tanh(mu), sigma); 'laplace': -|a - tanh(mu)| / b - log(2 b), b = sigma. mu and log sigma are
    clamped to [-9, 9] and [-5, 2]."""
    out = np.asarray(out, np.float64)
    half = out.shape[-1] // 2
    mean, log_std = np.clip(out[..., :half], -9, 9), np.clip(out[..., half:], -5, 2)
    a = np.asarray(actions, np.float64)
    if distribution == "laplace":
        return np.sum((-np.abs(a - np.tanh(mean)) / np.exp(log_std) - log_std - np.log(2.0)) * mask, axis=-1)
    if distribution == "tanh-gaussian":
        bound = np.float64(np.float32(1 - 1e-7))   # the clamp happens in float32: 1 - 1.19e-7
        a = np.clip(a, -bound, bound)
        centre, value, jacobian = mean, np.arctanh(a), np.log(1 - a**2 + 1e-6)
    else:
        centre, value, jacobian = np.tanh(mean), a, 0.0
    per_dim = -0.5 * ((value - centre) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi) - jacobian
    return np.sum(per_dim * mask, axis=-1)


def train_and_evaluate(run_cli: Any, dataset: Path, run: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """`omiga train` ``dataset`` into ``run`` for 200 steps with an evaluation every 100 (one episode, a small
    network), then `omiga eval` the run over 2 episodes; both must succeed with finite returns. Returns the run's
    results.json and the evaluation's JSON."""
    code, out, err = run_cli("train", "--dataset", dataset, "--steps", "200", "--eval-every", "100",
                             "--eval-episodes", "1", "--log-every", "100", "--hidden", "32,32", "--out", run,
                             "--no-progress", "--no-tensorboard")
    assert code == 0, err
    results = json.loads((run / "results.json").read_text())
    assert [entry["step"] for entry in results["history"]] == [100, 200]
    assert np.isfinite(results["final"]["return_mean"]).all()
    code, out, err = run_cli("eval", run, "--episodes", "2", "--json")
    assert code == 0, err
    evaluated = json.loads(out)
    assert np.isfinite(evaluated["return_mean"]).all()
    return results, evaluated
