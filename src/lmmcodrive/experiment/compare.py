"""Methods x episodes on one map: the comparison behind ``lmmcodrive compare`` and ``lmmcodrive run``.

Everything an episode produced is written as soon as it finishes, so an interrupted comparison keeps what it
completed: ``episodes/<method>-ep<k>/{metrics.json,requests.csv,rounds.csv,frames.npz}``; at the end ``table1.md`` and
``table1.tex`` (the paper's layout) and ``table1.csv`` (every metric, one row per method and episode). An episode
works in ``episodes/.<method>-ep<k>.partial`` (its ``lmm.jsonl`` grows there) and is renamed when all its files are
written, so an interrupted episode is never taken as finished; ``resume`` skips the finished ones, reading their
results back, and runs the rest again (a partial one from its start).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.episode import EpisodeResult, Scenario, run_episode
from lmmcodrive.experiment.tables import table1_csv, table1_latex, table1_markdown
from lmmcodrive.lmm.runtime import LMMRuntime, open_runtime, validate_lmm
from lmmcodrive.maps import load_map
from lmmcodrive.pathfit import make_router
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.schedule import DISPATCHERS, MODEL_METHODS, make_dispatcher
from lmmcodrive.sim.demand import point_distances, request_points
from lmmcodrive.sim.world import World


def validate(config: ExperimentConfig) -> None:
    """Reject settings that cannot run, naming the dotted path."""
    checks = [
        (config.fleet.vehicles >= 1, "fleet.vehicles: need at least one vehicle"),
        (config.fleet.idle_policy in ("cruise", "park"), "fleet.idle_policy: must be 'cruise' or 'park'"),
        (1 <= config.planner.execute <= config.planner.horizon, "planner.execute: must be in 1..planner.horizon"),
        (
            config.planner.window_size > config.planner.window_back + config.planner.horizon,
            "planner.window_size: must exceed window_back + horizon",
        ),
        (config.schedule.period > 0, "schedule.period: must be positive"),
        (config.demand.duration >= 0, "demand.duration: must be 0 or more seconds (--duration)"),
        (config.episode.time_cap > 0, "episode.time_cap: must be positive (--time-cap)"),
        (config.routing.lane_change_length > 0, "routing.lane_change_length: must be positive"),
        (
            config.routing.lane_change_cost >= 3.5,
            "routing.lane_change_cost: at least a lane width (3.5 m), so that the A* heuristic stays consistent",
        ),
        (0 < config.routing.curvature_ratio <= 1, "routing.curvature_ratio: must be in (0, 1]"),
        (len(config.episode.episodes) > 0, "episode.episodes: name at least one episode"),
        (len(config.schedule.methods) > 0, "schedule.methods: name at least one method"),
        (config.planner.parallel in ("batch", "process"), "planner.parallel: must be 'batch' or 'process'"),
        (
            len(config.planner.q) == 4 and len(config.planner.r) == 2,
            "planner.q: four state weights (p_x, p_y, theta, v); planner.r: two input weights (delta, a)",
        ),
        (
            min((*config.planner.q, *config.planner.r), default=0.0) >= 0,
            "planner.q, planner.r: weights must be non-negative",
        ),
        (
            len(config.planner.q) < 2 or config.planner.q[0] == config.planner.q[1],
            "planner.q: the two position weights must be equal (the position error is the distance to the path)",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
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
    points = request_points(network, config.demand)
    return Scenario(network, router, points, point_distances(router, points))


def _write_rows(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def episode_dir(run_dir: Path, method: str, episode: int) -> Path:
    """``episodes/<method>-ep<k>`` (one grouping per run, so method and episode name an episode)."""
    return run_dir / "episodes" / f"{method}-ep{episode}"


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


def partial_dir(run_dir: Path, method: str, episode: int) -> Path:
    """Where an episode works until it is finished."""
    final = episode_dir(run_dir, method, episode)
    return final.parent / f".{final.name}.partial"


def load_episode(run_dir: Path, method: str, episode: int) -> EpisodeResult | None:
    """A finished episode's result read back from its directory (metrics, requests, rounds; no frames), or None."""
    out = episode_dir(run_dir, method, episode)
    if not (out / "metrics.json").is_file():
        return None
    rows = {}
    for name in ("requests", "rounds"):
        path = out / f"{name}.csv"
        with path.open(newline="", encoding="utf-8") as f:
            rows[name] = list(csv.DictReader(f)) if path.stat().st_size else []
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    return EpisodeResult(method, episode, metrics, rows["requests"], rows["rounds"], None)


def save_episode(run_dir: Path, result: EpisodeResult) -> None:
    """Write an episode's files into its partial directory, then rename it to its final name."""
    work = partial_dir(run_dir, result.method, result.episode)
    final = episode_dir(run_dir, result.method, result.episode)
    work.mkdir(parents=True, exist_ok=True)
    _write_episode_files(work, result)
    if final.exists():
        shutil.rmtree(final)
    os.replace(work, final)


def _write_episode_files(out: Path, result: EpisodeResult) -> None:
    (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n", encoding="utf-8")
    _write_rows(out / "requests.csv", result.requests)
    _write_rows(out / "rounds.csv", result.rounds)
    if result.frames is not None:
        result.frames.save(out / "frames.npz")


def compare(
    config: ExperimentConfig,
    run_dir: Path,
    scenario: Scenario | None = None,
    on_round: Callable[[str, int, World], None] | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    runtime: LMMRuntime | None = None,
    resume: bool = False,
) -> list[EpisodeResult]:
    """Run every method on every episode; write per-episode files as they finish, then the tables. A run that
    asks the model uses ``runtime`` (default: ``open_runtime(config.lmm)``, closed at the end); each of its
    episodes that asks writes ``lmm.jsonl`` as it goes."""
    validate(config)
    scenario = scenario or build_scenario(config)
    own_runtime = runtime is None and needs_model(config)
    if own_runtime:
        runtime = open_runtime(config.lmm, memory=config.memory, run=run_dir.name)
    results = []
    try:
        for method in config.schedule.methods:
            for episode in config.episode.episodes:
                done = load_episode(run_dir, method, episode) if resume else None
                if done is None:
                    done = _one(config, run_dir, scenario, method, episode, on_round, runtime)
                    save_episode(run_dir, done)
                results.append(done)
                if on_episode is not None:
                    on_episode(results[-1])
    finally:
        if own_runtime:
            runtime.close()
    (run_dir / "table1.md").write_text(table1_markdown(results) + "\n", encoding="utf-8")
    (run_dir / "table1.csv").write_text(table1_csv(results), encoding="utf-8")
    (run_dir / "table1.tex").write_text(table1_latex(results), encoding="utf-8")
    return results


def _one(config, run_dir, scenario, method, episode, on_round, runtime) -> EpisodeResult:
    callback = (lambda w: on_round(method, episode, w)) if on_round else None
    session = None
    if needs_model(config, method):
        out = partial_dir(run_dir, method, episode)
        if out.exists():  # left by an interrupted run: start the episode again
            shutil.rmtree(out)
        out.mkdir(parents=True)
        log = out / "lmm.jsonl"
        session = runtime.session(f"{method}-ep{episode}", log)
    planner = make_planner(config.planner, config.vehicle)
    try:
        dispatcher = make_dispatcher(method, session=session, config=config)
        return run_episode(
            scenario, config, dispatcher, planner, episode, callback, record=config.render.record, lmm=session
        )
    finally:
        close = getattr(planner, "close", None)
        if close is not None:
            close()
        if session is not None:
            session.close()
