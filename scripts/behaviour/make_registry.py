"""Generate the registry entries, dataset cards and histograms of one task from measured results.

    python scripts/behaviour/make_registry.py hopper-3x1 [--sizes lite full] [--qualities expert medium ...]

Reads omiga/registry/checkpoints/<task>/selection.json (written by select_checkpoints.py), writes the
recipes into omiga/registry/datasets.json, builds every dataset (into $OMIGA_DATA_DIR), and records what
the build measured: checksum, transitions, episodes, return statistics, build time. Then it measures the
task's random-policy return, takes the expert dataset's mean return as the expert reference, and writes
docs/datasets/<name>.md + <name>_returns.png for every dataset of the task and docs/datasets/README.md.
Nothing in the registry or the cards is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from omiga.behaviour.common import parse_task  # noqa: E402
from omiga.datasets import registry as reg  # noqa: E402
from omiga.datasets.cards import write_card, write_index  # noqa: E402
from omiga.data.format import MultiAgentDataset, load_dataset  # noqa: E402
from omiga.datasets.recipes import rollout  # noqa: E402
from omiga.datasets.verification import fingerprint  # noqa: E402

# The paper's dataset return levels (issue 3) that the recipes aim at; shown on the cards next to what we reach.
TARGETS = {
    "ant-2x4": {"expert": 2055, "medium": 1419, "medium-replay": 1030, "medium-expert": 1737},
    "hopper-3x1": {"expert": 2452, "medium": 724, "medium-replay": 746, "medium-expert": 1191},
    "halfcheetah-6x1": {"expert": 2785, "medium": 1426, "medium-replay": 656, "medium-expert": 2105},
}
SIZES = {"full": 1_000_000, "lite": 100_000}
SEEDS = {"expert": 1, "medium": 2, "medium-replay": 3}
QUALITIES = ("expert", "medium", "medium-replay", "medium-expert")


def recipes_for(task: str, selection: dict, size: str, episode_order: str) -> dict[str, dict]:
    n = SIZES[size]
    suffix = "-lite" if size == "lite" else ""
    seed_offset = 100 if size == "lite" else 0
    mr_n = n  # same size as the other qualities; the policies keep the proportions training collected them in
    # "finish" is the default of a recipe without the key (the first Ant, expert and HalfCheetah builds)
    order = {} if episode_order == "finish" else {"episode_order": episode_order}
    return {
        "expert": {"kind": "rollout", "policy": selection["expert"]["policy"], "transitions": n,
                   "seed": SEEDS["expert"] + seed_offset, **order},
        "medium": {"kind": "rollout", "policy": selection["medium"]["policy"], "transitions": n,
                   "seed": SEEDS["medium"] + seed_offset, **order},
        "medium-replay": {"kind": "replay", "transitions": mr_n, "seed": SEEDS["medium-replay"] + seed_offset,
                          "policies": [{"policy": r["policy"], "fraction": r["fraction"]} for r in selection["replay"]], **order},
        "medium-expert": {"kind": "concat", "parts": [f"{task}-medium{suffix}", f"{task}-expert{suffix}"]},
    }


def run_description(selection: dict, expert: bool) -> str:
    """The run a policy came from (its folder name) and the config changes made during it."""
    record = selection["expert"] if expert else selection
    text = Path(record.get("run", selection["run"])).name
    changes = [f"at step {c['step']}: " + ", ".join(f"{k} {old} -> {new}" for k, (old, new) in c["changed"].items())
               for c in record.get("training_changes", [])]
    return text + (f" ({'; '.join(changes)})" if changes else "")


def behaviour_of(quality: str, selection: dict) -> dict:
    t = selection["trainer"]
    e, m = selection["expert"]["step"], selection["medium"]["step"]
    expert_run, medium_run = run_description(selection, expert=True), run_description(selection, expert=False)
    if quality == "expert":
        return {"trainer": t, "env_steps": e, "policies": [selection["expert"]["policy"]], "runs": [expert_run]}
    if quality == "medium":
        return {"trainer": t, "env_steps": m, "policies": [selection["medium"]["policy"]], "runs": [medium_run]}
    if quality == "medium-replay":
        return {"trainer": t, "env_steps": f"0-{m}", "policies": [r["policy"] for r in selection["replay"]], "runs": [medium_run]}
    return {"trainer": t, "env_steps": f"{m} + {e}", "policies": [selection["medium"]["policy"], selection["expert"]["policy"]],
            "runs": list(dict.fromkeys([medium_run, expert_run]))}


def measurements(d: MultiAgentDataset, path: Path, seconds: float) -> dict:
    """What a build measured, for its registry entry: checksum, fingerprint, size, episode ends, return statistics."""
    return dict(checksum=d.checksum(), transitions=d.num_transitions, episodes=d.num_episodes, returns=d.return_stats(),
                terminals=int(d.terminal.sum()), truncations=int(d.truncated.sum()), build_seconds=round(seconds, 1),
                file_mb=round(path.stat().st_size / 2**20, 1), fingerprint=fingerprint(d))


def read_registry() -> dict:
    return json.loads(reg.REGISTRY_FILE.read_text()) if reg.REGISTRY_FILE.exists() else {"version": 1, "tasks": {}, "datasets": {}}


def save_merged(registry: dict, task: str, names: list[str]) -> None:
    """Write the entries ``names`` (and the task's references) into the registry file, keeping every other
    entry as it is now on disk (several tasks or qualities may be generated at the same time)."""
    current = read_registry()
    current["datasets"].update({k: registry["datasets"][k] for k in names})
    if task in registry["tasks"]:
        current["tasks"][task] = registry["tasks"][task]
    reg.save_registry(current)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("task")
    ap.add_argument("--sizes", nargs="+", default=["lite", "full"], choices=list(SIZES))
    ap.add_argument("--qualities", nargs="+", default=list(QUALITIES), choices=list(QUALITIES))
    ap.add_argument("--random-episodes", type=int, default=50)
    ap.add_argument("--episode-order", choices=("round-robin", "finish"), default="round-robin",
                    help="which finished episodes of the parallel env copies a rollout keeps (omiga.datasets.recipes)")
    ap.add_argument("--no-cards", action="store_true",
                    help="only build and record (for builds run side by side; run --cards-only once at the end)")
    ap.add_argument("--cards-only", action="store_true",
                    help="only measure the references and rewrite the task's cards and the index from the registry "
                         "and the cached datasets")
    args = ap.parse_args()
    task = args.task
    scenario, conf = parse_task(task)
    selection = json.loads((reg.CHECKPOINT_ROOT / task / "selection.json").read_text())
    registry = read_registry()
    built: dict[str, object] = {}
    done: list[str] = []
    for size in ([] if args.cards_only else args.sizes):
        recipes = recipes_for(task, selection, size, args.episode_order)
        for quality in args.qualities:
            name = f"{task}-{quality}" + ("-lite" if size == "lite" else "")
            entry = {"task": task, "quality": quality, "size": size, "recipe": recipes[quality], "checksum": None,
                     "source": f"{selection['trainer']} behaviour policies of {task} (omiga scripts/behaviour)",
                     "behaviour": behaviour_of(quality, selection), "target_return": TARGETS.get(task, {}).get(quality),
                     "card": f"docs/datasets/{name}.md"}
            if quality == "medium-expert":  # parts may have been built by another process
                registry = read_registry()
            registry["datasets"][name] = entry
            start = time.time()
            path = reg.build_dataset(name, force=True, verify=False, registry=registry)
            seconds = time.time() - start
            if quality == "medium-expert":  # its parts were built before; count their time as well
                seconds += sum(registry["datasets"][p]["build_seconds"] for p in entry["recipe"]["parts"])
            d = load_dataset(path)
            entry.update(measurements(d, path, seconds))
            built[name] = d.episode_returns()
            print(f"{name}: {d.num_transitions} transitions, {d.num_episodes} episodes, return {entry['returns']['mean']:.1f} "
                  f"± {entry['returns']['std']:.1f}, {seconds:.0f} s, {entry['checksum'][:12]}", flush=True)
            done.append(name)
            save_merged(registry, task, done)
    if args.no_cards:
        return
    registry = read_registry()
    # normalisation references, measured in this environment
    rand = rollout(task, None, 10**9, seed=7, episodes=args.random_episodes).episode_returns()
    expert_name = f"{task}-expert" if f"{task}-expert" in registry["datasets"] else f"{task}-expert-lite"
    expert = registry["datasets"][expert_name]
    from omiga.envs.mamujoco import mamujoco_spec

    spec = mamujoco_spec(scenario, conf)
    registry["tasks"][task] = {
        "task": task, "scenario": scenario, "agent_conf": conf, "num_agents": spec.num_agents, "episode_limit": spec.episode_limit,
        "random_return": {"mean": float(rand.mean()), "std": float(rand.std()), "episodes": int(len(rand)), "seed": 7},
        "expert_return": {"mean": expert["returns"]["mean"], "std": expert["returns"]["std"], "episodes": expert["episodes"],
                          "dataset": expert_name},
        "behaviour": {"trainer": selection["trainer"], "expert_step": selection["expert"]["step"],
                      "medium_step": selection["medium"]["step"]},
    }
    save_merged(registry, task, [])
    for name, entry in registry["datasets"].items():
        if entry["task"] != task:
            continue
        if entry["quality"] in QUALITIES:  # provenance follows the current selection (rebuilt or not)
            entry["behaviour"] = behaviour_of(entry["quality"], selection)
        returns = built.get(name)
        if returns is None:
            returns = load_dataset(reg.build_dataset(name, registry=registry)).episode_returns()
        write_card(name, entry, registry["tasks"][task], returns)
    save_merged(registry, task, [n for n, e in registry["datasets"].items() if e["task"] == task])
    write_index(read_registry())
    print(json.dumps(registry["tasks"][task], indent=1))


if __name__ == "__main__":
    main()
