"""Pick the medium and expert behaviour policies of a training run and copy the policy files the dataset
recipes need into omiga/registry/checkpoints/<task>/ (with selection.json recording how they were chosen).

    python scripts/behaviour/select_checkpoints.py hopper-3x1 /work/runs_behaviour/hopper-3x1-happo \
        --medium-target 724 [--expert-step STEP] [--max-step STEP] [--max-replay 12]

medium = among the policy files whose training return is nearest the target, the one whose measured return
(stochastic policy, --episodes episodes) is nearest the target; expert = the last policy file (or
--expert-step); medium-replay = up to --max-replay policy files spaced along the path up to medium, each
weighted by the share of training steps it stands for.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from omiga.behaviour.common import load_policy  # noqa: E402
from omiga.data.recipes import rollout  # noqa: E402
from omiga.data.registry import CHECKPOINT_ROOT  # noqa: E402


def step_of(path: Path) -> int:
    return int(path.name.split("_")[1].split(".")[0])


def evaluate(task: str, path: Path, episodes: int, seed: int = 4242) -> dict:
    d = rollout(task, load_policy(path), 10**9, seed, episodes=episodes)
    r = d.episode_returns()
    return {"mean": float(r.mean()), "std": float(r.std()), "episodes": int(len(r))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("task")
    ap.add_argument("run", type=Path)
    ap.add_argument("--medium-target", type=float, required=True)
    ap.add_argument("--expert-step", type=int, default=None, help="expert = the last policy file at or before this step")
    ap.add_argument("--expert-target", type=float, default=None,
                    help="expert = among the second half of training, the policy measured nearest this return")
    ap.add_argument("--max-step", type=int, default=None, help="ignore policy files after this step")
    ap.add_argument("--medium-max-step", type=int, default=None,
                    help="medium candidates only up to this step (early stopping where training oscillates)")
    ap.add_argument("--medium-step", type=int, default=None,
                    help="medium = this policy file (chosen from a longer evaluation), measured again here")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--max-replay", type=int, default=12)
    args = ap.parse_args()

    files = sorted((args.run / "policies").glob("step_*.policy.msgpack"), key=step_of)
    if args.max_step is not None:
        files = [f for f in files if step_of(f) <= args.max_step]
    headers = {f: load_policy(f).header for f in files}
    trained = [f for f in files if headers[f].get("train_return_mean") is not None]
    expert = [f for f in files if args.expert_step is None or step_of(f) <= args.expert_step][-1]
    # medium: first crossing region of the target by training return, then measured
    early = [f for f in trained if args.medium_max_step is None or step_of(f) <= args.medium_max_step]
    if args.medium_step is not None:
        early = [f for f in trained if step_of(f) == args.medium_step]
    near = sorted(early, key=lambda f: abs(headers[f]["train_return_mean"] - args.medium_target))[: args.candidates]
    evals = {f.name: evaluate(args.task, f, args.episodes) for f in near}
    medium = min(near, key=lambda f: abs(evals[f.name]["mean"] - args.medium_target))
    expert_candidates = {}
    if args.expert_target is not None:
        late = [f for f in trained if step_of(f) >= step_of(files[-1]) // 2]
        late = sorted(late, key=lambda f: abs(headers[f]["train_return_mean"] - args.expert_target))[: args.candidates]
        expert_candidates = {f.name: evaluate(args.task, f, args.episodes) for f in late}
        expert = min(late, key=lambda f: abs(expert_candidates[f.name]["mean"] - args.expert_target))
    expert_eval = expert_candidates.get(expert.name) or evaluate(args.task, expert, args.episodes)
    m_step = step_of(medium)
    path_files = [f for f in files if step_of(f) < m_step]
    if len(path_files) > args.max_replay:
        idx = np.unique(np.round(np.linspace(0, len(path_files) - 1, args.max_replay)).astype(int))
        path_files = [path_files[i] for i in idx]
    steps = [step_of(f) for f in path_files] + [m_step]
    replay = [{"policy": f"{args.task}/replay/{f.name}", "step": step_of(f),
               "fraction": (steps[i + 1] - steps[i]) / m_step} for i, f in enumerate(path_files)]

    out = CHECKPOINT_ROOT / args.task
    if out.exists():
        shutil.rmtree(out)
    (out / "replay").mkdir(parents=True)
    shutil.copy(expert, out / "expert.policy.msgpack")
    shutil.copy(medium, out / "medium.policy.msgpack")
    for f in path_files:
        shutil.copy(f, out / "replay" / f.name)
    selection = {
        "task": args.task, "trainer": headers[expert]["trainer"], "run": str(args.run),
        "expert": {"policy": f"{args.task}/expert.policy.msgpack", "step": step_of(expert), "evaluation": expert_eval,
                   "train_return_mean": headers[expert].get("train_return_mean"), "target": args.expert_target,
                   "candidates": expert_candidates, "last_step": step_of(files[-1])},
        "medium": {"policy": f"{args.task}/medium.policy.msgpack", "step": m_step, "evaluation": evals[medium.name],
                   "target": args.medium_target, "train_return_mean": headers[medium].get("train_return_mean"),
                   "candidates": {k: v for k, v in evals.items()}},
        "replay": replay, "medium_replay_transitions": m_step,
        "curve": [[step_of(f), headers[f].get("train_return_mean")] for f in files],
    }
    (out / "selection.json").write_text(json.dumps(selection, indent=1) + "\n")
    print(json.dumps({k: selection[k] for k in ("expert", "medium")}, indent=1))
    print(f"replay policies: {len(replay)}; files under {out}")


if __name__ == "__main__":
    main()
