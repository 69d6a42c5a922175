"""``omiga train`` and ``omiga eval``.

Every field of the chosen algorithm's config is a flag (``--alpha``, ``--q-lr``, ``--hidden 256,256``,
``--weighting``...), generated from the config dataclasses, so the CLI and the Python API never drift.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import typing
from pathlib import Path
from typing import Any

import numpy as np

from omiga.algos import ALGORITHMS
from omiga.errors import OmigaInputError


def _parse_ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got '{text}'")


def _parse_optional_float(text: str) -> float | None:
    return None if text.lower() == "none" else float(text)


def _flag_type(annotation: Any) -> Any:
    text = str(annotation)
    if "tuple" in text:
        return _parse_ints
    if "bool" in text:
        return _parse_bool
    if "float" in text and "None" in text:
        return _parse_optional_float
    for name, parser in (("float", float), ("int", int)):
        if name in text:
            return parser
    return str


def _algo_fields() -> dict[str, tuple[Any, str]]:
    """Every config field of every registered algorithm: name -> (parser, help)."""
    fields: dict[str, tuple[Any, str]] = {}
    for entry in ALGORITHMS.values():
        hints = typing.get_type_hints(entry.config)
        doc = entry.config.__doc__ or ""
        for f in dataclasses.fields(entry.config):
            line = next((l.strip() for l in doc.splitlines() if l.strip().startswith(f"{f.name}:")), f.name)
            fields.setdefault(f.name, (_flag_type(hints[f.name]), f"{line} (default {f.default!r})"))
    return fields


def register(subparsers: argparse._SubParsersAction) -> None:
    from omiga.train.fit import TrainConfig

    defaults = TrainConfig()
    p = subparsers.add_parser("train", help="train an offline MARL algorithm on a dataset",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", required=True, help="dataset file or registry name (e.g. hopper-3x1-medium-lite)")
    p.add_argument("--algo", default="omiga", help=f"algorithm: {', '.join(ALGORITHMS)}")
    p.add_argument("--steps", type=int, default=defaults.steps, help="gradient steps per seed")
    p.add_argument("--seeds", type=_parse_ints, default=defaults.seeds, help="comma-separated seeds, trained together")
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--obs-mode", default=defaults.obs_mode, choices=["global", "local"])
    p.add_argument("--eval-every", type=int, default=defaults.eval_every, help="0: only the final evaluation")
    p.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes)
    p.add_argument("--no-eval", action="store_true", help="skip evaluation in the environment")
    p.add_argument("--log-every", type=int, default=defaults.log_every)
    p.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every)
    p.add_argument("--out", default=None, help="run folder (default runs/<dataset>/<algo>)")
    p.add_argument("--resume", action="store_true", help="continue the run folder's checkpoint")
    p.add_argument("--overwrite", action="store_true", help="delete an earlier run in the run folder first")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    group = p.add_argument_group("algorithm options (fields of the algorithm's config)")
    for name, (parser, help_text) in _algo_fields().items():
        group.add_argument(f"--{name.replace('_', '-')}", dest=f"algo__{name}", type=parser, default=None,
                           help=help_text)
    p.set_defaults(func=run_train)

    e = subparsers.add_parser("eval", help="re-run a saved policy in its environment")
    e.add_argument("checkpoint", help="checkpoint file or run folder")
    e.add_argument("--episodes", type=int, default=32)
    e.add_argument("--env-seed", type=int, default=10_000)
    e.add_argument("--json", action="store_true", help="print the result as JSON")
    e.set_defaults(func=run_eval)


def run_train(args: argparse.Namespace) -> int:
    from omiga.train.fit import TrainConfig
    from omiga.train.run import train

    overrides = {k[len("algo__"):]: v for k, v in vars(args).items() if k.startswith("algo__") and v is not None}
    out = args.out or f"runs/{str(args.dataset).replace('/', '_')}/{args.algo.replace('/', '')}"
    if args.overwrite and args.resume:
        raise OmigaInputError("--overwrite", "cannot be combined with --resume")
    if args.overwrite:
        remove_run(Path(out))
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, seeds=args.seeds, obs_mode=args.obs_mode,
                         eval_every=args.eval_every, eval_episodes=args.eval_episodes, log_every=args.log_every,
                         checkpoint_every=args.checkpoint_every, out_dir=out, tensorboard=not args.no_tensorboard,
                         progress=not args.no_progress)
    result = train(args.dataset, args.algo, config, evaluate=not args.no_eval, resume=args.resume, **overrides)
    summary = json.loads((result.out_dir / "results.json").read_text())
    behaviour = summary["run"]["behaviour_return"]
    print(f"trained {summary['run']['algo']} for {result.step} steps x {len(config.seeds)} seed(s) "
          f"at {result.steps_per_second:.0f} it/s per seed; run folder: {result.out_dir}")
    print(f"dataset behaviour return: {behaviour['mean']:.1f} +- {behaviour['std']:.1f}")
    if result.final_returns is not None:
        _print_returns(result.final_returns, summary["final"].get("normalised_score"), list(config.seeds))
    return 0


def remove_run(out: Path) -> None:
    """Delete what a run writes in its folder (nothing else in it is touched)."""
    from omiga.train.fit import CHECKPOINT_NAME

    for name in (CHECKPOINT_NAME, "metrics.csv", "evaluations.csv", "results.json"):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "tb", ignore_errors=True)


def _print_returns(returns: np.ndarray, scores: list[float] | None, seeds: list[int]) -> None:
    for i, seed in enumerate(seeds):
        score = f", normalised score {scores[i]:.1f}" if scores else ""
        print(f"seed {seed}: return {returns[i].mean():.1f} +- {returns[i].std():.1f} over {returns.shape[1]} episodes{score}")
    print(f"mean over seeds: return {returns.mean(axis=1).mean():.1f} +- {returns.mean(axis=1).std():.1f}")


def run_eval(args: argparse.Namespace) -> int:
    from omiga.train.run import evaluate_checkpoint

    if args.episodes <= 0:
        raise OmigaInputError("--episodes", f"must be > 0, got {args.episodes}")
    from omiga.data.format import DatasetMetadata
    from omiga.train.run import score_function

    result, run = evaluate_checkpoint(args.checkpoint, args.episodes, args.env_seed)
    score_fn = score_function(DatasetMetadata(**run["dataset_metadata"]))
    scores = None if score_fn is None else score_fn(result.returns).mean(axis=1).tolist()
    if args.json:
        print(json.dumps({"step": run["step"], "seeds": run["train"]["seeds"], **result.summary(),
                          **({"normalised_score": scores} if scores else {})}))
    else:
        print(f"{run['algo']} checkpoint at step {run['step']}:")
        _print_returns(result.returns, scores, run["train"]["seeds"])
    return 0
