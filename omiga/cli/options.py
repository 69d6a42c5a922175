"""Config fields as command-line flags, and the one-line argument errors of every ``omiga`` command.

A flag parses only the syntax of its value (a number, ``true``/``false``, ``none``, a comma-separated
list); its range is checked where the config is built (:mod:`omiga.config`), so the CLI and the Python
API accept exactly the same values and report a bad one with the same line.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Iterable
from typing import Any, Literal, NoReturn

import pydantic

from omiga.config import describe_range, field_annotation, field_doc, field_range, flag_name


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line, ``omiga: error: --flag: problem``, and exit 2."""

    def error(self, message: str) -> NoReturn:
        message = message.removeprefix("argument ")
        self.exit(2, f"omiga: error: {message} (see '{self.prog} --help')\n")


def _syntax(annotation: Any) -> Callable[[str], Any]:
    """The parser of a flag's text for a field of type ``annotation`` (ranges are the config's job)."""
    while typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        parsers = [_syntax(a) for a in options if a is not type(None)]

        def parse_union(text: str) -> Any:
            """The first option whose syntax reads the text (a number before a word: alpha 10 or 'auto')."""
            if type(None) in options and text.lower() == "none":
                return None
            for parser in parsers[:-1]:
                try:
                    return parser(text)
                except argparse.ArgumentTypeError:
                    pass
            return parsers[-1](text)
        return parse_union
    if origin is tuple:
        element = _syntax(typing.get_args(annotation)[0])
        return lambda text: tuple(element(x.strip()) for x in text.split(",") if x.strip())
    if annotation is bool:
        return parse_bool
    if annotation in (int, float):
        return _number(annotation)
    if origin is Literal or annotation is str:
        return str
    raise TypeError(f"no flag syntax for {annotation!r}")


def _number(kind: type) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return kind(text)
        except ValueError:
            word = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {word}, got '{text}'") from None
    return parse


def checked(annotation: Any) -> Callable[[str], Any]:
    """A flag type for a plain command-line option (one that is not a config field) with a declared
    range, e.g. ``type=checked(PositiveInt)``: parsed, then checked as a config field would be."""
    parse, adapter, expected = _syntax(annotation), pydantic.TypeAdapter(annotation), describe_range(annotation)

    def parse_checked(text: str) -> Any:
        value = parse(text)
        try:
            return adapter.validate_python(value)
        except pydantic.ValidationError:
            raise argparse.ArgumentTypeError(f"must be {expected}, got {value!r}") from None

    parse_checked.annotation = annotation  # type: ignore[attr-defined]  # read by the validation test
    return parse_checked


def parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got '{text}'")


def flag_help(cls: type, name: str, default: Any = dataclasses.MISSING) -> str:
    """A field's help text: its documentation, valid range and default."""
    doc = " ".join(field_doc(cls, name).split())
    parts = [doc.rstrip(".") + "." if doc else name, f"Range: {field_range(cls, name)}."]
    if default is not dataclasses.MISSING:
        parts.append(f"Default: {default!r}.")
    return " ".join(parts).replace("%", "%%")


def add_config_flags(group: argparse._ActionsContainer, classes: Iterable[type], prefix: str,
                     aliases: dict[str, tuple[str, ...]] | None = None, show_defaults: bool = True) -> None:
    """Add a flag for every field of the config classes; a name several classes share is one flag.

    Values land in ``args.<prefix><field>`` and default to None, so :func:`given` returns only the
    fields the user set; ``aliases`` adds extra flag names for a field (e.g. ``--out`` for ``out_dir``).
    Where classes document a shared field differently (e.g. each baseline's ``compat``), the help text
    gives each class's meaning.
    """
    owners: dict[str, list[type]] = {}
    for cls in classes:
        for f in dataclasses.fields(cls):
            owners.setdefault(f.name, []).append(cls)
    for name, classes_of in owners.items():
        first = classes_of[0]
        default = next(f.default for f in dataclasses.fields(first) if f.name == name)
        help_text = flag_help(first, name, default if show_defaults else dataclasses.MISSING)
        meanings = list(dict.fromkeys(" ".join(field_doc(cls, name).split()) for cls in classes_of))
        if len(meanings) > 1:
            help_text = f"Range: {field_range(first, name)}. " + " ".join(
                f"{cls.__name__}: {' '.join(field_doc(cls, name).split())}" for cls in classes_of).replace("%", "%%")
        names = [flag_name(name), *(aliases or {}).get(name, ())]
        group.add_argument(*names, dest=prefix + name, type=_syntax(field_annotation(first, name)),
                           default=None, metavar=name.upper(), help=help_text)


def given(args: argparse.Namespace, prefix: str) -> dict[str, Any]:
    """The config fields set on the command line (flags added by :func:`add_config_flags`)."""
    return {k[len(prefix):]: v for k, v in vars(args).items() if k.startswith(prefix) and v is not None}
