"""OMIGA side by side with the authors' PyTorch code: same data, same alpha, same steps, same environment.

    python benchmarks/authors_comparison.py authors --code PATH --dataset hopper-3x1-expert-eps50-lite --seeds 0,1,2
    python benchmarks/authors_comparison.py omiga --dataset hopper-3x1-expert-eps50-lite --variant default --seeds 0,1,2
    python benchmarks/authors_comparison.py omiga --dataset ... --variant tanh-views -- --policy-distribution tanh-gaussian ...
    python benchmarks/authors_comparison.py table            # every record under --records, Welch's test against the authors
    python benchmarks/authors_comparison.py curves           # the learning curves of those records, one PNG
    python benchmarks/authors_comparison.py scaled-policy    # the Hopper expert's noise-free action x 1, 0.9, 0.75, 0.5

``PATH`` is the user's checkout of https://github.com/ZhengYinan-AIR/OMIGA (nothing of it is in this repository): its
``algos/OMIGA.py`` (the learner), ``networks/network.py`` and ``datasets/offline_dataset.py`` (its HDF5 loader) are
imported from there at run time. Its own environment wrapper needs mujoco-py (MuJoCo 2.0), so this script supplies
what it replaces, written here:

* an exporter of an omiga dataset to the paper's HDF5 layout (keys s, o [T, N, S + N], a [T, N, A], r [T, 1],
  d [T, 1]; per episode its transitions and one d = 1 row holding the final observation, 1001 rows per 1000-step
  episode), with the paper's observation transform as both s and o: every agent sees zscore(concat(state, one-hot
  id)) (omiga's ``global`` view, :func:`omiga.data.views.global_view`);
* an evaluator that plays the authors' deterministic policy (tanh(mean)) in omiga's MaMuJoCo v1 environment under
  the same transform, from the same episode starts as ``omiga train``'s evaluation (environment seeds 10000 + j).

The authors' loader then does what it does with their files (drops the d = 1 rows; mask = 1 - d[t + 1], so a time
limit ends the return like a fall). Their code fixes alpha at 10; ``--alpha`` overrides the attribute after
construction. Everything else is their default (batch 128, lr 5e-4, tau 0.005, hidden 256, mixer 64, grad clip 1).

Each run writes one JSON record (``--records``, default results/authors-comparison): the implementation, the
variant and options, and per evaluation step the mean return of every seed over ``--eval-episodes`` episodes.
The ``omiga`` command runs ``omiga train`` with the same protocol and the extra flags given after ``--``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RECORDS = ROOT / "results" / "authors-comparison"
EVAL_ENV_SEED = 10_000  # omiga.train.evaluate.Evaluator's default: episode j starts from seed 10000 + j
PAPER_CONFIG = {"gamma": 0.99, "tau": 0.005, "hidden_sizes": 256, "mix_hidden_sizes": 64, "batch_size": 128,
                "lr": 5e-4, "grad_norm_clip": 1.0, "device": "cpu"}


# ------------------------------------------------------------------------------------------ exporter
def paper_rows(dataset) -> dict[str, np.ndarray]:
    """An omiga MaMuJoCo dataset as the paper's HDF5 arrays: per episode its L rows and a d = 1 final row."""
    from omiga.data.views import global_view

    n = int(dataset.obs_sizes.shape[0])
    s, a, r, d = [], [], [], []
    start = 0
    for e, length in enumerate(dataset.episode_lengths.tolist()):
        rows = slice(start, start + length)
        s.append(np.concatenate([dataset.state[rows], dataset.final_state[e][None]]))
        a.append(np.concatenate([dataset.actions[rows], np.zeros_like(dataset.actions[:1])]))
        r.append(np.concatenate([dataset.reward[rows], [0.0]]))
        d.append(np.r_[np.zeros(length), 1.0])
        start += length
    view = np.asarray(global_view(np.concatenate(s), n), np.float32)
    return {"s": view, "o": view, "a": np.concatenate(a).astype(np.float32),
            "r": np.concatenate(r).astype(np.float32)[:, None], "d": np.concatenate(d).astype(np.float32)[:, None]}


def export_paper_hdf5(dataset, path: Path) -> None:
    import h5py

    with h5py.File(path, "w") as f:
        for key, array in paper_rows(dataset).items():
            f.create_dataset(key, data=array)


# ------------------------------------------------------------------------------------------ authors' code
def load_authors(code: Path) -> tuple[Any, Any]:
    """(OMIGA class, ReplayBuffer class) imported from the user's checkout of the authors' code."""
    code = Path(code).resolve()
    for needed in ("algos/OMIGA.py", "networks/network.py", "datasets/offline_dataset.py"):
        if not (code / needed).is_file():
            sys.exit(f"authors_comparison: error: {code} has no {needed} (give the root of a checkout of ZhengYinan-AIR/OMIGA)")
    sys.path.insert(0, str(code))  # algos/OMIGA.py imports networks.network

    def module(name: str, rel: str):
        spec = importlib.util.spec_from_file_location(name, code / rel)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return module("authors_omiga", "algos/OMIGA.py").OMIGA, module("authors_dataset", "datasets/offline_dataset.py").ReplayBuffer


def evaluate_authors(agent, scenario: str, agent_conf: str, episodes: int) -> list[float]:
    """Returns of ``episodes`` deterministic episodes of the authors' policy in omiga's MaMuJoCo environment."""
    from omiga.data.views import global_view
    from omiga.envs.mamujoco import MaMuJoCoVecEnv

    env = MaMuJoCoVecEnv(scenario, agent_conf, episodes)
    n = env.spec.num_agents
    try:
        _, state, _ = env.reset([EVAL_ENV_SEED + j for j in range(episodes)])
        total, active = np.zeros(episodes), np.ones(episodes, bool)
        while active.any():
            actions = agent.step(np.asarray(global_view(state, n), np.float32)).numpy()
            result = env.step(actions, active)
            total += np.where(active, result.reward, 0.0)
            active &= ~(result.terminal | result.truncated)
            state = result.state
    finally:
        env.close()
    return total.tolist()


def run_authors(args: argparse.Namespace, save) -> dict[str, Any]:
    """Trains and evaluates every seed in turn; ``save(record)`` after each seed keeps the finished ones."""
    import torch

    from omiga.data.format import load_dataset
    from omiga.datasets.registry import build_dataset

    OMIGA, ReplayBuffer = load_authors(args.code)
    torch.set_num_threads(args.threads)
    dataset = load_dataset(build_dataset(args.dataset))
    meta = dataset.metadata
    n, act_dim = int(dataset.obs_sizes.shape[0]), int(dataset.actions.shape[-1])
    obs_dim = int(dataset.state.shape[1]) + n
    evaluations: dict[int, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        export_paper_hdf5(dataset, Path(tmp) / "data.hdf5")
        for seed in args.seeds:
            np.random.seed(seed)  # as run_mujoco.py seeds a run
            torch.manual_seed(seed)
            buffer = ReplayBuffer(obs_dim, act_dim, n, "data", tmp + "/", max_size=1, device="cpu")
            buffer.load()
            agent = OMIGA(obs_dim, act_dim, n, None, dict(PAPER_CONFIG))
            agent._alpha = args.alpha
            started = time.perf_counter()
            for step in range(1, args.steps + 1):
                agent.train_step(*buffer.sample(PAPER_CONFIG["batch_size"]))
                if step % args.eval_every == 0 or step == args.steps:
                    returns = evaluate_authors(agent, meta.scenario, meta.agent_conf, args.eval_episodes)
                    evaluations.setdefault(step, []).append(float(np.mean(returns)))
                    print(f"authors seed {seed} step {step}: {np.mean(returns):.1f} "
                          f"({step / (time.perf_counter() - started):.0f} it/s)", flush=True)
            record = {"implementation": "authors", "options": {"alpha": args.alpha, **PAPER_CONFIG},
                      "seeds": args.seeds[:args.seeds.index(seed) + 1],
                      "evaluations": [{"step": s, "return_mean": v} for s, v in sorted(evaluations.items())]}
            save(record)
    return record


# ------------------------------------------------------------------------------------------ omiga
def run_omiga(args: argparse.Namespace, save) -> dict[str, Any]:
    algo = args.flags[args.flags.index("--algo") + 1] if "--algo" in args.flags else "omiga"
    alpha = ["--alpha", str(args.alpha)] if algo.startswith("omiga") else []  # e.g. BC has no alpha
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "omiga", "train", "--dataset", args.dataset, *alpha,
                   "--seeds", ",".join(map(str, args.seeds)), "--steps", str(args.steps), "--eval-every", str(args.eval_every),
                   "--eval-episodes", str(args.eval_episodes), "--checkpoint-every", str(args.steps), "--no-tensorboard",
                   "--no-progress", "--out-dir", tmp, *args.flags]
        subprocess.run(command, check=True, cwd=ROOT)
        record = omiga_record(json.loads((Path(tmp) / "results.json").read_text()), args.flags)
    save(record)
    return record


def omiga_record(results: dict[str, Any], flags: list[str]) -> dict[str, Any]:
    """The record of an ``omiga train`` run from its results.json (evaluations: every seed's mean return)."""
    config = results["run"]["algo_config"]
    return {"implementation": "omiga", "algo": results["run"]["algo"], "alpha": config.get("alpha"),
            "options": {"flags": list(flags), **config},
            "evaluations": [{"step": h["step"], "return_mean": h["return_mean"]} for h in results["history"]]}


# ------------------------------------------------------------------------------------------ diagnostic
def scaled_policy_returns(task: str, policy_file: str, scales: list[float], episodes: int) -> list[dict[str, float]]:
    """Return of a registry behaviour policy's noise-free action (clipped to [-1, 1]) multiplied by each scale:
    what a policy gets that regresses onto the mean of a per-step mixture of those actions and uniform ones."""
    from omiga.behaviour.common import load_policy, parse_task
    from omiga.datasets.registry import CHECKPOINT_ROOT
    from omiga.envs.mamujoco import MaMuJoCoVecEnv

    policy = load_policy(CHECKPOINT_ROOT / policy_file)
    out = []
    for scale in scales:
        env = MaMuJoCoVecEnv(*parse_task(task), episodes)
        try:
            obs, _, _ = env.reset([EVAL_ENV_SEED + j for j in range(episodes)])
            total, active = np.zeros(episodes), np.ones(episodes, bool)
            while active.any():
                result = env.step(scale * np.clip(policy.mean_and_std(obs)[0], -1.0, 1.0), active)
                total += np.where(active, result.reward, 0.0)
                active &= ~(result.terminal | result.truncated)
                obs = result.obs
        finally:
            env.close()
        out.append({"scale": scale, "return_mean": float(total.mean()), "return_std": float(total.std())})
        print(f"{policy_file} x {scale}: {total.mean():.0f} ± {total.std():.0f}", flush=True)
    return out


# ------------------------------------------------------------------------------------------ table
def table(records_dir: Path) -> str:
    """Markdown: per dataset, variant and evaluation step, mean ± std over seeds, and Welch's p against the authors."""
    from omiga.bench.statistics import mean_std, welch

    records = [json.loads(p.read_text()) for p in sorted(records_dir.glob("*.json"))]
    lines = []
    for dataset in sorted({r["dataset"] for r in records}):
        rows = [r for r in records if r["dataset"] == dataset]
        steps = sorted({e["step"] for r in rows for e in r["evaluations"]})
        authors = next((r for r in rows if r["implementation"] == "authors"), None)
        ref = {e["step"]: np.asarray(e["return_mean"]) for e in authors["evaluations"]} if authors else {}
        lines += [f"### {dataset}", "", "| variant | seeds | " + " | ".join(f"{s // 1000}k" for s in steps) + " |",
                  "|---|---|" + "---|" * len(steps)]
        for r in sorted(rows, key=lambda r: (r["implementation"] != "authors", r["variant"])):
            cells = []
            by_step = {e["step"]: np.asarray(e["return_mean"]) for e in r["evaluations"]}
            for s in steps:
                if s not in by_step:
                    cells.append("-")
                    continue
                m, sd = mean_std(by_step[s])
                cell = f"{m:.0f} ± {sd:.0f}"
                if r is not authors and s in ref:
                    cell += f" (p = {welch(by_step[s], ref[s])[1]:.2f})"
                cells.append(cell)
            lines.append(f"| {r['variant']} | {len(r['seeds'])} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


CURVE_VARIANTS = ("authors", "default", "laplace", "gaussian", "tanh-gaussian")
"""The learning curves drawn per dataset: the authors' code and omiga with each policy class (``laplace`` is omiga's
default; records of other variants stay in the table)."""


def curves(records_dir: Path, out: Path) -> Path:
    """One panel per dataset: mean return over seeds (± std, shaded) against gradient steps, per :data:`CURVE_VARIANTS`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(p.read_text()) for p in sorted(records_dir.glob("*.json"))]
    datasets = sorted({r["dataset"] for r in records})
    fig, axes = plt.subplots(1, len(datasets), figsize=(3.6 * len(datasets), 3.2), squeeze=False)
    for ax, dataset in zip(axes[0], datasets):
        for r in sorted((r for r in records if r["dataset"] == dataset and r["variant"] in CURVE_VARIANTS),
                        key=lambda r: CURVE_VARIANTS.index(r["variant"])):
            steps = [e["step"] for e in r["evaluations"]]
            returns = [np.asarray(e["return_mean"], float) for e in r["evaluations"]]
            mean = np.asarray([x.mean() for x in returns])
            std = np.asarray([x.std(ddof=1) if len(x) > 1 else 0.0 for x in returns])
            ax.plot(steps, mean, marker="o", label=f"{r['variant']} ({len(r['seeds'])})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(dataset, fontsize=8)
        ax.set_xlabel("gradient steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("return (mean ± std over seeds)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    for name in ("authors", "omiga"):
        p = sub.add_parser(name)
        p.add_argument("--dataset", required=True, help="registry name or dataset file (a MaMuJoCo dataset)")
        p.add_argument("--alpha", type=float, default=3.0)
        p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0, 1, 2])
        p.add_argument("--steps", type=int, default=30_000)
        p.add_argument("--eval-every", type=int, default=10_000)
        p.add_argument("--eval-episodes", type=int, default=10)
        p.add_argument("--records", type=Path, default=RECORDS)
        p.add_argument("--variant", default="authors" if name == "authors" else "default",
                       help="the record's name (records/<dataset>--<variant>.json)")
    sub.choices["authors"].add_argument("--code", type=Path, required=True, help="root of a checkout of ZhengYinan-AIR/OMIGA")
    sub.choices["authors"].add_argument("--threads", type=int, default=1, help="torch threads")
    sub.choices["omiga"].add_argument("flags", nargs=argparse.REMAINDER, help="after --: extra omiga train flags")
    t = sub.add_parser("table")
    t.add_argument("--records", type=Path, default=RECORDS)
    c = sub.add_parser("curves", help="the learning curves of the authors' code and omiga's policy classes, one PNG")
    c.add_argument("--records", type=Path, default=RECORDS)
    c.add_argument("--out", type=Path, default=RECORDS / "curves.png")
    d = sub.add_parser("scaled-policy", help="returns of a behaviour policy's noise-free action times each scale")
    d.add_argument("--task", default="hopper-3x1")
    d.add_argument("--policy", default="hopper-3x1/expert.policy.msgpack", help="under omiga/registry/checkpoints")
    d.add_argument("--scales", type=lambda s: [float(x) for x in s.split(",")], default=[1.0, 0.9, 0.75, 0.5])
    d.add_argument("--episodes", type=int, default=10)
    d.add_argument("--records", type=Path, default=RECORDS)
    args = ap.parse_args()
    if args.command == "table":
        print(table(args.records))
        return
    if args.command == "curves":
        print(f"wrote {curves(args.records, args.out)}")
        return
    if args.command == "scaled-policy":
        rows = scaled_policy_returns(args.task, args.policy, args.scales, args.episodes)
        out = args.records / "diagnostics" / f"{args.task}-scaled-policy.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"task": args.task, "policy": args.policy, "episodes": args.episodes,
                                   "results": rows}, indent=1) + "\n")
        return
    if args.command == "omiga":
        args.flags = [f for f in args.flags if f != "--"]
    started = time.time()
    dataset = Path(args.dataset).stem if args.dataset.endswith(".h5") else args.dataset
    out = args.records / f"{dataset}--{args.variant}.json"

    def save(result: dict[str, Any]) -> None:
        record = {"dataset": dataset, "variant": args.variant, "seeds": args.seeds, "steps": args.steps,
                  "alpha": args.alpha, "eval_episodes": args.eval_episodes,
                  "wall_seconds": round(time.time() - started), **result}
        args.records.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}", flush=True)

    (run_authors if args.command == "authors" else run_omiga)(args, save)


if __name__ == "__main__":
    main()
