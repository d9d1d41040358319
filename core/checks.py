"""Checks of option values: their type and range (FitOptions, RefitOptions, ExtractOptions), and their
type as read from json (TrainConfig, DecoderConfig, registration parameters)."""
from __future__ import annotations

from numbers import Integral, Real
from types import NoneType, UnionType
from typing import get_args, get_origin, get_type_hints


def refuse_wrong_types(options) -> None:
    """A ValueError naming the options' fields declared int, float or bool (alone, in a union
    with None or in a tuple) that hold another type: steps=3.0 would fail in range() only after
    the work before it, a string in the range checks (call this first)."""
    kinds = get_type_hints(type(options))
    wrong = [f"{name}={getattr(options, name)!r} (must be {describe_type(kind)})" for name, kind in kinds.items()
             if _numeric(kind) and not fits_type(getattr(options, name), kind)]
    if wrong:
        raise ValueError(f"{type(options).__name__}: {', '.join(wrong)}")


def _numeric(kind) -> bool:
    """Whether an annotation is made of int, float and bool alone (`int | None` and
    `tuple[int, int, int]` too): the fields refuse_wrong_types checks."""
    if get_origin(kind) in (UnionType, tuple):
        options = get_args(kind)
        return all(option is NoneType or _numeric(option) for option in options)
    return kind in (int, float, bool)


def refuse_out_of_range(options, checks: dict[str, bool], rule: str) -> None:
    """A ValueError naming the options' fields whose check failed, with the rule they break."""
    bad = [f"{name}={getattr(options, name)!r}" for name, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"{type(options).__name__} out of range: {', '.join(bad)} ({rule})")


def fits_type(value, kind) -> bool:
    """Whether `value` is of the annotated type `kind`; integers count as floats, booleans as
    neither (True would pass as an int), numpy's integers and floats as Python's, a list as a
    tuple."""
    if get_origin(kind) is UnionType:
        return any(fits_type(value, option) for option in get_args(kind))
    if get_origin(kind) is tuple:
        options = get_args(kind)
        return isinstance(value, (tuple, list)) and len(value) == len(options) and all(map(fits_type, value, options))
    if isinstance(value, bool):
        return kind is bool
    return isinstance(value, {float: Real, int: Integral}.get(kind, kind))


def describe_type(kind) -> str:
    if get_origin(kind) is UnionType:
        return " or ".join(describe_type(option) for option in get_args(kind))
    if get_origin(kind) is tuple:
        return f"a list of {len(get_args(kind))} numbers"
    return {int: "an integer", float: "a number", bool: "a boolean", str: "a string", NoneType: "null"}[kind]
