"""Generate the datasets with headroom (issue 55 item 3 b, c) of MaMuJoCo tasks: registry entries, builds, cards.

    python scripts/behaviour/make_headroom.py TASK ... [--kinds eps ou] [--sizes lite full] [--force]
                                              [--no-build] [--records results/records]

Both kinds play the task's expert policy (the one its ``omiga/registry/checkpoints/<task>/selection.json`` names)
without its own noise, each agent taking the Gaussian policy's mean action:

* ``<task>-expert-eps<P>[-lite]`` (D4RL's noisy style, a per-step mixture): each agent's action is replaced with
  probability P% (each of the task's :data:`RANDOM_ACTION_PROB`) by a uniform random one (recipe field
  ``random_action_prob``);
* ``<task>-expert-ou[-lite]`` (noise correlated in time): Ornstein-Uhlenbeck noise of the task's level in
  :data:`OU_NOISE` is added to every action entry, then clipped (recipe field ``noise``).

Sizes are make_registry.py's (1M and 100k transitions, whole episodes); seeds are :data:`SEEDS`, the lite one 100
above the full one; episodes are kept round-robin. A named entry is built and recorded (checksum, fingerprint, size,
return statistics, as make_registry.py records them) unless the registry already holds it with the same recipe
(``--force`` rebuilds it; ``--no-build`` builds nothing). Then every headroom entry of the tasks gets, as
``benchmark``, the final returns of the ``headroom`` suite's reduced-protocol cells on its lite size, from the run
records under ``--records`` of that very build (its checksum), and its card and the cards' index are rewritten.

The registry is re-read right before each write and only this script's entries are replaced (other generators write
theirs meanwhile). New entries lack ``behaviour_policies``: run ``scripts/behaviour/policy_returns.py NAME ...`` on
them, and ``omiga bench headroom --algos bc`` for the acceptance, then this script with ``--no-build``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from make_registry import SIZES, behaviour_of, measurements, read_registry  # noqa: E402

from omiga.data.format import load_dataset  # noqa: E402
from omiga.datasets import registry as reg  # noqa: E402
from omiga.datasets.cards import write_card_text, write_card, write_index  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
KINDS = ("eps", "ou")
SEEDS = {"eps": 51, "ou": 61}
"""Each kind's rollout seed at full size; the lite size's is 100 above it (make_registry.py's rule)."""
RANDOM_ACTION_PROB = {"hopper-3x1": (0.5, 0.7), "halfcheetah-6x1": (0.5, 0.7), "ant-2x4": (0.7,)}
"""Each task's probabilities of a uniform random action: D4RL's 0.5, and 0.7 where BC is not far enough below the
expert at 0.5. A Gaussian BC learns the data's mean action, (1 - p) times the expert's, and Ant's expert, acting well
inside the action box, still walks with half its actions: at 0.5 (data 98) BC returned 2538 after 50k steps, 89% of
the expert's 2852; at 0.7 (data -14) 1225 and at 0.8 (data -32) 1110 after 20k steps (3 seeds, 16 episodes). A
Laplace BC (the default since) learns the data's median action, which is the expert's wherever more than half the
actions are: on hopper-3x1-expert-eps50-lite and halfcheetah-6x1-expert-eps50-lite it returned 95% and 81% of the
expert (their cards), so Hopper and HalfCheetah have 0.7 too."""
OU_NOISE = {"hopper-3x1": {"theta": 0.05, "sigma": 0.15}, "halfcheetah-6x1": {"theta": 0.05, "sigma": 0.3},
            "ant-2x4": {"theta": 0.05, "sigma": 0.1}}
"""Each task's OU level. theta 0.05 (a correlation of 0.95 from one step to the next, about 20 steps of memory): at
the same data return, noise this persistent leaves BC further below the expert than DDPG's theta 0.15 does (100k
transitions, BC 20k steps x 3 seeds, 16 episodes: HalfCheetah data 131 and BC 1702 at theta 0.15 / sigma 0.5, data 72
and BC 314 at 0.05 / 0.35; Ant data 1175 at 0.15 / 0.15 with BC 2226 after 50k steps, 78% of the expert's 2852, data
1048 and BC 1832 at 0.05 / 0.1). sigma, per task, leaves the data well below the expert's noise-free return and BC at
least 20% below it in those probes: Hopper data 1483, BC 1616 against 3373 (sigma 0.2: 1152, 829); HalfCheetah data
342, BC 690 against 2775 (0.25: 622, 1843); Ant data 1048, BC 1832 against 2852."""

SUITE, PROTOCOL = "headroom", "reduced"


def qualities(task: str, kinds: tuple[str, ...] = KINDS) -> tuple[str, ...]:
    """The task's headroom qualities of ``kinds``: ``expert-eps<P>`` per random-action probability, ``expert-ou``."""
    return (*(f"expert-eps{round(100 * p)}" for p in RANDOM_ACTION_PROB[task] if "eps" in kinds),
            *(("expert-ou",) if "ou" in kinds else ()))


def random_action_prob(quality: str) -> float | None:
    """P / 100 of an ``expert-eps<P>`` quality (None for ``expert-ou``)."""
    return int(quality.removeprefix("expert-eps")) / 100 if quality.startswith("expert-eps") else None


def dataset_name(task: str, quality: str, size: str) -> str:
    return f"{task}-{quality}" + ("-lite" if size == "lite" else "")


def recipe_of(task: str, quality: str, size: str, expert_policy: str) -> dict[str, Any]:
    prob = random_action_prob(quality)
    recipe: dict[str, Any] = {"kind": "rollout", "policy": expert_policy, "transitions": SIZES[size],
                              "seed": SEEDS["ou" if prob is None else "eps"] + (100 if size == "lite" else 0),
                              "episode_order": "round-robin"}
    if prob is not None:
        recipe["random_action_prob"] = prob
    else:
        recipe["noise"] = {"kind": "ou", **OU_NOISE[task]}
    return recipe


def source_of(task: str, quality: str, trainer: str) -> str:
    prob = random_action_prob(quality)
    if prob is not None:
        return (f"{trainer} expert policy of {task}, noise-free, each agent's action replaced with probability "
                f"{prob} by a uniform random action")
    noise = OU_NOISE[task]
    return (f"{trainer} expert policy of {task}, noise-free, plus Ornstein-Uhlenbeck noise (theta {noise['theta']}, "
            f"sigma {noise['sigma']}) on every action entry, clipped")


def write_entries(entries: dict[str, dict[str, Any]]) -> None:
    """Replace ``entries`` in the registry as it is on disk now, keeping every other entry as it is."""
    current = read_registry()
    current["datasets"].update(entries)
    reg.save_registry(current)


def build(name: str, entry: dict[str, Any], previous: dict[str, Any] | None) -> tuple[dict[str, Any], np.ndarray]:
    """Build ``entry`` (its recipe) and return it with what the build measured, and the episode returns. A behaviour
    policy's noise-free return belongs to the policy, not the build: an earlier entry's is kept if its policies are
    this one's."""
    registry = read_registry()
    registry["datasets"][name] = entry
    start = time.time()
    path = reg.build_dataset(name, force=True, verify=False, registry=registry)
    seconds = time.time() - start
    data = load_dataset(path)
    entry = {**entry, **measurements(data, path, seconds)}
    if previous and previous.get("recipe", {}).get("policy") == entry["recipe"]["policy"] \
            and reg.BEHAVIOUR_POLICIES in previous:
        entry[reg.BEHAVIOUR_POLICIES] = previous[reg.BEHAVIOUR_POLICIES]
    print(f"{name}: {data.num_transitions} transitions, {data.num_episodes} episodes, return "
          f"{entry['returns']['mean']:.1f} ± {entry['returns']['std']:.1f}, {seconds:.0f} s, {entry['checksum'][:12]}",
          flush=True)
    return entry, data.episode_returns()


def benchmark(dataset: str, checksum: str, records_dir: Path) -> dict[str, Any] | None:
    """The headroom suite's final returns per cell on ``dataset``, in the suite's order, from the records of the build
    of that ``checksum`` (None: none yet)."""
    from omiga.bench.records import load_records
    from omiga.bench.statistics import mean_std
    from omiga.bench.suites import get_suite

    folder = records_dir / SUITE / PROTOCOL / dataset
    records = [r for r in load_records([folder]) if r["dataset_checksum"] == checksum] if folder.is_dir() else []
    cells = []
    for cell in (c for group in get_suite(SUITE).groups[PROTOCOL] for c in group.cells() if c.dataset == dataset):
        runs = sorted((r for r in records if r["cell"] == cell.slug), key=lambda r: r["seed"])
        if not runs:
            continue
        returns = [float(r["final"]["return_mean"]) for r in runs]
        mean, std = mean_std(np.asarray(returns))
        cells.append({"label": cell.label, "algo": cell.algo, "steps": int(runs[0]["final"]["step"]),
                      "eval_episodes": int(runs[0]["train_config"]["eval_episodes"]),
                      "seeds": [int(r["seed"]) for r in runs], "returns": returns, "mean": mean, "std": std})
    return {"suite": SUITE, "protocol": PROTOCOL, "dataset": dataset, "cells": cells} if cells else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tasks", nargs="+", choices=sorted(OU_NOISE), metavar="TASK")
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--sizes", nargs="+", default=["lite", "full"], choices=list(SIZES))
    ap.add_argument("--force", action="store_true", help="rebuild entries whose recipe is already the registry's")
    ap.add_argument("--no-build", action="store_true", help="only record the benchmarks and rewrite the cards")
    ap.add_argument("--records", type=Path, default=REPO / "results" / "records", help="run records' folder")
    args = ap.parse_args(argv)
    returns: dict[str, np.ndarray] = {}
    for task in args.tasks:
        selection = json.loads((reg.CHECKPOINT_ROOT / task / "selection.json").read_text())
        for quality in qualities(task, tuple(args.kinds)):
            for size in args.sizes:
                name = dataset_name(task, quality, size)
                entry = {"task": task, "quality": quality, "size": size, "checksum": None,
                         "recipe": recipe_of(task, quality, size, selection["expert"]["policy"]),
                         "source": source_of(task, quality, selection["trainer"]),
                         "behaviour": behaviour_of("expert", selection), "target_return": None,
                         "card": f"docs/datasets/{name}.md"}
                previous = read_registry()["datasets"].get(name)
                if args.no_build or (previous and previous["recipe"] == entry["recipe"] and not args.force):
                    continue
                entry, returns[name] = build(name, entry, previous)
                write_entries({name: entry})
    registry = read_registry()
    changed = {}
    for name, entry in registry["datasets"].items():
        if entry["task"] not in args.tasks or entry["quality"] not in qualities(entry["task"]):
            continue
        lite = name if entry["size"] == "lite" else f"{name}-lite"
        lite_checksum = registry["datasets"].get(lite, {}).get("checksum")
        measured = benchmark(lite, lite_checksum, args.records) if lite_checksum else None
        entry = {k: v for k, v in entry.items() if k != "benchmark"}
        if measured is not None:
            entry["benchmark"] = measured
            bc = ", ".join(f"{c['label']} {c['mean']:.1f} ± {c['std']:.1f}" for c in measured["cells"])
            print(f"{name}: {bc} (on {lite})", flush=True)
        changed[name] = entry
    write_entries(changed)
    registry = read_registry()
    for name in changed:
        entry, refs = registry["datasets"][name], registry["tasks"][registry["datasets"][name]["task"]]
        if name in returns:
            write_card(name, entry, refs, returns[name])
        else:
            write_card_text(name, entry, refs)
    write_index(registry)
    return 0


if __name__ == "__main__":
    sys.exit(main())
