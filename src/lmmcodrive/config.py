"""Configuration: frozen dataclasses with documented defaults, one per subsystem, nested in ``ExperimentConfig``.

YAML files hold overrides only. Unknown keys and values of the wrong type are ``ConfigError`` naming the dotted path
(``routing.spacng: unknown key; known: smooth_order, smooth_window, spacing``). ``to_dict`` gives the resolved
config that is saved with each run.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from lmmcodrive.errors import ConfigError

T = TypeVar("T")


@dataclass(frozen=True)
class MapConfig:
    """Road network.

    Attributes:
        name: built-in town name, a name in ``$LMMCODRIVE_MAPS``, or a path to an ``.xodr`` file.
        step: centreline sampling step when loading [m].
    """

    name: str = "gridtown"
    step: float = 1.0


@dataclass(frozen=True)
class RoutingConfig:
    """Route polylines.

    Attributes:
        spacing: spacing of route points [m].
        smooth_window: Savitzky-Golay window [m].
        smooth_order: Savitzky-Golay polynomial order.
    """

    spacing: float = 1.0
    smooth_window: float = 7.0
    smooth_order: int = 3


@dataclass(frozen=True)
class PreviewConfig:
    """The map preview of ``lmmcodrive run``.

    Attributes:
        trips: number of random trips routed and drawn.
        seed: seed of the trip sampler.
        min_trip: shortest straight-line distance between trip end points [m].
    """

    trips: int = 8
    seed: int = 0
    min_trip: float = 80.0


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run needs; each field is one subsystem."""

    map: MapConfig = field(default_factory=MapConfig)
    routing: RoutingConfig = field(default_factory=RoutingConfig)
    preview: PreviewConfig = field(default_factory=PreviewConfig)


def to_dict(config: Any) -> dict[str, Any]:
    """The config as plain nested dicts (for YAML/JSON)."""
    return dataclasses.asdict(config)


def _check_value(value: Any, annotation: Any, path: str) -> Any:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(annotation):
            if option is type(None) and value is None:
                return None
            try:
                return _check_value(value, option, path)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: {value!r} is not of type {annotation}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        (item,) = typing.get_args(annotation)[:1] or (Any,)
        return tuple(_check_value(v, item, f"{path}[{i}]") for i, v in enumerate(value))
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if annotation in (str, bool) and not isinstance(value, annotation):
        raise ConfigError(f"{path}: expected {annotation.__name__}, got {value!r}")
    return value


def apply_overrides(config: T, overrides: dict[str, Any] | None, path: str = "") -> T:
    """A copy of ``config`` with ``overrides`` (nested mapping) applied; strict about keys and types."""
    if not overrides:
        return config
    if not isinstance(overrides, dict):
        raise ConfigError(f"{path or '<root>'}: expected a mapping, got {overrides!r}")
    hints = typing.get_type_hints(type(config))
    names = {f.name for f in dataclasses.fields(config)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        dotted = f"{path}.{key}" if path else str(key)
        if key not in names:
            raise ConfigError(f"{dotted}: unknown key; known: {', '.join(sorted(names))}")
        current = getattr(config, key)
        if dataclasses.is_dataclass(current):
            changes[key] = apply_overrides(current, value, dotted)
        else:
            changes[key] = _check_value(value, hints[key], dotted)
    return dataclasses.replace(config, **changes)


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> ExperimentConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``overrides`` (e.g. from CLI flags)."""
    config = ExperimentConfig()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such config file")
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from exc
        try:
            config = apply_overrides(config, data or {})
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    return apply_overrides(config, overrides)
