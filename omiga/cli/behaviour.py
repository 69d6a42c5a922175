"""``omiga behaviour train``: online cooperative MARL trainers for the behaviour policies of the datasets.

Every field of the trainers' configs (:class:`omiga.behaviour.ppo.PPOConfig` for HAPPO / MAPPO on MaMuJoCo,
:class:`omiga.behaviour.matd3.MATD3Config`, :class:`omiga.behaviour.smax_mappo.SmaxPPOConfig` for MAPPO on
``smax-<map>`` tasks) is a flag, checked against its declared range before
anything is written; ``--set KEY=VALUE`` (a JSON value) sets the same fields by name.
"""

from __future__ import annotations

import argparse
import json

from omiga.behaviour.matd3 import MATD3Config
from omiga.behaviour.ppo import PPOConfig
from omiga.behaviour.smax_mappo import PRESETS, SMAX_TASK_PREFIX, SmaxPPOConfig
from omiga.cli.options import add_config_flags, checked, given
from omiga.config import PositiveInt, config_replace
from omiga.errors import OmigaInputError

PREFIX = "trainer__"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("behaviour", help="train behaviour policies (HAPPO / MAPPO / MATD3) online")
    sub = parser.add_subparsers(dest="behaviour_command", required=True)
    t = sub.add_parser("train", help="train a behaviour policy on a MaMuJoCo or SMAX task")
    t.add_argument("--task", required=True, help="Ant-2x4 | Hopper-3x1 | HalfCheetah-6x1 (or <Scenario>-<conf>) | "
                                                 "smax-<map> (5m_vs_6m, 6h_vs_8z, corridor-standin, 2c_vs_64zg-standin)")
    t.add_argument("--algo", choices=("happo", "mappo", "matd3"), default=None,
                   help="trainer (default happo on MaMuJoCo; SMAX tasks take mappo only)")
    t.add_argument("--steps", type=checked(PositiveInt), required=True, help="total environment steps (an integer >= 1)")
    t.add_argument("--out", required=True, help="run folder (checkpoint.msgpack, policies/, progress.csv, tb/)")
    t.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (with options: change e.g. a learning rate from here on)")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set a trainer config field by name (JSON value), e.g. --set actor_lr=1e-4")
    t.add_argument("--preset", choices=tuple(PRESETS), default=None,
                   help="SMAX only: start from JaxMARL's IPPO or MAPPO settings for SMAX (docs/smax.md); flags override them")
    t.add_argument("--quiet", action="store_true", help="no progress display")
    group = t.add_argument_group("trainer options (fields of PPOConfig / MATD3Config / SmaxPPOConfig; defaults are the chosen trainer's)")
    add_config_flags(group, [PPOConfig, MATD3Config, SmaxPPOConfig], PREFIX, show_defaults=False)
    t.set_defaults(func=run_train)


def _trainer(task: str, algo: str | None) -> str:
    """'smax-mappo', 'happo', 'mappo' or 'matd3' for the task and --algo."""
    if task.startswith(SMAX_TASK_PREFIX):
        if algo not in (None, "mappo"):
            raise OmigaInputError("--algo", f"SMAX tasks are trained with mappo, got '{algo}'")
        return "smax-mappo"
    return algo or "happo"


def _default_config(trainer: str, preset: str | None) -> PPOConfig | MATD3Config | SmaxPPOConfig:
    if trainer == "smax-mappo":
        from omiga.behaviour.smax_mappo import preset_config

        return preset_config(preset)
    if preset is not None:
        raise OmigaInputError("--preset", f"presets are for smax-<map> tasks, got --task {trainer}")
    return MATD3Config() if trainer == "matd3" else PPOConfig(sequential=trainer == "happo")


def _overrides(args: argparse.Namespace) -> dict:
    """The config fields given on the command line: the named flags, then ``--set`` items."""
    overrides = given(args, PREFIX)
    for item in args.set:
        if "=" not in item:
            raise OmigaInputError("--set", f"expected KEY=VALUE, got '{item}'")
        key, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        overrides[key] = tuple(value) if isinstance(value, list) else value
    return overrides


def run_train(args: argparse.Namespace) -> int:
    # Checked against the declared ranges before a run folder is touched (on --resume the stored
    # config is checked again with these changes applied).
    overrides = _overrides(args)
    trainer = _trainer(args.task, args.algo)
    if args.resume and args.preset is not None:
        raise OmigaInputError("--preset", "a resumed run keeps its stored config; give single fields to change instead")
    config = config_replace(_default_config(trainer, args.preset), **overrides)
    if trainer == "matd3":
        from omiga.behaviour.matd3 import train
    elif trainer == "smax-mappo":
        from omiga.behaviour.smax_mappo import train
    else:
        from omiga.behaviour.ppo import train
    if args.resume:
        result = train(args.task, args.out, args.steps, resume=True, quiet=args.quiet, resume_overrides=overrides)
    else:
        result = train(args.task, args.out, args.steps, config, quiet=args.quiet)
    print(json.dumps(result))
    return 0
