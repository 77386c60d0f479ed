"""What every cell's config passes before it runs, and what a run is built from: the checks of a config
(``validate``), the scenario of a map (``build_scenario``: the map, its router, request points and their
distances), and whether and how often a run asks the model (``needs_model``, ``expected_calls``). A leaf of the
experiment package: the comparison, the grid, the runner and the command line all take these from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lmmcodrive.config import ExperimentConfig, check_ranges
from lmmcodrive.errors import ConfigError, unknown
from lmmcodrive.experiment.groupings import GROUPINGS, MODEL_GROUPINGS
from lmmcodrive.lmm.runtime import validate_lmm
from lmmcodrive.maps import load_map
from lmmcodrive.maps.network import LanePoint, RoadNetwork
from lmmcodrive.pathfit import make_router
from lmmcodrive.plan.planner import PLANNERS
from lmmcodrive.routing import Router
from lmmcodrive.schedule import DISPATCHERS, MODEL_METHODS
from lmmcodrive.sim.demand import point_distances, request_points


@dataclass(frozen=True)
class Scenario:
    """What every episode on a map shares: the network, its router, request points and their distances."""

    network: RoadNetwork
    router: Router
    points: list[LanePoint]
    distances: np.ndarray


def validate(config: ExperimentConfig) -> None:
    """Reject settings that cannot run, naming the dotted path: each outside its range (``ranges.RANGES``), then
    the relations between settings."""
    check_ranges(config)
    checks = [
        (
            config.fleet.spawn_separation >= config.vehicle.length + 1.0,
            f"fleet.spawn_separation: at least a car length and a metre ({config.vehicle.length + 1.0:g} m)",
        ),
        (config.fleet.idle_policy in ("cruise", "park"), "fleet.idle_policy: must be 'cruise' or 'park'"),
        (1 <= config.planner.execute <= config.planner.horizon, "planner.execute: must be in 1..planner.horizon"),
        (
            config.planner.window_size > config.planner.window_back + config.planner.horizon,
            "planner.window_size: must exceed window_back + horizon",
        ),
        (len(config.episode.episodes) > 0, "episode.episodes: name at least one episode"),
        (len(config.schedule.methods) > 0, "schedule.methods: name at least one method"),
        (config.planner.parallel in ("batch", "process"), "planner.parallel: must be 'batch' or 'process'"),
        (config.planner.coupling in ("typed", "joint"), "planner.coupling: must be 'typed' or 'joint'"),
        (
            len(config.planner.q) == 4 and len(config.planner.r) == 2,
            "planner.q: four state weights (p_x, p_y, theta, v); planner.r: two input weights (delta, a)",
        ),
        (
            len(config.planner.q) < 2 or config.planner.q[0] == config.planner.q[1],
            "planner.q: the two position weights must be equal (the position error is the distance to the path)",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
    for key, values in (("schedule.methods", config.schedule.methods), ("episode.episodes", config.episode.episodes)):
        twice = sorted({v for v in values if values.count(v) > 1}, key=values.index)
        if twice:
            raise ConfigError(f"{key}: {', '.join(map(str, twice))} twice")
    if config.planner.name not in PLANNERS:
        raise unknown("planner.name", "planner", config.planner.name, PLANNERS)
    if config.planner.grouping not in GROUPINGS:
        raise unknown("planner.grouping", "grouping", config.planner.grouping, GROUPINGS)
    for m in config.schedule.methods:
        if m not in DISPATCHERS:
            raise unknown("schedule.methods", "method", m, DISPATCHERS)
    validate_lmm(config.lmm)


def build_scenario(config: ExperimentConfig) -> Scenario:
    """Load the map, its router, request points and the distances between them."""
    network = load_map(config.map.name, step=config.map.step)
    if not config.routing.lane_changes:
        network = network.without_lane_changes()
    router = make_router(network, config.routing)
    points = request_points(network, config.demand, router.routable_intervals())
    return Scenario(network, router, points, point_distances(router, points))


def needs_model(config: ExperimentConfig, method: str | None = None) -> bool:
    """Whether the run (or one ``method`` of it) asks the model: an LMM method or an LMM grouping."""
    methods = config.schedule.methods if method is None else (method,)
    return _lmm_grouping(config) or any(m in MODEL_METHODS for m in methods)


def expected_calls(config: ExperimentConfig) -> dict:
    """Upper bounds on the model calls of the run, before repairs: per episode of an LMM method (one per
    scheduling period) and per episode with an LMM grouping (one per ``group_every`` rounds), and in all."""
    cap = config.episode.time_cap
    rounds = math.ceil(cap / (config.planner.execute * config.vehicle.dt))
    schedule = math.ceil(cap / config.schedule.period)
    grouping = math.ceil(rounds / config.lmm.group_every) if _lmm_grouping(config) else 0
    n_eps = len(config.episode.episodes)
    lmm_methods = sum(1 for m in config.schedule.methods if m in MODEL_METHODS)
    total = lmm_methods * n_eps * schedule + len(config.schedule.methods) * n_eps * grouping
    return {"schedule_per_episode": schedule if lmm_methods else 0, "group_per_episode": grouping, "total": total}


def _lmm_grouping(config: ExperimentConfig) -> bool:
    return config.planner.name != "independent" and config.planner.grouping in MODEL_GROUPINGS
