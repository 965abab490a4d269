"""Typed dataclass configs: build from plain dicts (YAML), validate, override, dump.

Every component declares one ``@dataclass`` of its settings next to its code. This module turns nested
dicts into those dataclasses with strict validation: unknown keys are rejected with the nearest valid
name, values are type-checked (``int`` where an int is expected, ``float`` accepts ints, ``Literal``
choices are enforced; also lists, tuples, optional values and nested sections), and the error names
the full dotted path of the offending field.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
import typing
from typing import Any, Literal, Union, get_args, get_origin

import yaml


class _ConfigLoader(yaml.SafeLoader):
    """SafeLoader that reads ``1e-4`` as a float (YAML 1.1 needs a dot: ``1.0e-4``)."""


_ConfigLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def load_yaml(text: str):
    """Parse config YAML (safe; scientific notation without a dot is a float)."""
    return yaml.load(text, Loader=_ConfigLoader)


class ConfigError(ValueError):
    """A config value or key is invalid; the message names the dotted path and what was expected."""


# Scalar types: (does the value fit, what the error says was expected).
_SCALARS: dict[type, tuple[typing.Callable[[Any], bool], str]] = {
    bool: (lambda v: isinstance(v, bool), "true/false"),
    int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
    str: (lambda v: isinstance(v, str), "a string"),
}


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, path: str) -> Any:
    """``value`` checked against (and, for floats and sequences, converted to) type ``tp``."""
    origin, args = get_origin(tp), get_args(tp)
    if tp is Any:
        return value
    if tp in _SCALARS:
        fits, expected = _SCALARS[tp]
        if not fits(value):
            raise ConfigError(f"{path}: expected {expected}, got {value!r}")
        return float(value) if tp is float else value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(value, arg, path)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: expected {' or '.join(_type_name(a) for a in args)}, got {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{path}: expected {_type_name(tp)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping for section {tp.__name__}, got {value!r}")
        return from_dict(tp, value, path)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:  # fixed length, one type per item
            if len(args) != len(value):
                raise ConfigError(f"{path}: expected {len(args)} items, got {len(value)}")
        else:
            args = (args[0] if args else Any,) * len(value)
        items = [_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        key_type, value_type = args or (Any, Any)
        return {_convert(k, key_type, f"{path}"): _convert(v, value_type, f"{path}.{k}") for k, v in value.items()}
    raise ConfigError(f"{path}: unsupported config type {tp!r}")


def from_dict(cls: type, data: dict, path: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``; missing keys keep their defaults."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in data.items():
        where = f"{path}.{key}" if path else str(key)
        if key not in fields:
            close = difflib.get_close_matches(str(key), fields, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"{where}: unknown key{hint}; valid keys of {cls.__name__}: {', '.join(fields)}")
        kwargs[key] = _convert(value, hints[key], where)
    try:
        obj = cls(**kwargs)
    except TypeError as exc:  # a required field without default was not given
        raise ConfigError(f"{path or cls.__name__}: {exc}") from None
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ValueError as exc:
            raise ConfigError(f"{path or cls.__name__}: {exc}") from None
    return obj


def require_at_least(obj: Any, minimum: float, *names: str, strict: bool = False) -> None:
    """For a ``validate()``: a ValueError naming the first field of ``names`` below ``minimum`` (with
    ``strict``: not above it) and its value."""
    for name in names:
        value = getattr(obj, name)
        if value < minimum or (strict and value == minimum):
            raise ValueError(f"{name}: expected {'>' if strict else '>='} {minimum}, got {value!r}")


def to_dict(obj: Any) -> Any:
    """Plain, YAML-safe representation of a (nested) dataclass config."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``section.key=value`` overrides (value parsed as YAML) to a nested dict, in place. A number
    names an entry of a list (``run.eval_datasets.0.path=/data/ace``): one field of it changes, so a
    command line without spaces can move a list entry (a RayJob entrypoint cannot quote)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected KEY=VALUE, e.g. regressor.optim.epochs=3")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for part in parts[:-1]:
            node = _override_child(node, part, item)
        if isinstance(node, list):
            node[_list_index(node, parts[-1], item)] = load_yaml(raw)
        else:
            node[parts[-1]] = load_yaml(raw)
    return data


def _list_index(node: list, part: str, item: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ConfigError(f"--set {item}: '{part}' is not an entry of a list of {len(node)}")
    return int(part)


def _override_child(node, part: str, item: str):
    child = node[_list_index(node, part, item)] if isinstance(node, list) else node.setdefault(part, {})
    if not isinstance(child, (dict, list)):
        raise ConfigError(f"--set {item}: '{part}' is a value, not a section")
    return child


def merge(base: dict, update: dict) -> dict:
    """Recursive dict merge (``update`` wins); used for preset inheritance."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def dump_yaml(obj: Any) -> str:
    return yaml.safe_dump(to_dict(obj), sort_keys=False)
