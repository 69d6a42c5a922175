"""Record the noise-free return of every behaviour policy of registry datasets (``behaviour_policies``).

    python scripts/behaviour/policy_returns.py [NAME ...] [--force] [--episodes 32] [--seed 0]

For each named dataset (default: every entry without ``behaviour_policies``; ``--force`` measures entries that
have it again), every distinct behaviour policy of its recipe (:func:`omiga.datasets.registry.recipe_policy_files`:
a concatenation's or mix's parts followed) is rolled out without its noise in the dataset's own environment, with
the recipes' own rollout code:

* MaMuJoCo (``omiga.datasets.recipes.rollout``): each agent plays the Gaussian policy's mean action, clipped to
  [-1, 1] (``random_action_prob`` 0: the recipe's noisy mixture with no random action); environment copy e is
  reset with ``seed + e`` and the copies' episodes are kept round-robin, so short episodes are not favoured.
* SMAX (``omiga.datasets.recipes.smax_rollout`` with ``greedy``): each agent takes its most probable available
  action; copy j starts from ``fold_in(PRNGKey(seed), j)``. The win rate is recorded too.
* The diagnostic game (``omiga.datasets.recipes.polygame_rollout``): the "policies" are its scripted joint strategies
  (``omiga.envs.polygame.STRATEGIES``), played without their Gaussian noise.

A policy that several datasets share (medium and medium-expert, the lite and full sizes) is rolled out once per
run (by task and policy file). The registry is re-read before every write and written atomically after each
dataset, so a killed run keeps what it measured and a rerun goes on from there; each measured dataset's card and
the cards' index are regenerated from its entry. Rerun it (``--force NAME ...``) after a dataset is rebuilt with
other policies or rewards: ``make_registry.py`` and ``make_smax_registry.py`` write entries without the field.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from omiga.data.format import MultiAgentDataset  # noqa: E402
from omiga.datasets import registry as reg  # noqa: E402
from omiga.datasets.cards import write_card_text, write_index  # noqa: E402
from omiga.datasets.recipes import DEFAULT_ROLLOUT_ENVS  # noqa: E402
from omiga.errors import OmigaInputError  # noqa: E402

SEED = 0


def noise_free_rollout(task: str, policy_file: str, episodes: int, seed: int,
                       num_envs: int = DEFAULT_ROLLOUT_ENVS) -> MultiAgentDataset:
    """``episodes`` episodes of ``policy_file`` (relative to the registry's checkpoint folder; the game's: a strategy)
    without its noise on ``task`` (the module docstring says how); ``num_envs`` environment copies on MaMuJoCo."""
    from omiga.behaviour.smax_mappo import SMAX_TASK_PREFIX
    from omiga.envs.polygame import TASK_PREFIX as POLYGAME_PREFIX

    if task.startswith(POLYGAME_PREFIX):   # a scripted strategy of the game, not a file
        from omiga.datasets.recipes import polygame_rollout

        return polygame_rollout(task[len(POLYGAME_PREFIX):], [(policy_file, 1.0)], episodes, seed, noise=0.0)
    path = reg.CHECKPOINT_ROOT / policy_file
    if task.startswith(SMAX_TASK_PREFIX):
        from omiga.behaviour.smax_mappo import load_smax_policy, smax_map_of
        from omiga.datasets.recipes import smax_rollout

        return smax_rollout(smax_map_of(task), load_smax_policy(path), episodes, seed, greedy=True)
    from omiga.behaviour.common import load_policy
    from omiga.datasets.recipes import rollout

    # no transition budget: the episode count ends the rollout
    return rollout(task, load_policy(path), 10**12, seed, num_envs=num_envs, episodes=episodes,
                   episode_order="round-robin", random_action_prob=0.0)


def policy_return(task: str, policy_file: str, episodes: int, seed: int) -> dict[str, Any]:
    """One ``behaviour_policies`` item: the policy's noise-free return over ``episodes`` episodes."""
    data = noise_free_rollout(task, policy_file, episodes, seed)
    stats = data.return_stats()
    item: dict[str, Any] = {"policy": policy_file, "episodes": data.num_episodes, "seed": seed,
                            "mean": stats["mean"], "std": stats["std"]}
    if "episode_won" in data.metadata.extra:
        won = data.metadata.extra["episode_won"]
        item["win_rate"] = sum(won) / len(won)
    return item


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", metavar="NAME", help="registry names (default: every entry without the field)")
    ap.add_argument("--force", action="store_true", help="measure entries that have the field again")
    ap.add_argument("--episodes", type=int, default=reg.MIN_POLICY_EPISODES,
                    help=f"episodes per policy (at least {reg.MIN_POLICY_EPISODES}; default {reg.MIN_POLICY_EPISODES})")
    ap.add_argument("--seed", type=int, default=SEED, help=f"first environment seed (>= 0; default {SEED})")
    args = ap.parse_args(argv)
    try:
        return measure(args.names, args.force, args.episodes, args.seed)
    except OmigaInputError as error:
        print(f"omiga: error: {error}", file=sys.stderr)
        return 2


def measure(names: list[str], force: bool, episodes: int, seed: int) -> int:
    """Measure and record the datasets ``names`` (empty: every entry without the field); see the module docstring."""
    if episodes < reg.MIN_POLICY_EPISODES:
        raise OmigaInputError("--episodes", f"must be >= {reg.MIN_POLICY_EPISODES}, got {episodes}")
    if seed < 0:
        raise OmigaInputError("--seed", f"must be >= 0, got {seed}")
    registry = read_registry()
    unknown = [n for n in names if n not in registry["datasets"]]
    if unknown:
        raise OmigaInputError(unknown[0], f"unknown dataset (known: {', '.join(reg.dataset_names(registry))})")
    measured: dict[tuple[str, str], dict[str, Any]] = {}   # (task, policy file) -> item, rolled out once
    for name in names or reg.dataset_names(registry):
        if reg.BEHAVIOUR_POLICIES in registry["datasets"][name] and not force:
            write_card(name, registry)   # the card follows the generator even where nothing is measured
            continue
        task = registry["datasets"][name]["task"]
        items = []
        for policy_file in reg.recipe_policy_files(name, registry):
            if (task, policy_file) not in measured:
                start = time.time()
                measured[task, policy_file] = item = policy_return(task, policy_file, episodes, seed)
                wins = f", {100 * item['win_rate']:.0f}% won" if "win_rate" in item else ""
                print(f"{task} {policy_file}: {item['mean']:.2f} ± {item['std']:.2f}{wins} "
                      f"({item['episodes']} episodes, {time.time() - start:.0f} s)", flush=True)
            items.append(measured[task, policy_file])
        problem = reg.behaviour_policies_problem(items)
        if problem:
            raise OmigaInputError(name, f"{reg.BEHAVIOUR_POLICIES}: {problem}")
        # others may have written entries meanwhile: re-read before writing, change only this field
        current = read_registry()
        current["datasets"][name][reg.BEHAVIOUR_POLICIES] = items
        reg.save_registry(current)
        write_card(name, current)
        print(f"{name}: recorded {len(items)} behaviour polic{'y' if len(items) == 1 else 'ies'}", flush=True)
    write_index(read_registry())
    return 0


def read_registry() -> dict[str, Any]:
    """The registry file as it is now (``load_registry`` caches it by modification time, which two writes in the
    same clock tick share)."""
    return json.loads(reg.REGISTRY_FILE.read_text())


def write_card(name: str, registry: dict[str, Any]) -> None:
    """Rewrite a dataset's card from its entry (entries without a card are left alone)."""
    entry = registry["datasets"][name]
    if "card" in entry:
        write_card_text(name, entry, registry["tasks"][entry["task"]])


if __name__ == "__main__":
    sys.exit(main())
