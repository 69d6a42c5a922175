"""How a saved policy moves on a planar MaMuJoCo task (HalfCheetah, Hopper), beside its dataset.

A return says how far a policy went, not what it did; on HalfCheetah a return near 0 can be a cheetah
standing still or one lying on its back. This script replays a checkpoint's deterministic policy (as
``omiga eval`` does) and, per episode, reports the mean forward velocity, the share of steps upside down
(|torso pitch| > pi/2) and the share of action entries at the box's edge (|a| >= 0.999); then the same
statistics for the episodes of the dataset the run trained on.

The planar tasks' global state is the gymnasium observation, qpos[1:] then qvel (docs/reference.md: the
MaMuJoCo wrapper's state is the single-agent environment's observation), so the torso pitch is state[1] and the
forward velocity qvel[0] is state[len(qpos) - 1].

    OMIGA_DATA_DIR=.cache/datasets python scripts/mamujoco_gait.py runs/bench/<dataset>/<algo>/<run> --episodes 8
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from omiga.data.format import DatasetMetadata
from omiga.errors import OmigaInputError
from omiga.train.evaluate import Evaluator
from omiga.train.run import env_factory, load_policy, open_dataset

QPOS_SIZE = {"HalfCheetah": 9, "Hopper": 6}
"""qpos entries of each planar task (root x, z, pitch, then the joints)."""
UPSIDE_DOWN = np.pi / 2
SATURATED = 0.999


def gait(states: np.ndarray, actions: np.ndarray, qpos_size: int) -> dict[str, float]:
    """Mean forward velocity, share of steps upside down and share of saturated action entries of one episode
    (``states`` [T, S], ``actions`` [T, ...])."""
    return {"forward_velocity": float(np.mean(states[:, qpos_size - 1])),
            "upside_down": float(np.mean(np.abs(states[:, 1]) > UPSIDE_DOWN)),
            "saturated": float(np.mean(np.abs(actions) >= SATURATED))}


def policy_gaits(checkpoint: str, episodes: int) -> tuple[np.ndarray, list[dict[str, float]], dict[str, Any]]:
    """(returns [S, episodes], one gait per copy (seed-major), the run's description) of a checkpoint's policy."""
    learner, params, run = load_policy(checkpoint)
    metadata = DatasetMetadata(**run["dataset_metadata"])
    qpos_size = QPOS_SIZE.get(metadata.scenario)
    if qpos_size is None:
        raise OmigaInputError(checkpoint, f"a run on {metadata.scenario}: this script reads the planar tasks' "
                                          f"states only ({', '.join(QPOS_SIZE)})")
    trace: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    evaluator = Evaluator(env_factory(metadata), run["train"]["obs_mode"], episodes)
    try:
        result = evaluator.evaluate(learner, params, lambda s, a, active: trace.append((s.copy(), a.copy(), active.copy())))
    finally:
        evaluator.close()
    states, actions, active = (np.stack(x, axis=1) for x in zip(*trace))   # [copies, T, ...]
    gaits = [gait(states[i][active[i]], actions[i][active[i]], qpos_size) for i in range(len(states))]
    return result.returns, gaits, run


def dataset_gaits(name: str, qpos_size: int) -> tuple[np.ndarray, list[dict[str, float]]]:
    """(episode returns, one gait per episode) of a dataset."""
    data, _ = open_dataset(name)
    gaits = [gait(data.state[a:a + n], data.actions[a:a + n], qpos_size)
             for a, n in zip(data.episode_starts, data.episode_lengths)]
    return data.episode_returns(), gaits


def _describe(label: str, returns: np.ndarray, gaits: list[dict[str, float]]) -> None:
    upside = np.array([g["upside_down"] > 0.5 for g in gaits])
    velocity = np.array([g["forward_velocity"] for g in gaits])
    saturated = np.array([g["saturated"] for g in gaits])
    print(f"{label}: {len(returns)} episodes, return {returns.mean():.1f} ± {returns.std():.1f}; "
          f"forward velocity {velocity.mean():.2f} (median {np.median(velocity):.2f}); "
          f"saturated actions {saturated.mean():.0%}; mostly upside down: {upside.mean():.0%} of episodes"
          + (f" (their return {returns[upside].mean():.1f}, the others' {returns[~upside].mean():.1f})" if upside.any() else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="checkpoint file or run folder of a HalfCheetah or Hopper run")
    parser.add_argument("--episodes", type=int, default=8, help="episodes per seed (an integer >= 1; default 8)")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes: {args.episodes} is not an integer >= 1")
    returns, gaits, run = policy_gaits(args.checkpoint, args.episodes)
    for s in range(len(returns)):
        _describe(f"policy, seed index {s} (step {run['step']})", returns[s], gaits[s * args.episodes:(s + 1) * args.episodes])
    qpos_size = QPOS_SIZE[DatasetMetadata(**run["dataset_metadata"]).scenario]
    _describe(f"dataset {run['dataset']}", *dataset_gaits(run["dataset"], qpos_size))


if __name__ == "__main__":
    main()
