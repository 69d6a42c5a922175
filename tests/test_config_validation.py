"""Every field of every registered config states its range and refuses values outside it with one line.

The bad values are derived from each field's declared range, so a new config (or field) is covered by
being declared with :func:`omiga.config.config_class`; a field without a declared range fails here.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import annotated_types as at
import pytest

import omiga.algos
import omiga.behaviour.matd3
import omiga.behaviour.ppo
import omiga.train.fit
from omiga.algos import ALGORITHMS
from omiga.behaviour.matd3 import MATD3Config
from omiga.behaviour.ppo import PPOConfig
from omiga.behaviour.smax_mappo import SmaxPPOConfig
from omiga.cli.main import build_parser, main
from omiga.config import REGISTERED, field_annotation, field_doc, field_range, flag_name
from omiga.errors import OmigaInputError
from omiga.train.fit import TrainConfig

ALGO_OF_CONFIG = {entry.config: name for name, entry in reversed(list(ALGORITHMS.items()))}  # first name wins
ALGO_CONFIGS = list(dict.fromkeys(entry.config for entry in ALGORITHMS.values()))
TRAINER_CONFIGS = {PPOConfig: ("Hopper-3x1", "happo"), MATD3Config: ("Hopper-3x1", "matd3"),
                   SmaxPPOConfig: ("smax-5m_vs_6m", "mappo")}


def _split(annotation: Any) -> tuple[Any, list[Any]]:
    if typing.get_origin(annotation) is Annotated:
        base, *meta = typing.get_args(annotation)
        inner, inner_meta = _split(base)
        return inner, inner_meta + meta
    return annotation, []


def invalid_values(annotation: Any) -> list[Any]:
    """Values just outside the declared range of ``annotation`` (and of the wrong kind)."""
    base, meta = _split(annotation)
    origin = typing.get_origin(base)
    if origin in (typing.Union, types.UnionType):
        return [v for arg in typing.get_args(base) if arg is not type(None) for v in invalid_values(arg)]
    if origin is Literal:
        return ["bogus"]
    if base is bool:
        return ["maybe"]
    if origin is tuple:
        short = [()] if any(isinstance(m, at.MinLen) and m.min_length > 0 for m in meta) else []
        return short + [(bad,) for bad in invalid_values(typing.get_args(base)[0])]
    if base is str:
        return [""] if any(isinstance(m, at.MinLen) for m in meta) else []
    step = 1 if base is int else 0.5
    values: list[Any] = []
    for m in meta:
        for attr, outside in (("gt", lambda b: [b, b - step]), ("ge", lambda b: [b - step]),
                              ("lt", lambda b: [b]), ("le", lambda b: [b + step])):
            bound = getattr(m, attr, None)
            if bound is not None:
                values += outside(bound)
    return values


def cli_text(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return "none" if value is None else str(value)


def cases(classes: list[type]) -> list[tuple[type, str, Any]]:
    return [(cls, f.name, bad) for cls in classes for f in dataclasses.fields(cls)
            for bad in invalid_values(field_annotation(cls, f.name))]


def _id(case: tuple[type, str, Any]) -> str:
    return f"{case[0].__name__}.{case[1]}={case[2]!r}"


def test_every_config_is_registered():
    assert set(ALGO_CONFIGS) | {TrainConfig} | set(TRAINER_CONFIGS) <= set(REGISTERED)


@pytest.mark.parametrize("cls", REGISTERED, ids=lambda c: c.__name__)
def test_every_field_documents_a_range(cls: type):
    for f in dataclasses.fields(cls):
        assert field_doc(cls, f.name), f"{cls.__name__}.{f.name} has no docstring"
        assert field_range(cls, f.name), f"{cls.__name__}.{f.name} declares no valid range"
        assert invalid_values(field_annotation(cls, f.name)) or typing.get_args(_split(field_annotation(cls, f.name))[0]) == (), \
            f"{cls.__name__}.{f.name}: no value outside its range could be derived"
        cls(**{f.name: f.default})  # the default is inside its own range


@pytest.mark.parametrize("case", cases(REGISTERED), ids=_id)
def test_python_construction_refuses_out_of_range(case: tuple[type, str, Any]):
    cls, name, bad = case
    with pytest.raises(OmigaInputError) as raised:
        cls(**{name: bad})
    message = str(raised.value)
    assert "\n" not in message
    assert message.startswith(f"{flag_name(name)}: must be"), message


def _assert_one_line_error(capsys, code: int, flag: str) -> None:
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith(f"omiga: error: {flag}:"), err


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exit_:  # argparse's syntax errors
        return int(exit_.code)


@pytest.mark.parametrize("case", cases(ALGO_CONFIGS + [TrainConfig]), ids=_id)
def test_train_cli_refuses_out_of_range(case, capsys, tmp_path: Path, monkeypatch):
    cls, name, bad = case
    monkeypatch.chdir(tmp_path)
    algo = ["--algo", ALGO_OF_CONFIG[cls]] if cls in ALGO_OF_CONFIG else []
    code = _run(["train", "--dataset", "missing.h5", *algo, flag_name(name), cli_text(bad)])
    _assert_one_line_error(capsys, code, flag_name(name))
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize("case", cases(list(TRAINER_CONFIGS)), ids=_id)
def test_behaviour_cli_refuses_out_of_range(case, capsys, tmp_path: Path):
    cls, name, bad = case
    out = tmp_path / "run"
    task, algo = TRAINER_CONFIGS[cls]
    code = _run(["behaviour", "train", "--task", task, "--steps", "10", "--out", str(out),
                 "--algo", algo, flag_name(name), cli_text(bad)])
    _assert_one_line_error(capsys, code, flag_name(name))
    assert not out.exists()


def _actions(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, (*path, name))
        else:
            yield path, action


def test_every_numeric_option_declares_a_range():
    """No plain ``type=int`` / ``type=float`` option: each one is a config field or a checked option."""
    unchecked = [f"{' '.join(path)} {action.option_strings}" for path, action in _actions(build_parser())
                 if action.type in (int, float)]
    assert not unchecked, unchecked


PLAIN_OPTIONS = [(path, action) for path, action in _actions(build_parser()) if hasattr(action.type, "annotation")]


@pytest.mark.parametrize("option", PLAIN_OPTIONS, ids=lambda o: f"{' '.join(o[0])} {o[1].option_strings[0]}")
def test_plain_options_refuse_out_of_range(option):
    path, action = option
    bad_values = invalid_values(action.type.annotation)
    assert bad_values
    for bad in bad_values:
        with pytest.raises(argparse.ArgumentTypeError, match="^must be "):
            action.type(cli_text(bad))


def test_plain_option_error_through_the_cli(capsys):
    _assert_one_line_error(capsys, _run(["datasets", "info", "x.h5", "--bins", "0"]), "--bins")


def test_resume_with_a_bad_change_writes_nothing(tmp_path: Path):
    from omiga.behaviour.common import resumed_config

    with pytest.raises(OmigaInputError, match="^--actor-lr: must be in"):
        resumed_config(PPOConfig(), {"actor_lr": 5.0}, tmp_path, step=10)
    assert not (tmp_path / "resumes.jsonl").exists()


def test_cross_field_checks():
    with pytest.raises(OmigaInputError, match="^--seeds: must be distinct"):
        TrainConfig(seeds=(1, 1))
    with pytest.raises(OmigaInputError, match="^--minibatches"):
        PPOConfig(num_envs=1, rollout_len=2, minibatches=3)
    with pytest.raises(OmigaInputError, match="unknown option"):
        omiga.algos.make_config("omiga", bogus=1)
