"""One episode: demand from the episode's seed, the world, and the dispatch / plan / execute loop."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lmmcodrive.config import ExperimentConfig, WorldConfig
from lmmcodrive.experiment.frames import FrameLog
from lmmcodrive.experiment.groupings import make_grouping
from lmmcodrive.experiment.setup import Scenario
from lmmcodrive.graphs import all_pairs
from lmmcodrive.lmm.reflection import Reflector
from lmmcodrive.lmm.session import LMMSession, empty_metrics
from lmmcodrive.plan import kernels
from lmmcodrive.plan.collision import EllipseModel, pair_values
from lmmcodrive.plan.coupling import CouplingRule, couple
from lmmcodrive.plan.problem import Planner, same_level
from lmmcodrive.schedule import Dispatcher, validate_assignment
from lmmcodrive.sim.demand import generate_requests
from lmmcodrive.sim.metrics import summarize
from lmmcodrive.sim.world import World
from lmmcodrive.snapshot import WorldSnapshot


@dataclass(frozen=True)
class EpisodeResult:
    """Metrics, the per-request table, the per-round table and (if recorded) the frames of one (method, episode)."""

    method: str
    episode: int
    metrics: dict
    requests: list[dict]
    rounds: list[dict]
    frames: FrameLog | None = None


def _candidate_pairs(paths: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """The pairs ``(a, b)`` (a < b, in ``triu_indices`` order) of paths ``(N, S, 2)`` that may come closer than
    ``reach``: all pairs for a small fleet; for a large one those whose bounding circles (the mean point, the
    farthest point from it) leave less than ``reach`` between them, found with a KD-tree. No pair left out can
    come within ``reach``: the exact distances of the others decide."""
    n = len(paths)
    if n <= 24:
        return all_pairs(n)
    centre = paths.mean(axis=1)
    radius = np.linalg.norm(paths - centre[:, None], axis=-1).max(axis=1)
    pairs = cKDTree(centre).query_pairs(reach + 2.0 * float(radius.max()) + 1e-6, output_type="ndarray")
    if not len(pairs):
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    bound = (
        np.linalg.norm(centre[pairs[:, 0]] - centre[pairs[:, 1]], axis=1) - radius[pairs[:, 0]] - radius[pairs[:, 1]]
    )
    pairs = pairs[bound < reach + 1e-6]
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return pairs[:, 0], pairs[:, 1]


#: Rear axles farther apart than this [m] keep ``l`` far above any margin (both cars' reach of their ellipse).
_CLOSE_REACH = 2.0 * (EllipseModel().semi_axes[0] + EllipseModel().center_offset) + 1.0


def close_pairs(
    X: np.ndarray,
    groups,
    steps: int,
    margin: float,
    orient: np.ndarray | None = None,
    follow: np.ndarray | None = None,
    height: np.ndarray | None = None,
) -> tuple[int, int]:
    """The pairs of vehicles that come within the collision margin (``l < margin`` for either circle, either
    order) in the ``steps`` executed states of this round's plans, and how many of them were coordinated (in one
    group, or one following the other: ``follow``, ``plan.coupling``): the grouping's recall is their ratio
    (``groups`` None: every vehicle planned alone). ``orient``: the footprint orientations of the plan's states
    (``RefWindow.orient``; -1 for a car planned flipped while it reverses); ``height``: each row's road height
    (a pair at different levels is never close: ``plan.problem.same_level``)."""
    n = len(X)
    if n < 2:
        return 0, 0
    states = X[:, 1 : steps + 1]
    a, b = _candidate_pairs(states[..., :2], _CLOSE_REACH)
    gap2 = kernels.closest_approach(np.ascontiguousarray(states[..., :2]), a.astype(np.int64), b.astype(np.int64))
    near = gap2 < _CLOSE_REACH**2  # farther apart than this, l is far above any margin
    if not near.any():
        return 0, 0
    pairs = np.column_stack((a[near], b[near]))
    pairs = pairs[same_level(height, pairs)]
    if not len(pairs):
        return 0, 0
    low = pair_values(states, pairs, orient=orient).min(axis=(1, 2)) < margin
    pairs = pairs[low]
    if not len(pairs):
        return 0, 0
    label = np.arange(n)
    for k, g in enumerate(groups or ()):
        label[np.asarray(g, int)] = n + k
    together = label[pairs[:, 0]] == label[pairs[:, 1]]
    if follow is not None and len(follow):
        linked = np.zeros((n, n), dtype=bool)
        linked[follow[:, 0], follow[:, 1]] = linked[follow[:, 1], follow[:, 0]] = True
        together |= linked[pairs[:, 0], pairs[:, 1]]
    return len(pairs), int(np.sum(together))


def run_episode(
    scenario: Scenario,
    config: ExperimentConfig,
    dispatcher: Dispatcher,
    planner: Planner,
    episode: int,
    on_round: Callable[[World], None] | None = None,
    record: bool = False,
    lmm: LMMSession | None = None,
    grouping=None,
    experience=None,
    on_frame: Callable[[WorldSnapshot], None] | None = None,
) -> EpisodeResult:
    """Run episode ``episode`` (its number is its seed) to completion or the time cap; ``record`` keeps a frame
    per round (``experiment.frames``), each told to ``on_frame`` as it is kept; ``lmm`` is the episode's session
    with the model, for a dispatcher or grouping that asks one (its ``lmm_*`` metrics join the episode's)."""
    rng = np.random.default_rng(episode)
    requests = generate_requests(scenario.points, scenario.distances, rng, config.demand, config.episode.time_cap)
    world = World(scenario.network, scenario.router, WorldConfig.of(config), requests, rng, scenario.points)
    period = config.schedule.period
    cooperative = config.planner.name != "independent"
    grouping = grouping or (
        make_grouping(
            config.planner.grouping,
            config.vehicle.dt,
            config.planner.horizon,
            config.planner.grouping_margin,
            session=lmm,
            config=config,
        )
        if cooperative
        else None
    )
    typed = config.planner.name == "admm" and config.planner.coupling == "typed"
    rule = CouplingRule.of(config.planner, config.vehicle) if typed else None
    next_dispatch = 0.0
    rounds: list[dict] = []
    experience = lmm.experience if lmm is not None else experience
    reflector = Reflector(lmm, config) if lmm is not None and experience is not None and config.memory.reflect else None
    frames = FrameLog(distance_frames=(0, config.render.fig4_round), on_frame=on_frame) if record else None
    if frames is not None:
        world.release_requests()
        frames.add(world)
    while not world.done():
        t_round = time.perf_counter()
        world.release_requests()
        dispatch_s = 0.0
        due = getattr(dispatcher, "due", None)
        if due is not None and due(world.time):  # an answer that was in flight (lmm.latency: simulated)
            t = time.perf_counter()
            snapshot = world.dispatch_snapshot()
            world.apply_assignment(validate_assignment(snapshot, dispatcher.collect(snapshot)))
            dispatch_s += time.perf_counter() - t
        if world.time >= next_dispatch - 1e-9:
            t = time.perf_counter()
            snapshot = world.dispatch_snapshot()
            assignment = validate_assignment(snapshot, dispatcher.assign(snapshot))
            world.apply_assignment(assignment)
            dispatch_s += time.perf_counter() - t
            next_dispatch += period
        problem = world.planning_problem()
        active = world.active
        group_s, kinds = 0.0, {"joint": 0, "follow": 0, "ordered": 0}
        if grouping is not None:
            t = time.perf_counter()
            problem, coupling = couple(problem, grouping.partition(world.grouping_snapshot()).groups, rule)
            kinds = coupling.kinds
            group_s = time.perf_counter() - t
        result = planner.plan(problem)
        close, grouped = close_pairs(
            result.X,
            problem.groups,
            config.planner.execute,
            config.planner.collision_margin,
            problem.ref.orient,
            problem.follow,
            problem.height,
        )
        if frames is not None:
            frames.add_round(world, active, problem, result)
        world.execute(result)
        if reflector is not None:
            reflector.on_round(world.time, world.grouping_snapshot().scene(), world.collisions.events)
        sizes = result.group_sizes or (1,)
        rounds.append(
            {
                "time": world.time,
                "planner_s": result.solve_time,
                "grouping_s": group_s,
                "dispatch_s": dispatch_s,
                "iterations": result.iterations,
                "vehicles": len(result.X),
                "groups": len(sizes),
                "max_group": max(sizes),
                "collisions": len(world.collisions.events),
                "failed_solves": int(result.info.get("failed_solves", 0)),
                "retries": int(result.info.get("retries", 0)),
                "min_gap": world.min_gap(),
                "close_pairs": close,
                "close_pairs_grouped": grouped,
                "joint_pairs": kinds["joint"],
                "follow_pairs": kinds["follow"],
                "ordered_pairs": kinds["ordered"],
                "levels": int(result.info.get("levels", 1 if len(result.X) else 0)),
                "safe_stop_braked": int(result.info.get("safe_stop_braked", 0)),
            }
        )
        if frames is not None:
            frames.add(world)
        if on_round is not None:
            on_round(world)
        rounds[-1]["round_s"] = time.perf_counter() - t_round  # the whole round: plan, steps, bookkeeping
    metrics = summarize(
        list(world.records.values()),
        world.odometer,
        world.empty_odometer,
        world.collisions,
        [r["planner_s"] for r in rounds],
        config.vehicle.dt,
        world.time,
    )
    metrics["rejoins"] = world.rejoins
    metrics["unroutable"] = world.unroutable
    metrics["unreachable"] = len(world.unreachable)
    metrics["failed_solves"] = sum(r["failed_solves"] for r in rounds)  # groups whose solver failed (fallback plan)
    metrics["retries"] = sum(r["retries"] for r in rounds)  # groups solved again: footprints touched (retry_offset)
    metrics.update(world.deadlocks.summary(world.time))
    metrics["backoffs"] = world.backoffs  # cars that reversed out of a knot (sim.backoff)
    metrics["changes_given_up"] = world.changes_given_up  # cars routed again after waiting for a lane change
    metrics.update(lmm.metrics() if lmm is not None else empty_metrics())
    metrics["lmm_lessons"] = len(reflector.lessons) if reflector is not None else 0
    if experience is not None:
        experience.finish_episode(world, rounds)
    return EpisodeResult(
        dispatcher.name, episode, metrics, [dataclasses.asdict(r) for r in world.records.values()], rounds, frames
    )
