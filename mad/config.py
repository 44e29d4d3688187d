"""Typed dataclass configs: YAML presets and ``key=value`` overrides on top, validated with clear errors.

Every config in the project is a (nested) dataclass; this module only knows how to build, override, validate and
save them. Each dataclass validates its own fields in ``__post_init__`` with :func:`check_range` and
:func:`check_choice`, so a bad value fails at load time with the field name and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")

PRESET_DIR = Path(__file__).parent / "configs"


class ConfigError(ValueError):
    """A config value is missing, unknown, of the wrong type or out of range."""


def check_range(name: str, value: float, low: float | None = None, high: float | None = None) -> None:
    """Raise :class:`ConfigError` unless ``low <= value <= high`` (either bound may be None)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if value != value:  # NaN
        raise ConfigError(f"{name} must be a finite number, got NaN")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        raise ConfigError(f"{name}={value!r} is out of range; allowed [{lo}, {hi}]")


def check_interval(name: str, value: tuple[float, float], low: float | None = None, high: float | None = None) -> None:
    """Check a ``(min, max)`` pair: both ends inside the range and ``min <= max``."""
    if len(value) != 2:
        raise ConfigError(f"{name} must be a (min, max) pair, got {value!r}")
    check_range(f"{name}[0]", value[0], low, high)
    check_range(f"{name}[1]", value[1], low, high)
    if value[0] > value[1]:
        raise ConfigError(f"{name}={tuple(value)!r}: min must not exceed max")


def check_bool(name: str, value: Any, optional: bool = False) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a bool (or None where ``optional``): dataclass configs built
    in code bypass the YAML loader's type check, and a string like ``"false"`` would read as true."""
    if not isinstance(value, bool) and not (optional and value is None):
        raise ConfigError(f"{name} must be true{', false or null' if optional else ' or false'}, got {value!r}")


def check_choice(name: str, value: Any, choices: typing.Iterable[Any]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f"{name}={value!r} is not allowed; choose one of {', '.join(map(str, choices))}")


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, annotation: Any, path: str) -> Any:
    """Convert a YAML/override value to the annotated field type, or raise naming ``path``."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{path} must be a mapping of {annotation.__name__} fields, got {value!r}")
        return from_dict(annotation, value, path)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, path)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if errors else f"{path}: cannot convert {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path} must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin is typing.Literal:
        check_choice(path, value, args)
        return value
    if annotation is float:
        if isinstance(value, str):  # YAML 1.1 reads exponent forms without a dot ("3e-4") as strings
            try:
                number = float(value)
            except ValueError:
                raise ConfigError(f"{path} must be a number, got {value!r}") from None
            if not math.isfinite(number):
                raise ConfigError(f"{path} must be a finite number, got {value!r}")
            return number
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if annotation is bool:
        check_bool(path, value)
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], path: str = "") -> T:
    """Build dataclass ``cls`` from a nested dict; unknown keys are errors, missing keys take defaults."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f" in {path}" if path else ""
        raise ConfigError(f"unknown config key(s){where}: {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    kwargs = {key: _coerce(value, hints[key], f"{path}.{key}" if path else key) for key, value in data.items()}
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples become lists) suitable for YAML/JSON."""

    def convert(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: convert(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [convert(v) for v in value]
        return value

    return convert(cfg)


def apply_overrides(cfg: T, overrides: typing.Sequence[str]) -> T:
    """Return a copy of ``cfg`` with ``a.b.c=value`` overrides applied (values parsed as YAML)."""
    data = to_dict(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (for example env.n_envs=64)")
        key, raw = item.split("=", 1)
        keys = key.strip().split(".")
        node = data
        for depth, name in enumerate(keys[:-1]):
            if not isinstance(node.get(name), dict):
                raise ConfigError(f"unknown config key {'.'.join(keys[: depth + 1])!r} in override {item!r}")
            node = node[name]
        if keys[-1] not in node:
            known = ", ".join(sorted(node))
            raise ConfigError(f"unknown config key {key!r} in override {item!r}; known here: {known}")
        value = yaml.safe_load(raw)
        if isinstance(node[keys[-1]], str) and not isinstance(value, str):
            value = raw.strip()  # a string key takes the text as written (YAML 1.1 reads off / no / on as booleans)
        node[keys[-1]] = value
    return from_dict(type(cfg), data)


def load_config(cls: type[T], preset: str | Path | None = None, overrides: typing.Sequence[str] = ()) -> T:
    """Defaults of ``cls``, then a YAML preset (a path or a name in ``mad/configs``), then overrides. A preset may
    start from another with a top-level ``extends: NAME`` (resolved first, then overlaid by the rest)."""
    cfg = cls()
    if preset is not None:
        data, source = _preset_data(preset)
        cfg = from_dict(cls, _merge(to_dict(cfg), data, source))
    return apply_overrides(cfg, overrides)


def _preset_path(preset: str | Path) -> Path:
    path = Path(preset)
    if not path.suffix:
        path = PRESET_DIR / f"{preset}.yaml"
    if not path.is_file():
        available = ", ".join(
            sorted(str(p.relative_to(PRESET_DIR).with_suffix("")) for p in PRESET_DIR.rglob("*.yaml"))
        )
        raise ConfigError(f"preset {str(preset)!r} not found; available presets: {available}")
    return path


def _preset_data(preset: str | Path, seen: tuple[str, ...] = ()) -> tuple[dict[str, Any], str]:
    """A preset's keys with its ``extends`` chain applied (nested dicts merged), and its file name."""
    path = _preset_path(preset)
    if str(path) in seen:
        raise ConfigError(f"preset {str(preset)!r} extends itself (through {' -> '.join(seen)})")
    data = yaml.safe_load(path.read_text()) or {}
    parent = data.pop("extends", None)
    if parent is None:
        return data, str(path)
    base, _ = _preset_data(parent, (*seen, str(path)))
    return _overlay(base, data), str(path)


def _overlay(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        out[key] = _overlay(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _merge(base: dict[str, Any], update: dict[str, Any], source: str) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if key not in base:
            raise ConfigError(f"unknown config key {key!r} in {source}; known: {', '.join(sorted(base))}")
        out[key] = (
            _merge(base[key], value, source) if isinstance(value, dict) and isinstance(base[key], dict) else value
        )
    return out


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML (the file that sits beside every run)."""
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
