"""Experiment files: a base config and a grid of axes; a cell is one episode at one value of every axis.

An experiment file (YAML)::

    name: paper                      # optional; names the run directory
    base:                            # overrides in the schema of --config
      map: {name: Town10HD}
      planner: {name: admm}
    grid:                            # axes; a cell takes one value of each
      methods: [fcfs, df, hungarian]
      groupings: [manhattan, all, none]
      episodes: 1-4                  # a list, or ranges as on the command line
      planner.penalty: [50.0, 100.0] # any dotted config key is an axis too
      fleet:                         # a linked axis: each value sets several keys together
        - {fleet.vehicles: 10, demand.request_points: 40}
        - {fleet.vehicles: 50, demand.request_points: 200}

The named axes are ``maps``, ``vehicles``, ``methods``, ``groupings``, ``planners`` and ``episodes`` (singular
forms too). A cell's directory, ``episodes/<name>``, is named by the axes that vary, method and episode last
(``Town04-50cav-df-ep1``), so a comparison of methods x episodes keeps today's names (``df-ep1``).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from lmmcodrive.config import ExperimentConfig, apply_overrides, apply_values, parse_episodes, to_dict
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.setup import validate
from lmmcodrive.files import read_yaml
from lmmcodrive.lmm.client import redact_url

#: axis name in a file -> dotted config key
AXES = {
    "maps": "map.name",
    "map": "map.name",
    "vehicles": "fleet.vehicles",
    "fleet_sizes": "fleet.vehicles",
    "methods": "schedule.methods",
    "method": "schedule.methods",
    "groupings": "planner.grouping",
    "grouping": "planner.grouping",
    "planners": "planner.name",
    "planner": "planner.name",
    "episodes": "episode.episodes",
    "episode": "episode.episodes",
}


@dataclass(frozen=True)
class Cell:
    """One episode of the grid: the value of every axis (``values``: dotted key -> value), its directory name
    and its config (one method, one episode)."""

    name: str
    values: dict[str, Any]
    config: ExperimentConfig

    @property
    def method(self) -> str:
        return self.config.schedule.methods[0]

    @property
    def episode(self) -> int:
        return self.config.episode.episodes[0]


@dataclass(frozen=True)
class Experiment:
    """A base config and the grid's axes (each a list of values; a value is a mapping dotted key -> value)."""

    name: str
    base: ExperimentConfig
    axes: dict[str, list[dict[str, Any]]]
    source: dict

    def size(self) -> int:
        """The number of cells, without building them."""
        return math.prod(len(v) for v in self.axes.values())

    def cells(self) -> list[Cell]:
        """Every combination of the axes' values, in the grid's order (the last axis varies fastest), with the
        method and episode axes innermost so that a map's cells run together (built once, then kept)."""
        return self._cells

    @functools.cached_property
    def _cells(self) -> list[Cell]:
        return list(self.iter_cells())

    def iter_cells(self):
        """The cells of ``cells()`` one at a time, as they are built (a dry run of a large grid prints as it goes);
        ``ConfigError`` where two would share a directory, when the second is reached."""
        inner = {"schedule.methods": 1, "episode.episodes": 2}
        order = sorted(self.axes, key=lambda a: inner.get(a, 0))
        varying = {a for a in order if len(self.axes[a]) > 1}
        seen: dict[str, dict] = {}
        for combo in itertools.product(*(self.axes[a] for a in order)):
            values: dict[str, Any] = {}
            for part in combo:
                values.update(part)
            config = apply_values(self.base, values)
            name = _cell_name(order, combo, varying, config)
            if name in seen:
                raise ConfigError(f"grid: two cells would share the directory {name!r} ({seen[name]} and {values})")
            seen[name] = values
            yield Cell(name, values, config)


def _token(key: str, value: Any) -> str:
    if key == "map.name":
        text = Path(str(value)).stem
    elif key == "fleet.vehicles":
        text = f"{value}cav"
    elif key == "episode.episodes":
        text = f"ep{value}"
    elif key in ("schedule.methods", "planner.grouping", "planner.name"):
        text = str(value)
    else:
        text = f"{key.rsplit('.', 1)[-1]}{value}"
    return re.sub(r"[^A-Za-z0-9_.+=]+", "_", text)


def _cell_name(order, combo, varying, config: ExperimentConfig) -> str:
    parts = []
    for axis, part in zip(order, combo, strict=True):
        if axis in varying and axis not in ("schedule.methods", "episode.episodes"):
            named = [(k, v) for k, v in part.items() if k not in ("schedule.methods", "episode.episodes")]
            parts.extend(_token(k, v) for k, v in named[:1])  # a linked axis is named by its first key
    parts += [
        _token("schedule.methods", config.schedule.methods[0]),
        _token("episode.episodes", config.episode.episodes[0]),
    ]
    return "-".join(parts)


def _episodes(value: Any) -> list[int]:
    if isinstance(value, int):
        return [value]
    if isinstance(value, str):
        try:  # the command line's parser, same messages
            return list(parse_episodes(value))
        except ConfigError as exc:
            raise ConfigError(f"grid.episodes: {exc}") from None
    if isinstance(value, list) and all(isinstance(v, int) for v in value):
        return list(value)
    raise ConfigError(f"grid.episodes: expected a list of episode numbers or a range like 1-4, got {value!r}")


def _axis(name: str, raw: Any) -> tuple[str, list[dict[str, Any]]]:
    key = AXES.get(name, name)
    if key == "episode.episodes":
        return key, [{key: e} for e in _episodes(raw)]
    values = raw if isinstance(raw, list) else [raw]
    if not values:
        raise ConfigError(f"grid.{name}: empty axis")
    if all(isinstance(v, dict) for v in values):  # a linked axis
        out = []
        for v in values:
            out.append({AXES.get(k, k): (v[k] if AXES.get(k, k) != "episode.episodes" else int(v[k])) for k in v})
        return name, out
    if "." not in key:
        raise ConfigError(
            f"grid.{name}: unknown axis; name one of {', '.join(sorted(set(AXES)))} or a dotted config key "
            "(e.g. planner.rho)"
        )
    return key, [{key: v} for v in values]


def experiment_from_dict(data: Any, name: str = "experiment") -> Experiment:
    """Parse an experiment mapping (``base``, ``grid``, optional ``name``); every cell's config is checked."""
    if not isinstance(data, dict):
        raise ConfigError("experiment file: expected a mapping with base: and grid:")
    unknown = set(data) - {"name", "base", "grid", "description"}
    if unknown:
        raise ConfigError(f"experiment file: unknown key(s) {', '.join(sorted(unknown))}; known: name, base, grid")
    base = apply_overrides(ExperimentConfig(), data.get("base") or {}, "base")
    grid = data.get("grid") or {}
    if not isinstance(grid, dict):
        raise ConfigError("grid: expected a mapping of axes")
    axes: dict[str, list[dict[str, Any]]] = {}
    for axis_name, raw in grid.items():
        key, values = _axis(str(axis_name), raw)
        if key in axes:
            raise ConfigError(f"grid.{axis_name}: the same axis twice")
        axes[key] = values
    for key, default in (("schedule.methods", base.schedule.methods), ("episode.episodes", base.episode.episodes)):
        if not any(key in v for values in axes.values() for v in values):
            axes[key] = [{key: x} for x in default]
    experiment = Experiment(str(data.get("name") or name), base, axes, data)
    for cell in experiment.cells():  # every cell's config must run: fail before the first episode
        try:
            validate(cell.config)
        except ConfigError as exc:
            raise ConfigError(f"cell {cell.name}: {exc}") from None
    return experiment


def load_experiment(path: str | Path, overrides: dict | None = None) -> Experiment:
    """Read an experiment file (see the module docstring); ``overrides`` (nested, e.g. from command-line flags)
    go over its ``base:``."""
    path = Path(path)
    data = read_yaml(path, "experiment file")
    if overrides:
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping with base: and grid:")
        base = dict(data.get("base") or {})
        for section, values in overrides.items():
            base[section] = {**(base.get(section) or {}), **values}
        data = {**data, "base": base}
    return experiment_from_dict(data, path.stem)


def comparison(config: ExperimentConfig, name: str = "compare") -> Experiment:
    """``compare``'s grid: the config's methods x episodes."""
    base = dataclasses.replace(config)
    axes = {
        "schedule.methods": [{"schedule.methods": m} for m in config.schedule.methods],
        "episode.episodes": [{"episode.episodes": e} for e in config.episode.episodes],
    }
    return Experiment(name, base, axes, {"base": to_dict(config), "grid": {}})


def save_experiment(experiment: Experiment, path: Path) -> None:
    """``experiment.yaml`` of a run: the file as given (base and grid), to resume it."""
    data = dict(experiment.source)
    data.setdefault("name", experiment.name)
    lmm = (data.get("base") or {}).get("lmm")
    if isinstance(lmm, dict) and lmm.get("base_url"):  # never credentials or query strings on disk
        data["base"] = {**data["base"], "lmm": {**lmm, "base_url": redact_url(lmm["base_url"])}}
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


def axis_columns(experiment: Experiment) -> list[str]:
    """The dotted keys that the grid sets, in its order (the columns of ``cells.csv`` before the metrics)."""
    keys: list[str] = []
    for values in experiment.axes.values():
        for v in values:
            for k in v:
                if k not in keys:
                    keys.append(k)
    return keys
