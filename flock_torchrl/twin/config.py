"""Building the twin's config dataclasses from YAML files and `key=value` overrides.

`load_config(FleetConfig, "conf/twin/fleet.yaml", ["n_agents=3", "vehicle.model=hummingbird"])`
reads the file, applies the overrides (values parsed as YAML), and builds the dataclass; each
dataclass validates itself in `__post_init__`, so a bad value fails here, before any work,
with a message that names it. Unknown keys are errors too.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from flock_torchrl.fields import check_fields, reports_errors
from flock_torchrl.twin.scale import TwinConfigError

T = TypeVar("T")


def parse_overrides(overrides: list[str]) -> dict[str, Any]:
    """`["a.b=1", "c=[1, 2]"]` -> `{"a": {"b": 1}, "c": [1, 2]}`."""
    tree: dict[str, Any] = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise TwinConfigError(f"override {item!r} must look like key=value")
        node = tree
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise TwinConfigError(f"override {item!r} sets inside a non-mapping key")
        node[leaf] = yaml.safe_load(text)
    return tree


def merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def build(cls: type[T], values: dict[str, Any], prefix: str = "") -> T:
    """The dataclass `cls` from a nested dict; nested dataclass fields from nested dicts."""
    if not isinstance(values, dict):
        raise TwinConfigError(f"{prefix or 'config'} must be a mapping, got {values!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise TwinConfigError(f"unknown config key(s) {[prefix + k for k in unknown]}; "
                              f"known: {sorted(known)}")
    kwargs = {}
    for name, value in values.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = build(hint, value, f"{prefix}{name}.")
        else:
            kwargs[name] = value
    check_fields(cls, {k: v for k, v in values.items() if not dataclasses.is_dataclass(hints[k])},
                 TwinConfigError, prefix)
    if prefix and "config_key" in inspect.signature(cls).parameters:
        kwargs["config_key"] = prefix[:-1]  # errors in its own validation name its key
    try:
        return cls(**kwargs)
    except TypeError as error:
        raise TwinConfigError(f"{prefix or cls.__name__}: {error}") from error


def load_config(cls: type[T], path: str | Path | None = None,
                overrides: list[str] | None = None) -> T:
    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise TwinConfigError(f"config file {str(path)!r} does not exist")
        values = yaml.safe_load(path.read_text()) or {}
    return build(cls, merge(values, parse_overrides(overrides or [])))


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def config_from_cli(cls: type[T], prog: str, description: str, example: str,
                    argv: list[str] | None = None) -> T:
    """`cls` from `--config FILE` and `key=value` overrides on the command line of `prog`."""
    import argparse

    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", default=None, help=f"YAML file, e.g. conf/twin/{example}")
    parser.add_argument("overrides", nargs="*", help="key=value overrides")
    args = parser.parse_args(argv)
    return load_config(cls, args.config, args.overrides)


def run_until_stopped(process, ports_key: str) -> dict:
    """Print `process.ports` as `{ports_key: ...}` (the harness reads it), run it until it ends
    or SIGINT / SIGTERM sets `stop_requested`, and return its summary."""
    import json
    import signal

    def stop(*_):
        process.stop_requested = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(json.dumps({ports_key: process.ports}), flush=True)
    return process.run()


# `main` of a twin command, with a `TwinConfigError` as one `<prog>: error: ...` line, exit 2
reports_config_errors = reports_errors(TwinConfigError)
