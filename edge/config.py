"""A generic typed-TOML loader: frozen dataclasses built from parsed TOML, validated on load.

Every error names the field (``section.field``), the value and what is allowed. The loader
knows no schema: the application's profile (``app.profile``) and each driver's own section
(``drivers/<device>/config.py``) are dataclasses, and ``build`` turns a TOML table into one.
Supported field types: ``bool``, ``int``, ``float`` (finite), ``str``, ``Literal[...]``,
unions of those, ``tuple[T, ...]``, ``dict`` (a table kept as is), ``Any`` and nested
dataclasses. A field named ``path`` is never read from the table (it records the file).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from edge.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the edge group installs tomli on 3.10
    import tomli as tomllib


def require(where: str, ok: bool, value: object, allowed: str) -> None:
    """``ConfigError`` "``where`` = ``value`` is not allowed; allowed: ``allowed``" unless ok."""
    if not ok:
        raise ConfigError(f"{where} = {value!r} is not allowed; allowed: {allowed}")




def convert(where: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = typing.get_args(tp)
        # True == 1 in Python: a boolean matches only a boolean literal.
        if value not in allowed or (isinstance(value, bool)
                                    and not any(isinstance(a, bool) for a in allowed)):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: {list(allowed)}")
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(tp):
            try:
                return convert(where, value, arg)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError("; ".join(errors))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value
        ):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a string")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a list")
        return tuple(convert(f"{where}[{i}]", v, args[0]) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a table")
        return dict(value)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return build(where, tp, value)
    raise TypeError(f"edge.config cannot convert {where} to {tp!r}")  # a bug here, not in a profile


def build(where: str, cls: type, table: Any) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(f"[{where}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "path"}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        name = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"unknown field {name!r}; allowed in [{where or 'top level'}]:"
                          f" {sorted(fields)}")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{where}.{name}" if where else name
        if name in table:
            kwargs[name] = convert(sub, table[name], hints[name])
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing required field {sub!r}")
    return cls(**kwargs)


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """Parse the TOML file ``path``; ``ConfigError`` naming ``what`` and the problem."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc.strerror}; check the path") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {path} is not valid TOML: {exc}") from None
