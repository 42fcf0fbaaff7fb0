"""Settings checked against their dataclass annotations, so that a value of the wrong type is
named (`key=value must be ...`) before any work, instead of failing deep inside a run."""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import types
import typing
from pathlib import Path
from typing import Any, Callable


def field_problems(cls: type, values: dict[str, Any], prefix: str = "",
                   finite: bool = False) -> list[str]:
    """`key=value must be ...` for each entry of `values` that does not fit its annotation in the
    dataclass `cls` (nested dataclasses from nested dicts or instances). Floats may not be NaN,
    and with `finite` not infinite either; an int is a float, a bool is neither."""
    hints = _hints(cls)
    problems = []
    for name, value in values.items():
        if name not in hints:
            continue  # unknown keys are the caller's to name
        hint, key = hints[name], f"{prefix}{name}"
        if dataclasses.is_dataclass(hint) and isinstance(value, (dict, hint)):
            nested = value if isinstance(value, dict) else instance_values(value)
            problems += field_problems(hint, nested, f"{key}.", finite)
        elif not _fits(value, hint, finite):
            problems.append(f"{key}={value!r} must be {_describe(hint, finite)}")
    return problems


def check_fields(cls: type, values: dict[str, Any], error: type[Exception], prefix: str = "",
                 finite: bool = False) -> None:
    """Raise `error` naming the first of `field_problems`."""
    problems = field_problems(cls, values, prefix, finite)
    if problems:
        raise error(problems[0])


def instance_values(instance: Any) -> dict[str, Any]:
    return {f.name: getattr(instance, f.name) for f in dataclasses.fields(instance)}


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _members(hint: Any) -> tuple[Any, ...] | None:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return typing.get_args(hint)
    return None


def _fits(value: Any, hint: Any, finite: bool) -> bool:
    members = _members(hint)
    if members is not None:
        return any(_fits(value, member, finite) for member in members)
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return (isinstance(value, (int, float)) and not isinstance(value, bool)
                and not math.isnan(value) and (not finite or math.isfinite(value)))
    if hint is str:
        return isinstance(value, str)
    origin = typing.get_origin(hint)
    if origin in (list, tuple):
        args = typing.get_args(hint)
        return isinstance(value, (list, tuple)) and (
            not args or all(_fits(v, args[0], finite) for v in value))
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    if dataclasses.is_dataclass(hint):
        return isinstance(value, (hint, dict))  # a dict: the dataclass builds it
    return True  # an annotation this check does not read


def _describe(hint: Any, finite: bool) -> str:
    members = _members(hint)
    if members is not None:
        named = [_describe(m, finite) for m in members if m is not type(None)]
        return ("null or " if type(None) in members else "") + " or ".join(named)
    number = "a finite number" if finite else "a number"
    names = {bool: "true or false", int: "an integer", float: number, str: "a string"}
    if hint in names:
        return names[hint]
    origin = typing.get_origin(hint)
    if origin in (list, tuple):
        args = typing.get_args(hint)
        plural = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}
        return f"a list of {plural.get(args[0], _describe(args[0], finite))}" if args else "a list"
    if origin is dict or hint is dict:
        return "a mapping"
    return getattr(hint, "__name__", str(hint))


def reports_errors(*errors: type[Exception]) -> Callable[[Callable], Callable]:
    """A command's `main` with any of `errors` printed as one `<prog>: error: ...` line and exit
    status 2, as argparse ends on a bad flag, instead of a traceback (under `hydra.main`, put it
    below: the error is the job's)."""
    def decorate(main: Callable) -> Callable:
        @functools.wraps(main)
        def wrapped(*args, **kwargs):
            try:
                return main(*args, **kwargs)
            except errors as error:
                print(f"{Path(sys.argv[0]).name}: error: {error}", file=sys.stderr)
                raise SystemExit(2) from None
        return wrapped
    return decorate
