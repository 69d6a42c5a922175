"""Every algorithm on real datasets: train, evaluate with 32 episodes per seed, record (a benchmark, not a test).

For each dataset x algorithm it trains through the public API (:func:`omiga.train.train`), in a run
folder under ``--runs`` (resumed when it exists, so a longer ``--steps`` continues earlier runs), and
writes one record per cell, atomically, to ``benchmarks/results/baselines/<dataset>/<algo>.json``:
algorithm and config, dataset name and checksum, steps and seeds, every evaluation (per-seed mean
return and normalised score), iterations/s and wall time, and the commit. ``benchmarks/report.py``
turns the records into the table of ``docs/algorithms/README.md``; nothing there is typed by hand.

    python benchmarks/baselines.py                                  # the recorded protocol (see --help)
    python benchmarks/baselines.py --datasets hopper-3x1-medium-lite --algos bc,omiga --steps 2000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from omiga.algos import ALGORITHMS  # noqa: E402
from omiga.bench.records import code_version  # noqa: E402
from omiga.fileio import write_atomic  # noqa: E402
from omiga.train import TrainConfig, train  # noqa: E402
from omiga.train.fit import CHECKPOINT_NAME  # noqa: E402

RECORDS = REPO / "benchmarks" / "results" / "baselines"
DATASETS = ("hopper-3x1-medium-lite", "halfcheetah-6x1-medium-replay-lite")
ALGOS = ("omiga", "bc", "bcq-ma", "cql-ma", "icq", "omar")


def record_of(run_dir: Path, dataset: str, wall_seconds: float) -> dict:
    """The record of one finished run folder (from its results.json)."""
    summary = json.loads((run_dir / "results.json").read_text())
    run = summary["run"]
    return {"dataset": dataset, "dataset_checksum": run["dataset_checksum"], "algo": run["algo"],
            "algo_config": run["algo_config"], "steps": summary["step"], "seeds": run["train"]["seeds"],
            "batch_size": run["train"]["batch_size"], "eval_episodes": run["train"]["eval_episodes"],
            "behaviour_return": run["behaviour_return"], "behaviour_win_rate": run.get("behaviour_win_rate"),
            "evaluations": summary["history"],
            "final": summary["final"], "iterations_per_s_per_seed": round(summary["steps_per_second"], 1),
            "train_seconds": round(summary["train_seconds"], 1), "wall_seconds_this_call": round(wall_seconds, 1),
            "commit": code_version()}


def _finished_step(run_dir: Path) -> int:
    """The step a run folder's last completed call reached (0: none)."""
    results = run_dir / "results.json"
    return json.loads(results.read_text())["step"] if results.exists() else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", default=",".join(DATASETS), help="comma list of datasets (registry names)")
    parser.add_argument("--algos", default=",".join(ALGOS), help=f"comma list of algorithms (known: {', '.join(ALGORITHMS)})")
    parser.add_argument("--steps", type=int, default=10_000, help="gradient steps per seed (>= 1)")
    parser.add_argument("--seeds", default="0,1,2", help="comma list of seeds, trained together")
    parser.add_argument("--eval-every", type=int, default=5000, help="steps between evaluations (>= 0)")
    parser.add_argument("--eval-episodes", type=int, default=32, help="episodes per seed and evaluation (>= 1)")
    parser.add_argument("--checkpoint-every", type=int, default=0,
                        help="steps between checkpoints (>= 0; 0: at every evaluation); a resume is bit-exact, so this "
                             "only bounds what a killed run loses")
    parser.add_argument("--runs", type=Path, default=REPO / "runs" / "baselines", help="run folders (resumed)")
    args = parser.parse_args(argv)
    seeds = tuple(int(s) for s in args.seeds.split(",") if s)
    if args.checkpoint_every < 0:
        parser.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    checkpoint_every = args.checkpoint_every or args.eval_every or args.steps
    for dataset in [d for d in args.datasets.split(",") if d]:
        for algo in [a for a in args.algos.split(",") if a]:
            run_dir = args.runs / dataset / algo.replace("/", "")
            config = TrainConfig(steps=args.steps, seeds=seeds, eval_every=args.eval_every,
                                 eval_episodes=args.eval_episodes, checkpoint_every=checkpoint_every,
                                 out_dir=str(run_dir), tensorboard=False, progress=False)
            start = time.perf_counter()
            if _finished_step(run_dir) < args.steps:
                print(f"{dataset} / {algo}: {args.steps} steps x {len(seeds)} seeds ...", flush=True)
                train(dataset, algo, config, resume=(run_dir / CHECKPOINT_NAME).exists())
            record = record_of(run_dir, dataset, time.perf_counter() - start)
            write_atomic(RECORDS / dataset / f"{algo.replace('/', '')}.json",
                         (json.dumps(record, indent=1) + "\n").encode())
            final = record["final"]
            print(f"  return {sum(final['return_mean']) / len(seeds):.1f}, "
                  f"{record['iterations_per_s_per_seed']:.0f} it/s per seed", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
