"""BEV render benchmark: ms per 1024 x 1024 frame with the cached static layer against rendering from scratch
(static layer included), on Town10HD and the built-in town, with a 10-CAV scene after 20 MPC rounds.

Goal (issue: multimodal integrator): <= 30 ms per frame on Town10HD.

    python benchmarks/render.py [--frames 50] [--out results.json]
"""

from __future__ import annotations

import argparse
import time

from _common import builtin_and, demand_world, median, percentile, print_table, write_json
from lmmcodrive.config import ExperimentConfig, apply_overrides
from lmmcodrive.plan.planner import IndependentPlanner
from lmmcodrive.render.bev import BEVConfig, BEVRenderer
from lmmcodrive.render.text import decision_message
from lmmcodrive.schedule import DistanceFirst


def scene(map_name: str):
    config = apply_overrides(ExperimentConfig(), {"map": {"name": map_name}})
    _, world = demand_world(config)
    planner = IndependentPlanner(config.planner, config.vehicle)
    for k in range(20):
        world.release_requests()
        if k % 10 == 0:
            world.apply_assignment(DistanceFirst().assign(world.dispatch_snapshot()))
        world.execute(planner.plan(world.planning_problem()))
    world.release_requests()
    return world.snapshot(with_distances=True)


def bench(map_name: str, n: int) -> dict:
    snap = scene(map_name)
    cfg = BEVConfig(width=1024, height=1024)
    cached = BEVRenderer()
    cached.render(snap, cfg)  # build the static layer once
    warm = []
    for _ in range(n):
        t = time.perf_counter()
        cached.render(snap, cfg)
        warm.append((time.perf_counter() - t) * 1000)
    cold = []
    for _ in range(max(3, n // 10)):
        t = time.perf_counter()
        BEVRenderer().render(snap, cfg)
        cold.append((time.perf_counter() - t) * 1000)
    window = []
    wcfg = BEVConfig(width=1024, height=1024, view="window", window=120.0)
    cached.render(snap, wcfg)
    for _ in range(n):
        t = time.perf_counter()
        cached.render(snap, wcfg)
        window.append((time.perf_counter() - t) * 1000)
    t = time.perf_counter()
    for _ in range(n):
        decision_message(snap)
    text_ms = (time.perf_counter() - t) * 1000 / n
    return {
        "map": snap.network.name,
        "cached_ms_median": median(warm),
        "cached_ms_p90": percentile(warm, 90),
        "scratch_ms_median": median(cold),
        "speedup": median(cold) / median(warm),
        "window_ms_median": median(window),
        "text_ms": text_ms,
        "static_renders": cached.static_renders,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--out", help="JSON output path (default benchmarks/results/render.json)")
    args = parser.parse_args()
    maps = builtin_and("Town10HD")
    results = [bench(m, args.frames) for m in maps]
    table = print_table(
        "BEV: ms per 1024x1024 frame, cached static layer vs from scratch (10 CAVs)",
        ["map", "cached median", "cached p90", "from scratch", "ratio", "window view", "text ms"],
        [
            [
                r["map"],
                r["cached_ms_median"],
                r["cached_ms_p90"],
                r["scratch_ms_median"],
                r["speedup"],
                r["window_ms_median"],
                r["text_ms"],
            ]
            for r in results
        ],
    )
    write_json("render", {"results": results, "table": table}, args.out)


if __name__ == "__main__":
    main()
