"""Select a SMAX map's behaviour policies, build its datasets and write their registry entries and cards.

    python scripts/behaviour/make_smax_registry.py smax-6h_vs_8z --run runs/behaviour/smax-6h_vs_8z-ippo

1. Every policy file of the run (``omiga behaviour train --task smax-<map>``, MAPPO or, with the observation
   critic, IPPO) is rolled out for
   ``--select-episodes`` episodes (sampled actions, as the datasets are): mean return and win rate.
2. Per quality, the policy whose mean return lies in the quality's bin on SMAC's 20-point scale (poor < 10,
   medium 10 to 15, good >= 15) and is nearest the paper's dataset mean is chosen; a quality whose bin no
   policy reached gets no dataset, and ``selection.json`` says so. The chosen files are copied to
   ``omiga/registry/checkpoints/smax-<map>/<quality>.policy.msgpack``.
3. Datasets ``smax-<map>-<quality>`` (1000 episodes) and ``-lite`` (100) are built and recorded, plus the
   paper's mixed datasets (half of each of two qualities) on the maps that have them; then the cards. The
   map's earlier datasets, cards and policy files that this selection does not rebuild are removed, so the
   registry never names a dataset whose recipe's policy is gone.
4. The run's training record (``progress.csv``) is kept as ``checkpoints/smax-<map>/training.csv`` and
   drawn, with the chosen policies marked, as ``docs/datasets/smax-<map>_training.png``.
Nothing in the registry or the cards is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from omiga.behaviour.common import load_msgpack  # noqa: E402
from omiga.behaviour.smax_mappo import load_smax_policy, smax_map_of  # noqa: E402
from omiga.data.format import load_dataset  # noqa: E402
from omiga.datasets import registry as reg  # noqa: E402
from omiga.datasets.cards import write_card, write_index  # noqa: E402
from omiga.datasets.recipes import smax_rollout  # noqa: E402
from omiga.datasets.verification import fingerprint  # noqa: E402
from omiga.envs.smax import MAPS, smax_spec  # noqa: E402
from omiga.fileio import write_atomic  # noqa: E402

# The paper's SMAC dataset means (issue 8), keyed by the SMAC map each SMAX map is or stands for.
PAPER_MEANS = {"5m_vs_6m": {"good": 20.0, "medium": 11.0, "poor": 8.5},
               "6h_vs_8z": {"good": 17.8, "medium": 12.0, "poor": 9.1},
               "corridor": {"good": 19.9, "medium": 13.1, "poor": 4.9},
               "2c_vs_64zg": {"good": 19.9, "medium": 13.0, "poor": 8.9}}
BINS = {"poor": (float("-inf"), 10.0), "medium": (10.0, 15.0), "good": (15.0, float("inf"))}
MIXED_ON = ("6h_vs_8z", "corridor")                       # the SMAC maps the paper has mixed datasets for
MIXES = (("good", "poor"), ("good", "medium"), ("medium", "poor"))
SIZES = {"full": 1000, "lite": 100}
SEEDS = {"good": 1, "medium": 2, "poor": 3}


def evaluate_policies(map_name: str, paths: list[Path], episodes: int) -> list[dict]:
    rows = []
    for path in paths:
        policy = load_smax_policy(path)
        data = smax_rollout(map_name, policy, episodes, seed=9)
        won = data.metadata.extra["episode_won"]
        rows.append({"file": path.name, "step": policy.header["env_steps"], "return_mean": float(data.episode_returns().mean()),
                     "win_rate": sum(won) / len(won)})
        print(f"  {path.name}: return {rows[-1]['return_mean']:.2f}, win rate {100 * rows[-1]['win_rate']:.0f}%", flush=True)
    return rows


def choose(rows: list[dict], means: dict[str, float]) -> dict[str, dict | None]:
    chosen = {}
    for quality, (low, high) in BINS.items():
        inside = [r for r in rows if low <= r["return_mean"] < high]
        chosen[quality] = min(inside, key=lambda r: (abs(r["return_mean"] - means[quality]), r["step"])) if inside else None
    return chosen


def training_curve(task: str, csv_path: Path, chosen: dict[str, dict | None], png: Path, trainer: str = "MAPPO") -> None:
    """Return and win rate of the episodes finished in each update, against environment steps."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in csv.DictReader(csv_path.open()) if r["return_mean"] not in ("", "nan")]
    steps = [int(r["env_steps"]) / 1e6 for r in rows]
    fig, (ax_r, ax_w) = plt.subplots(1, 2, figsize=(8.0, 2.8), dpi=72)
    ax_r.plot(steps, [float(r["return_mean"]) for r in rows], color="#4477aa")
    ax_w.plot(steps, [100 * float(r["win_rate"]) for r in rows], color="#228833")
    for quality, row in chosen.items():
        if row is not None:
            for ax in (ax_r, ax_w):
                ax.axvline(row["step"] / 1e6, color="#aa3377", lw=0.8, ls="--")
            ax_r.annotate(quality, (row["step"] / 1e6, ax_r.get_ylim()[1]), fontsize=7, rotation=90, va="top")
    ax_r.set(xlabel="env steps (M)", ylabel="return (last 10 updates)", title=f"{task}: {trainer} training")
    ax_w.set(xlabel="env steps (M)", ylabel="win rate % (last 10 updates)")
    fig.tight_layout()
    fig.savefig(png, metadata={"Software": None})
    plt.close(fig)


def trainer_of(config: dict) -> str:
    """'ippo' where the run's critic saw each agent's own view, else 'mappo' (the centralised critic)."""
    return "ippo" if config.get("critic_input") == "observation" else "mappo"


def remove_stale(registry: dict, task: str, kept: list[str], target_dir: Path, qualities: list[str]) -> list[str]:
    """Drop the task's registry entries not in ``kept`` (their cards and histograms too) and the policy files
    of qualities not reached; returns the names removed."""
    stale = [n for n, e in registry["datasets"].items() if e["task"] == task and n not in kept]
    for name in stale:
        del registry["datasets"][name]
        for suffix in (".md", "_returns.png"):
            (REPO / "docs" / "datasets" / f"{name}{suffix}").unlink(missing_ok=True)
    for path in target_dir.glob("*.policy.msgpack"):
        if path.name.split(".")[0] not in qualities:
            path.unlink()
    return stale


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task", help="smax-<map>")
    origin = ap.add_mutually_exclusive_group(required=True)
    origin.add_argument("--run", type=Path, help="the behaviour run folder (omiga behaviour train --out) to select from")
    origin.add_argument("--rescore", action="store_true",
                        help="select again among the map's committed policy files (after a change of the reward), "
                             "keeping the record of the run they came from")
    ap.add_argument("--select-episodes", type=int, default=64, help="episodes per policy for the selection (>= 1)")
    ap.add_argument("--random-episodes", type=int, default=200, help="episodes of the random-policy reference (>= 1)")
    args = ap.parse_args()
    task, map_name = args.task, smax_map_of(args.task)
    smax_map = MAPS[map_name]
    means = PAPER_MEANS[smax_map.smac_map]
    target_dir = reg.CHECKPOINT_ROOT / task
    target_dir.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="smax-policies-"))
    if args.rescore:   # the committed files are overwritten below: select among copies
        for path in target_dir.glob("*.policy.msgpack"):
            shutil.copyfile(path, scratch / path.name)
        paths = sorted(scratch.glob("*.policy.msgpack"))
        print(f"{task}: evaluating its committed policies {', '.join(p.name for p in paths)}", flush=True)
    else:
        paths = sorted((args.run / "policies").glob("step_*.policy.msgpack"))
        print(f"{task}: evaluating the policies of {args.run.name}", flush=True)
    rows = evaluate_policies(map_name, paths, args.select_episodes)
    chosen = choose(rows, means)
    source = {row["file"]: path for row, path in zip(rows, paths)}
    for quality, row in chosen.items():
        if row is not None:
            shutil.copyfile(source[row["file"]], target_dir / f"{quality}.policy.msgpack")
    shutil.rmtree(scratch)
    common = {"select_episodes": args.select_episodes, "bins": {q: list(b) for q, b in BINS.items()},
              "paper_means": means, "policies": rows, "chosen": chosen,
              "unreached": [q for q, row in chosen.items() if row is None]}
    if args.rescore:   # the run's record stays; its training curve stays on the reward it was trained with
        selection = {**json.loads((target_dir / "selection.json").read_text()), **common,
                     "rescored": "the committed policies selected again under SMAC's reward; training.csv holds "
                                 "the run's returns on the reward it trained with"}
        trainer = selection["trainer"]
    else:
        config = json.loads(load_msgpack(args.run / "checkpoint.msgpack")["config"])
        trainer = trainer_of(config)
        resumes = args.run / "resumes.jsonl"
        selection = {"task": task, "run": args.run.name, "trainer": trainer, "config": config,
                     "resumes": [json.loads(line) for line in resumes.read_text().splitlines()] if resumes.exists() else [],
                     **common}
        shutil.copyfile(args.run / "progress.csv", target_dir / "training.csv")
        training_curve(task, target_dir / "training.csv", chosen, REPO / "docs" / "datasets" / f"{task}_training.png",
                       trainer.upper())
    write_atomic(target_dir / "selection.json", (json.dumps(selection, indent=1) + "\n").encode())
    run_name = selection["run"]

    registry = json.loads(reg.REGISTRY_FILE.read_text())
    spec = smax_spec(map_name)
    random_returns = smax_rollout(map_name, None, args.random_episodes, seed=7).episode_returns()
    registry["tasks"][task] = {"task": task, "env": "smax", "scenario": map_name, "smac_map": smax_map.smac_map,
                               "standin": smax_map.standin, "num_agents": spec.num_agents, "episode_limit": spec.episode_limit,
                               "random_return": {"mean": float(random_returns.mean()), "std": float(random_returns.std()),
                                                 "episodes": int(len(random_returns)), "seed": 7}}
    names = []
    for size, episodes in SIZES.items():
        suffix = "-lite" if size == "lite" else ""
        qualities = [q for q in ("good", "medium", "poor") if chosen[q] is not None]
        plans = {q: {"kind": "smax-rollout", "policy": f"{task}/{q}.policy.msgpack", "episodes": episodes,
                     "seed": SEEDS[q] + (100 if size == "lite" else 0)} for q in qualities}
        if smax_map.smac_map in MIXED_ON:
            plans.update({f"{a}-{b}": {"kind": "mix", "parts": [f"{task}-{a}{suffix}", f"{task}-{b}{suffix}"], "fraction": 0.5}
                          for a, b in MIXES if a in qualities and b in qualities})
        for quality, recipe in plans.items():
            name = f"{task}-{quality}{suffix}"
            steps = [chosen[q]["step"] for q in quality.split("-")]
            entry = {"task": task, "quality": quality, "size": size, "recipe": recipe, "checksum": None,
                     "source": f"{trainer} behaviour policies of {task} (omiga scripts/behaviour)",
                     "behaviour": {"trainer": trainer, "env_steps": " + ".join(map(str, steps)), "runs": [run_name],
                                   "policies": [f"{task}/{q}.policy.msgpack" for q in quality.split("-")]},
                     "target_return": means.get(quality), "card": f"docs/datasets/{name}.md"}
            registry["datasets"][name] = entry
            start = time.time()
            path = reg.build_dataset(name, force=True, verify=False, quiet=True, registry=registry)
            data = load_dataset(path)
            won = data.metadata.extra["episode_won"]
            entry.update(checksum=data.checksum(), transitions=data.num_transitions, episodes=data.num_episodes,
                         returns=data.return_stats(), win_rate=sum(won) / len(won), terminals=int(data.terminal.sum()),
                         truncations=int(data.truncated.sum()), build_seconds=round(time.time() - start, 1),
                         file_mb=round(path.stat().st_size / 2**20, 1), fingerprint=fingerprint(data))
            write_card(name, entry, registry["tasks"][task], data.episode_returns())
            names.append(name)
            print(f"{name}: {data.num_episodes} episodes, return {entry['returns']['mean']:.2f} ± {entry['returns']['std']:.2f}, "
                  f"win rate {100 * entry['win_rate']:.0f}%, {entry['checksum'][:12]}", flush=True)
    current = json.loads(reg.REGISTRY_FILE.read_text())   # keep entries other processes wrote meanwhile
    current["tasks"][task] = registry["tasks"][task]
    current["datasets"].update({n: registry["datasets"][n] for n in names})
    removed = remove_stale(current, task, names, target_dir, [q for q, row in chosen.items() if row is not None])
    if removed:
        print(f"removed the earlier datasets {', '.join(removed)}", flush=True)
    reg.save_registry(current)
    write_index(current)
    print(json.dumps({"chosen": {q: r and {"step": r["step"], "return_mean": round(r["return_mean"], 2)} for q, r in chosen.items()},
                      "unreached": selection["unreached"]}))


if __name__ == "__main__":
    main()
