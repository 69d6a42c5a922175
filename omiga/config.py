"""Declared option ranges: every config field states its valid range next to its documentation.

A config is a frozen dataclass decorated with :func:`config_class`. Each field's annotation carries
its range (``annotated_types`` constraints, ``Literal`` choices) and the docstring right under the field
is its documentation::

    @config_class
    class ExampleConfig:
        tau: UnitInterval = 0.005
        \"\"\"Polyak rate of the target networks.\"\"\"

Validation is pydantic's (a well-kept library that reads exactly these annotations and already knows
tuples, optionals, literals and numeric bounds), run when the config is built, from Python and from the
CLI alike. A bad value raises :class:`omiga.errors.OmigaInputError` with one line in the flag's name::

    --tau: must be in (0, 1], got 2.0

The CLI (:mod:`omiga.cli.options`) turns every field into a flag whose help text shows its range, and
``tests/test_config_validation.py`` walks every field of every registered config with values outside
its range.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Annotated, Any, Literal, TypeVar

import annotated_types as at
import pydantic
from pydantic.dataclasses import dataclass as pydantic_dataclass

from omiga.errors import OmigaInputError

# ---------------------------------------------------------------------------------- common ranges
PositiveInt = Annotated[int, at.Ge(1)]
NonNegativeInt = Annotated[int, at.Ge(0)]
PositiveFloat = Annotated[float, at.Gt(0)]
NonNegativeFloat = Annotated[float, at.Ge(0)]
UnitInterval = Annotated[float, at.Interval(gt=0, le=1)]
"""(0, 1]: Polyak rates, fractions, learning rates."""
Discount = Annotated[float, at.Interval(ge=0, lt=1)]
"""[0, 1): a discount below 1 keeps bootstrapped values finite."""
Probability = Annotated[float, at.Interval(ge=0, le=1)]
Seed = Annotated[int, at.Interval(ge=0, lt=2**32)]
"""A JAX / numpy seed: an unsigned 32-bit integer."""
Seeds = Annotated[tuple[Seed, ...], at.MinLen(1)]
Widths = Annotated[tuple[PositiveInt, ...], at.MinLen(1)]
"""Hidden layer widths: one or more positive integers."""


def _resolve_compute_dtype(value: str) -> str:
    """'auto' becomes the dtype it means on this machine when the config is built, so that run folders,
    checkpoints and records state the dtype that was used."""
    if value != "auto":
        return value
    from omiga.devices import has_bf16_matrix_units

    return "bfloat16" if has_bf16_matrix_units() else "float32"


ComputeDtype = Annotated[Literal["auto", "float32", "bfloat16"], pydantic.AfterValidator(_resolve_compute_dtype)]
"""Matmul input dtype: 'float32', 'bfloat16' (float32 accumulation), or 'auto': bfloat16 where the device has
bf16 matrix units (:func:`omiga.devices.has_bf16_matrix_units`), float32 elsewhere."""
Activation = Literal["tanh", "relu"]
NonEmptyStr = Annotated[str, at.MinLen(1)]
PolicyDistribution = Literal["gaussian", "tanh-gaussian", "laplace"]
"""A continuous policy class (:mod:`omiga.nets.policies`): a Gaussian around tanh(mean), a tanh-squashed Gaussian, or
a Laplace around tanh(mean)."""
Compat = Literal["none", "lineage"]
"""A baseline's ``compat`` option: 'none' is the method as its paper defines it; 'lineage' reproduces the
defects of the public code behind the paper's baseline numbers (docs/algorithms/), and is not the method."""

REGISTERED: list[type] = []
"""Every config class built with :func:`config_class`, in definition order (the validation test walks it)."""

_T = TypeVar("_T")


def flag_name(field: str) -> str:
    """``q_lr`` -> ``--q-lr``: the name a field has on the command line and in errors."""
    return "--" + field.replace("_", "-")


def config_class(cls: type[_T]) -> type[_T]:
    """Make ``cls`` a frozen, validated config dataclass (see the module docstring)."""
    validated = pydantic_dataclass(frozen=True, config=pydantic.ConfigDict(
        use_attribute_docstrings=True, extra="forbid", arbitrary_types_allowed=False))(cls)
    pydantic_init = validated.__init__

    @functools.wraps(pydantic_init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        try:
            pydantic_init(self, *args, **kwargs)
        except pydantic.ValidationError as error:
            raise _one_line(validated, error, kwargs) from None

    validated.__init__ = __init__
    REGISTERED.append(validated)
    return validated


def config_replace(config: Any, **overrides: Any) -> Any:
    """``dataclasses.replace`` with one-line errors for unknown field names and out-of-range values."""
    names = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise OmigaInputError(type(config).__name__, f"unknown option(s) {', '.join(unknown)} (known: {', '.join(names)})")
    return dataclasses.replace(config, **overrides)


def field_doc(cls: type, name: str) -> str:
    """The docstring written under field ``name`` of config ``cls`` (or of the base class declaring it)."""
    for klass in cls.__mro__:
        info = getattr(klass, "__pydantic_fields__", {}).get(name)
        if info is not None and info.description:
            return info.description.strip()
    return ""


def field_annotation(cls: type, name: str) -> Any:
    """Field ``name``'s annotation with its constraints (``Annotated`` kept)."""
    return typing.get_type_hints(cls, include_extras=True)[name]


def field_range(cls: type, name: str) -> str | None:
    """Field ``name``'s valid range in words, e.g. ``in (0, 1]``; None when nothing is declared."""
    return describe_range(field_annotation(cls, name))


# ------------------------------------------------------------------------------- ranges in words
def _split(annotation: Any) -> tuple[Any, list[Any]]:
    """``Annotated[T, m1, m2]`` -> (T, [m1, m2]); anything else -> (annotation, [])."""
    if typing.get_origin(annotation) is Annotated:
        base, *meta = typing.get_args(annotation)
        inner, inner_meta = _split(base)
        return inner, inner_meta + list(meta)
    return annotation, []


def _number(value: Any) -> str:
    if isinstance(value, int) and value >= 2**16 and (value & (value - 1)) == 0:
        return f"2^{value.bit_length() - 1}"
    return repr(value)


def _bounds(meta: list[Any]) -> str | None:
    low = high = None
    for m in meta:
        for attr, kind in (("gt", "("), ("ge", "[")):
            if getattr(m, attr, None) is not None:
                low = (kind, getattr(m, attr))
        for attr, kind in (("lt", ")"), ("le", "]")):
            if getattr(m, attr, None) is not None:
                high = (kind, getattr(m, attr))
    if low and high:
        return f"in {low[0]}{_number(low[1])}, {_number(high[1])}{high[0]}"
    if low:
        return f"{'>' if low[0] == '(' else '>='} {_number(low[1])}"
    if high:
        return f"{'<' if high[0] == ')' else '<='} {_number(high[1])}"
    return None


def describe_range(annotation: Any) -> str | None:
    """A declared annotation's valid values in words (None: the annotation declares no range)."""
    base, meta = _split(annotation)
    origin = typing.get_origin(base)
    if origin is Literal:
        choices = typing.get_args(base)
        return repr(choices[0]) if len(choices) == 1 else "one of " + ", ".join(repr(v) for v in choices)
    if origin in (typing.Union, types.UnionType):   # e.g. a number or 'auto' (OMIGA's alpha), or none
        options = [describe_range(a) for a in typing.get_args(base) if a is not type(None)]
        if None in options:
            return None
        return " or ".join(options) + (", or none" if type(None) in typing.get_args(base) else "")
    if base is bool:
        return "true or false"
    if origin is tuple:
        element = describe_range(typing.get_args(base)[0])
        min_len = next((m.min_length for m in meta if isinstance(m, at.MinLen)), 0)
        if element is None:
            return None
        return f"a {'non-empty ' if min_len else ''}list of {element.replace('an integer', 'integers')}"
    bounds = _bounds(meta)
    if base is int:
        return f"an integer {bounds}" if bounds else None
    if base is float:
        return bounds
    if base is str and any(isinstance(m, at.MinLen) for m in meta):
        return "a non-empty string"
    return None


def _one_line(cls: type, error: pydantic.ValidationError, kwargs: dict[str, Any]) -> OmigaInputError:
    """The first problem of a pydantic error as ``--flag: must be <range>, got <value>``."""
    first = error.errors()[0]
    name = str(first["loc"][0]) if first["loc"] else ""
    if first["type"] == "unexpected_keyword_argument":
        known = ", ".join(f.name for f in dataclasses.fields(cls))
        return OmigaInputError(cls.__name__, f"unknown option '{name}' (known: {known})")
    value = kwargs.get(name, first.get("input"))
    expected = field_range(cls, name) or first["msg"].lower()
    return OmigaInputError(flag_name(name), f"must be {expected}, got {value!r}")
