"""One cell, in whatever process runs it: its directory (``episodes/<name>``, worked on as
``episodes/.<name>.partial`` and renamed once all its files are written), its files, reading a finished one back,
the scenario and LMM runtime a process keeps between cells (``Resources``), and running it (``run_cell``). The
executors (``experiment.runner``, ``experiment.ray_tasks``) run cells through these."""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import os
import platform
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lmmcodrive.config import ExperimentConfig, WorldConfig, to_dict
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.episode import EpisodeResult, Scenario, run_episode
from lmmcodrive.experiment.grid import Cell
from lmmcodrive.experiment.rundir import CellFiles, RunFiles
from lmmcodrive.experiment.setup import build_scenario, expected_calls, needs_model
from lmmcodrive.files import read_json, read_rows
from lmmcodrive.lmm.runtime import open_runtime
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.schedule import make_dispatcher
from lmmcodrive.sim.demand import generate_requests
from lmmcodrive.sim.world import World

log = logging.getLogger(__name__)
EXECUTORS = ("serial", "pool", "ray")
PROGRESS_EVERY = 10  # rounds between simulated-time reports from pool workers


#: What a worker process (pool or Ray) keeps between cells: its progress queue and its resources.
WORKER: dict = {}


def cell_dir(run_dir: Path, name: str) -> Path:
    return RunFiles(run_dir).cell(name).root


def partial_cell_dir(run_dir: Path, name: str) -> Path:
    return RunFiles(run_dir).partial(name).root


def load_cell(run_dir: Path, name: str) -> EpisodeResult | None:
    """A finished cell read back (metrics, requests, rounds; no frames), or None if it is not finished;
    ``ConfigError`` naming the file when one of them is damaged."""

    out = cell_dir(run_dir, name)
    files = CellFiles(out)
    if not files.metrics.is_file():
        return None
    metrics = read_json(files.metrics, "metrics file")
    info = read_json(files.info, "cell file") if files.info.is_file() else {}
    if not isinstance(metrics, dict) or not isinstance(info, dict):
        raise ConfigError(f"{out}: damaged cell files (metrics.json and cell.json hold JSON objects)")
    method = info.get("method") or name.rsplit("-ep", 1)[0].rsplit("-", 1)[-1]
    episode = int(info.get("episode") or name.rsplit("-ep", 1)[1])
    return EpisodeResult(method, episode, metrics, read_rows(files.requests), read_rows(files.rounds))


def _write_rows(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def write_cell_files(out: Path, cell: Cell, result: EpisodeResult, wall_s: float | None = None) -> None:
    """The files of a finished cell into ``out`` (metrics.json last); ``wall_s``: how long the episode ran, beside
    the host, process and its niceness (``nice``: a cell timed at a lower priority is not comparable)."""
    out.mkdir(parents=True, exist_ok=True)
    info = {"name": cell.name, "method": result.method, "episode": result.episode, "values": cell.values,
            "wall_s": wall_s, "host": platform.node(), "pid": os.getpid(), "nice": os.nice(0)}  # fmt: skip
    files = CellFiles(out)
    files.info.write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")
    _write_rows(files.requests, result.requests)
    _write_rows(files.rounds, result.rounds)
    if result.frames is not None:
        result.frames.save(files.frames)
    files.metrics.write_text(json.dumps(result.metrics, indent=2) + "\n", encoding="utf-8")


def finish_cell(run_dir: Path, name: str) -> None:
    """Rename a cell's partial directory to its final name (replacing an older one)."""
    final = cell_dir(run_dir, name)
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial_cell_dir(run_dir, name), final)


# -- one cell, in whatever process runs it -----------------------------------------------------------------------


def scenario_key(config: ExperimentConfig) -> str:
    """What a scenario depends on (map, routing, demand): cells with the same key share one."""
    return json.dumps([to_dict(config.map), to_dict(config.routing), to_dict(config.demand)], sort_keys=True)


class Resources:
    """Scenarios (one per map, routing and demand) and LMM runtimes (one per lmm and memory config) of a process."""

    def __init__(
        self,
        runtime=None,
        scenario: Scenario | None = None,
        budget_share: int = 1,
        scenarios: dict[str, Scenario] | None = None,
    ) -> None:
        self._scenarios: dict[str, Scenario] = dict(scenarios or {})  # built already, by ``key``
        self._runtimes: dict[str, object] = {}
        self._given_runtime = runtime
        self._given_scenario = scenario
        self.budget_share = budget_share
        self._warm: set[str] = set()

    @staticmethod
    def key(config: ExperimentConfig) -> str:
        return scenario_key(config)

    def scenario(self, config: ExperimentConfig) -> Scenario:
        key = self.key(config)
        if self._given_scenario is not None and not self._scenarios:
            self._scenarios[key] = self._given_scenario
        if key not in self._scenarios:
            self._scenarios[key] = build_scenario(config)
        return self._scenarios[key]

    def warm_up(self, config: ExperimentConfig) -> None:
        """Once per process and planner: plan one round of a throwaway world, all its vehicles in one group, so
        that loading the compiled kernels (about half a second in a new process) is not timed as a cell's first
        MPC round. The cell's own world, planner and random numbers are untouched."""

        if config.planner.name in self._warm:
            return
        self._warm.add(config.planner.name)
        scenario = self.scenario(config)
        rng = np.random.default_rng(0)
        requests = generate_requests(scenario.points, scenario.distances, rng, config.demand, config.episode.time_cap)
        world = World(scenario.network, scenario.router, WorldConfig.of(config), requests, rng, scenario.points)
        problem = world.planning_problem()
        if config.planner.name != "independent" and len(problem.x0) > 1:
            problem = dataclasses.replace(problem, groups=(np.arange(len(problem.x0)),))
        planner = make_planner(config.planner, config.vehicle)
        try:
            planner.plan(problem)
        finally:
            planner.close()

    def runtime(self, config: ExperimentConfig, run: str):
        if self._given_runtime is not None:
            return self._given_runtime

        key = json.dumps([to_dict(config.lmm), to_dict(config.memory)], sort_keys=True, default=str)
        if key not in self._runtimes:
            lmm = config.lmm
            if self.budget_share > 1:
                lmm = dataclasses.replace(
                    lmm,
                    max_calls=max(1, lmm.max_calls // self.budget_share),
                    max_tokens=max(1, lmm.max_tokens // self.budget_share),
                )
            self._runtimes[key] = open_runtime(lmm, memory=config.memory, run=run)
        return self._runtimes[key]

    def close(self) -> None:
        for rt in self._runtimes.values():
            rt.close()
        self._runtimes.clear()


def run_cell(
    cell: Cell,
    work: Path,
    resources: Resources,
    run: str,
    on_round: Callable[[object], None] | None = None,
    on_frame: Callable[[object], None] | None = None,
) -> EpisodeResult:
    """Run one cell, writing its files into ``work`` (its ``lmm.jsonl`` as it goes); ``on_frame`` is told each
    frame the episode records (``run_episode``)."""

    config = cell.config
    resources.warm_up(config)
    if work.exists():  # left by an interrupted run: the cell starts again
        shutil.rmtree(work)
    work.mkdir(parents=True)
    session = None
    if needs_model(config, cell.method):
        session = resources.runtime(config, run).session(cell.name, CellFiles(work).lmm_log)
        session.image_dir = CellFiles(work).images
    planner = make_planner(config.planner, config.vehicle)
    started = time.perf_counter()
    try:
        dispatcher = make_dispatcher(cell.method, session=session, config=config)
        result = run_episode(
            resources.scenario(config),
            config,
            dispatcher,
            planner,
            cell.episode,
            on_round,
            record=config.render.record,
            lmm=session,
            on_frame=on_frame,
        )
    finally:
        planner.close()
        if session is not None:
            session.close()
    write_cell_files(work, cell, result, round(time.perf_counter() - started, 3))
    return result


def expected_cell_calls(cell: Cell) -> dict:
    """Upper bounds on a cell's model calls, before repairs (0 for a cell that asks no model)."""
    calls = expected_calls(cell.config)
    return {"schedule": calls["schedule_per_episode"], "group": calls["group_per_episode"], "total": calls["total"]}


def batch_planner(cell: Cell) -> Cell:
    if cell.config.planner.parallel == "batch":
        return cell
    config = dataclasses.replace(cell.config, planner=dataclasses.replace(cell.config.planner, parallel="batch"))
    return dataclasses.replace(cell, config=config)
