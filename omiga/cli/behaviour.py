"""``omiga behaviour train``: online cooperative MARL trainers for the behaviour policies of the datasets."""

from __future__ import annotations

import argparse
import dataclasses
import json

from omiga.errors import OmigaInputError


def register(subparsers) -> None:
    parser = subparsers.add_parser("behaviour", help="train behaviour policies (HAPPO / MAPPO / MATD3) online")
    sub = parser.add_subparsers(dest="behaviour_command", required=True)
    t = sub.add_parser("train", help="train a behaviour policy on a MaMuJoCo task",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("--task", required=True, help="Ant-2x4 | Hopper-3x1 | HalfCheetah-6x1 (or <Scenario>-<conf>)")
    t.add_argument("--algo", choices=("happo", "mappo", "matd3"), default="happo")
    t.add_argument("--steps", type=int, required=True, help="total environment steps")
    t.add_argument("--out", required=True, help="run folder (checkpoint.msgpack, policies/, progress.csv, tb/)")
    t.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (with --set: change e.g. a learning rate from here on)")
    t.add_argument("--seed", type=int, default=None, help="run seed (default 0; fixed once a run exists)")
    t.add_argument("--num-envs", type=int, default=None)
    t.add_argument("--checkpoint-every", type=int, default=None, help="env steps between full checkpoints")
    t.add_argument("--policy-every", type=int, default=None, help="env steps between saved policy files")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any trainer config field (JSON value), e.g. --set actor_lr=1e-4")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=run_train)


def _default_config(algo: str):
    if algo == "matd3":
        from omiga.behaviour.matd3 import MATD3Config
        return MATD3Config()
    from omiga.behaviour.ppo import PPOConfig
    return PPOConfig(sequential=algo == "happo")


def _overrides(args, cfg) -> dict:
    """The config fields given on the command line (``--set`` and the named flags), checked against ``cfg``."""
    overrides = {}
    for name, value in (("seed", args.seed), ("num_envs", args.num_envs), ("checkpoint_every", args.checkpoint_every),
                        ("policy_every", args.policy_every)):
        if value is not None:
            overrides[name] = value
    for item in args.set:
        if "=" not in item:
            raise OmigaInputError("--set", f"expected KEY=VALUE, got '{item}'")
        k, v = item.split("=", 1)
        if not hasattr(cfg, k):
            raise OmigaInputError("--set", f"unknown config field '{k}'")
        try:
            value = json.loads(v)
        except json.JSONDecodeError:
            value = v
        overrides[k] = tuple(value) if isinstance(value, list) else value
    return overrides


def run_train(args) -> int:
    if args.steps <= 0:
        raise OmigaInputError("--steps", f"must be > 0, got {args.steps}")
    cfg = _default_config(args.algo)
    overrides = _overrides(args, cfg)
    if args.algo == "matd3":
        from omiga.behaviour.matd3 import train
    else:
        from omiga.behaviour.ppo import train
    if args.resume:
        result = train(args.task, args.out, args.steps, resume=True, quiet=args.quiet, resume_overrides=overrides)
    else:
        result = train(args.task, args.out, args.steps, dataclasses.replace(cfg, **overrides), quiet=args.quiet)
    print(json.dumps(result))
    return 0
