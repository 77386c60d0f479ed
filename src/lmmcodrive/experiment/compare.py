"""Methods x episodes on one map: the comparison behind ``lmmcodrive compare`` and ``lmmcodrive run``, the
common case of an experiment grid (``experiment.grid``), and the checks every cell's config passes.

Everything an episode produced is written as soon as it finishes, so an interrupted comparison keeps what it
completed: ``episodes/<method>-ep<k>/{cell.json,metrics.json,requests.csv,rounds.csv,frames.npz}``; at the end
``table1.md`` and ``table1.tex`` (the paper's layout), ``table1.csv`` (every metric, one row per method and
episode) and the experiment's long tables (``experiment.execute``). An episode works in
``episodes/.<method>-ep<k>.partial`` (its ``lmm.jsonl`` grows there) and is renamed when all its files are
written, so an interrupted episode is never taken as finished; ``resume`` skips the finished ones, reading their
results back, and runs the rest again (a partial one from its start).
"""

from __future__ import annotations

import math
from pathlib import Path

from lmmcodrive.config import ExperimentConfig, check_ranges
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.episode import EpisodeResult, Scenario
from lmmcodrive.experiment.execute import run_experiment
from lmmcodrive.experiment.grid import comparison
from lmmcodrive.experiment.runner import Progress
from lmmcodrive.lmm.runtime import LMMRuntime, validate_lmm
from lmmcodrive.maps import load_map
from lmmcodrive.pathfit import make_router
from lmmcodrive.schedule import DISPATCHERS, MODEL_METHODS
from lmmcodrive.sim.demand import point_distances, request_points


def validate(config: ExperimentConfig) -> None:
    """Reject settings that cannot run, naming the dotted path: each outside its range (``config.RANGES``), then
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
    from lmmcodrive.plan.grouping import GROUPINGS
    from lmmcodrive.plan.planner import PLANNERS

    if config.planner.name not in PLANNERS:
        raise ConfigError(f"planner.name: unknown planner {config.planner.name!r}; known: {', '.join(PLANNERS)}")
    if config.planner.grouping not in GROUPINGS:
        raise ConfigError(
            f"planner.grouping: unknown grouping {config.planner.grouping!r}; known: {', '.join(GROUPINGS)}"
        )
    for m in config.schedule.methods:
        if m not in DISPATCHERS:
            raise ConfigError(f"schedule.methods: unknown method {m!r}; known: {', '.join(DISPATCHERS)}")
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
    from lmmcodrive.plan.grouping import MODEL_GROUPINGS

    return config.planner.name != "independent" and config.planner.grouping in MODEL_GROUPINGS


def compare(
    config: ExperimentConfig,
    run_dir: Path,
    scenario: Scenario | None = None,
    progress: Progress | None = None,
    runtime: LMMRuntime | None = None,
    resume: bool = False,
    executor: str = "serial",
    jobs: int = 1,
    ray_address: str | None = None,
) -> list[EpisodeResult]:
    """Every method on every episode: the grid of ``grid.comparison(config)``. Each episode's files are written
    as it finishes (``episodes/<method>-ep<k>``), then the tables. A run that asks the model uses ``runtime``
    in the serial executor (default: one opened from ``config.lmm`` and closed at the end); each of its episodes
    that asks writes ``lmm.jsonl`` (and the images it sent) as it goes."""
    validate(config)
    return run_experiment(comparison(config), run_dir, executor, jobs, resume, progress, runtime, scenario, ray_address)
