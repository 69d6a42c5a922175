"""Build the diagnostic game's datasets and write their registry entries, their cards and the cards' index.

    python scripts/behaviour/make_polygame_registry.py [--records results/records]

For each scenario of :data:`SCENARIOS` (``omiga.envs.polygame``):

1. the task's normalisation references: uniform random actions over ``RANDOM_EPISODES`` episodes (measured), and the
   game's known optimum, checked by playing peak A's strategy without noise through the environment;
2. per size (:data:`SIZES`), the dataset ``polygame-<scenario>-mixed[-lite]`` of the recipe :data:`MIXTURE`,
   built, with its checksum, fingerprint, size, return statistics, the per-round mean actions over all its episodes
   and over the top 10% by return (what BC and bc-top10 converge to), and the noise-free return of each strategy of its recipe (``policy_returns.policy_return``, as every other
   entry's ``behaviour_policies``);
3. the final returns of the ``diagnostic`` suite's run records of the dataset (``--records``), per cell in the
   suite's order, where there are any; records of another build of the dataset (another checksum) are left out.

Only the game's entries and tasks are written, into the registry as it is on disk at that moment (atomically; an
earlier game entry this run does not make is removed with its card); then the cards and the index. The builds are
deterministic, so a rerun after ``omiga bench diagnostic`` changes only the cards' measured results.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from policy_returns import SEED as POLICY_SEED, policy_return  # noqa: E402

from omiga.data.format import load_dataset  # noqa: E402
from omiga.datasets import registry as reg  # noqa: E402
from omiga.datasets.cards import CARDS_DIR, histogram_name, write_card, write_index  # noqa: E402
from omiga.datasets.recipes import polygame_rollout  # noqa: E402
from omiga.datasets.verification import fingerprint  # noqa: E402
from omiga.envs.polygame import ENV, TASK_PREFIX, game_of  # noqa: E402

SCENARIOS = ("twopeaks", "twopeaks-h10")
MIXTURE = (("coordinated-a", 0.3), ("coordinated-b", 0.3), ("miscoordinated-ab", 0.1), ("miscoordinated-ba", 0.1),
           (None, 0.2))
"""The behaviour: both coordinated modes equally often (so every agent's mean action is 0 in expectation, which scores
0), both miscoordinations, and uniform random actions; drawn afresh at every step."""
NOISE = 0.1
SIZES = {"full": (10_000, 0), "lite": (1_000, 100)}
"""Episodes and recipe seed per size."""
QUALITY = "mixed"
RANDOM_EPISODES, RANDOM_SEED = 10_000, 7
SUITE, PROTOCOL = "diagnostic", "reduced"


def dataset_name(scenario: str, size: str) -> str:
    return f"{TASK_PREFIX}{scenario}-{QUALITY}" + ("-lite" if size == "lite" else "")


def task_refs(scenario: str) -> dict[str, Any]:
    game, task = game_of(scenario), TASK_PREFIX + scenario
    random = polygame_rollout(scenario, [(None, 1.0)], RANDOM_EPISODES, RANDOM_SEED, noise=0.0).episode_returns()
    played = policy_return(task, "coordinated-a", reg.MIN_POLICY_EPISODES, POLICY_SEED)
    if abs(played["mean"] - game.optimum_return) > 1e-6 or played["std"] > 1e-6:
        raise SystemExit(f"{task}: peak A's strategy returns {played['mean']}, not the optimum {game.optimum_return}")
    return {"task": task, "env": ENV, "scenario": scenario, "num_agents": game.num_agents,
            "action_dim": game.action_dim, "episode_limit": game.horizon,
            "random_return": {"mean": float(random.mean()), "std": float(random.std()), "episodes": len(random),
                              "seed": RANDOM_SEED},
            "expert_return": {"mean": game.optimum_return, "std": 0.0, "episodes": played["episodes"],
                              "source": "the known optimum: every agent at peak A's centre in every round"}}


def benchmark(name: str, checksum: str, records_dir: Path) -> dict[str, Any] | None:
    """The suite's final returns on dataset ``name`` per cell, in the suite's order, from records of this build."""
    from omiga.bench.records import load_records
    from omiga.bench.suites import get_suite

    folder = records_dir / SUITE / PROTOCOL / name
    records = [r for r in load_records(sorted(folder.rglob("seed*.json")))
               if r.get("dataset_checksum") == checksum] if folder.is_dir() else []
    cells = []
    # the groups' cells, not Suite.cells, which checks the datasets are registered: on a first run they are not yet
    for cell in (c for group in get_suite(SUITE).groups[PROTOCOL] for c in group.cells() if c.dataset == name):
        runs = sorted((r for r in records if r["cell"] == cell.slug), key=lambda r: r["seed"])
        if runs:
            returns = [float(r["final"]["return_mean"]) for r in runs]
            cells.append({"label": cell.label, "algo": cell.algo, "steps": int(runs[0]["final"]["step"]),
                          "seeds": [int(r["seed"]) for r in runs], "returns": returns,
                          "mean": float(np.mean(returns)),
                          "std": float(np.std(returns, ddof=1)) if len(returns) > 1 else 0.0})
    return {"suite": SUITE, "protocol": PROTOCOL, "cells": cells} if cells else None


def round_means(data) -> list:
    """[H][N][A]: the mean action of each agent in each round, over the dataset's episodes."""
    H = int(data.episode_lengths[0])
    return data.actions.astype(np.float64).reshape(-1, H, *data.actions.shape[1:]).mean(axis=0).tolist()


def mean_actions(data) -> dict[str, list]:
    """What a cloner that fits each round's mean converges to: the per-round mean actions over every episode (BC) and
    over the top 10% of episodes by return that bc-top10 trains on (``omiga.train.sampler.top_return_episodes``)."""
    from omiga.train.sampler import top_return_episodes

    return {"bc": round_means(data), "bc-top10": round_means(top_return_episodes(data, 0.1))}


def build_entry(scenario: str, size: str, registry: dict[str, Any], records_dir: Path) -> tuple[dict[str, Any], np.ndarray]:
    episodes, seed = SIZES[size]
    task, name = TASK_PREFIX + scenario, dataset_name(scenario, size)
    recipe = {"kind": "polygame-rollout", "episodes": episodes, "seed": seed, "noise_std": NOISE,
              "policies": [{"policy": policy, "fraction": fraction} for policy, fraction in MIXTURE]}
    entry: dict[str, Any] = {"task": task, "quality": QUALITY, "size": size, "recipe": recipe, "checksum": None,
                             "source": f"scripted joint strategies of the diagnostic game {scenario} "
                                       "(omiga scripts/behaviour/make_polygame_registry.py)",
                             "behaviour": {"trainer": "scripted"}, "card": f"docs/datasets/{name}.md"}
    registry["datasets"][name] = entry
    start = time.time()
    path = reg.build_dataset(name, force=True, verify=False, quiet=True, registry=registry)
    data = load_dataset(path)
    entry.update(checksum=data.checksum(), transitions=data.num_transitions, episodes=data.num_episodes,
                 returns=data.return_stats(), terminals=int(data.terminal.sum()), truncations=int(data.truncated.sum()),
                 build_seconds=round(time.time() - start, 1), file_mb=round(path.stat().st_size / 2**20, 1),
                 fingerprint=fingerprint(data), mean_actions=mean_actions(data))
    entry[reg.BEHAVIOUR_POLICIES] = [policy_return(task, policy, reg.MIN_POLICY_EPISODES, POLICY_SEED)
                                     for policy in reg.recipe_policy_files(name, registry)]
    measured = benchmark(name, entry["checksum"], records_dir)
    if measured is not None:
        entry["benchmark"] = measured
    return entry, data.episode_returns()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--records", type=Path, default=REPO / "results" / "records",
                    help="folder of run records (default results/records)")
    args = ap.parse_args(argv)
    registry = json.loads(reg.REGISTRY_FILE.read_text())
    tasks, built = {}, {}
    for scenario in SCENARIOS:
        tasks[TASK_PREFIX + scenario] = registry["tasks"][TASK_PREFIX + scenario] = task_refs(scenario)
        for size in SIZES:
            name = dataset_name(scenario, size)
            built[name] = build_entry(scenario, size, registry, args.records)
            entry = built[name][0]
            cells = "; ".join(f"{c['label']} {c['mean']:.3f}" for c in entry.get("benchmark", {}).get("cells", []))
            print(f"{name}: {entry['episodes']} episodes, return {entry['returns']['mean']:.3f} ± "
                  f"{entry['returns']['std']:.3f}, {entry['checksum'][:12]}" + (f"; {cells}" if cells else ""), flush=True)
    current = json.loads(reg.REGISTRY_FILE.read_text())   # keep what other processes wrote meanwhile
    stale = [n for n, e in current["datasets"].items() if e["task"].startswith(TASK_PREFIX) and n not in built]
    for name in stale:
        del current["datasets"][name]
        for path in (CARDS_DIR / f"{name}.md", CARDS_DIR / histogram_name(name)):
            path.unlink(missing_ok=True)
    current["tasks"].update(tasks)
    current["datasets"].update({name: entry for name, (entry, _) in built.items()})
    reg.save_registry(current)
    for name, (entry, returns) in built.items():
        write_card(name, entry, tasks[entry["task"]], returns)
    write_index(current)
    if stale:
        print(f"removed the earlier datasets {', '.join(stale)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
