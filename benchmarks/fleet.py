"""Fleet benchmark: one episode with 10 CAVs (requests for 200 s, run until delivered or the cap), DF dispatch, on
the built-in town and Town10HD, with the independent iLQR planner and with ADMM + Manhattan grouping.

Reports simulated seconds per wall second (the ratio to real time), the wall time of a whole MPC round (plan, the
world's steps and bookkeeping, dispatch: median, p90), the planner's time per round (median, p90), and what share
of the wall time the planner takes. A 3 s episode of each planner runs first, untimed, so that the compiled
kernels are loaded before anything is measured. Goals (issue: fast): a round in at most 5 ms median, at least 200x
faster than real time.

    python benchmarks/fleet.py [--episode 1] [--time-cap 600] [--out results.json]
"""

from __future__ import annotations

import argparse
import time

from _common import builtin_and, percentile, print_table, write_json
from lmmcodrive.config import ExperimentConfig, apply_overrides
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.schedule import make_dispatcher


def bench(map_name: str, episode: int, planner: str, time_cap: float | None = None) -> dict:
    overrides = {"map": {"name": map_name}, "planner": {"name": planner}}
    if time_cap is not None:
        overrides["episode"] = {"time_cap": time_cap}
    config = apply_overrides(ExperimentConfig(), overrides)
    scenario = build_scenario(config)
    t = time.perf_counter()
    result = run_episode(scenario, config, make_dispatcher("df"), make_planner(config.planner, config.vehicle), episode)
    wall = time.perf_counter() - t
    planner_ms = [r["planner_s"] * 1000 for r in result.rounds]
    round_ms = [r["round_s"] * 1000 for r in result.rounds]
    m = result.metrics
    return {
        "map": scenario.network.name,
        "planner": planner,
        "episode": episode,
        "sim_s": m["sim_time_s"],
        "wall_s": wall,
        "realtime_factor": m["sim_time_s"] / wall,
        "round_ms_median": percentile(round_ms, 50),
        "round_ms_p90": percentile(round_ms, 90),
        "planner_ms_median": percentile(planner_ms, 50),
        "planner_ms_p90": percentile(planner_ms, 90),
        "planner_share": sum(planner_ms) / 1000 / wall,
        "served": m["served"],
        "requests": m["requests"],
        "collisions": m["collisions"],
        "T_atc": m["T_atc"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episode", type=int, default=1)
    parser.add_argument("--time-cap", type=float, help="episode time cap [simulated s] (default the config's, 600)")
    parser.add_argument("--out", help="JSON output path (default benchmarks/results/fleet.json)")
    args = parser.parse_args()
    maps = builtin_and("Town10HD")
    for planner in ("independent", "admm"):  # warm-up: compile (or load) the numba kernels before anything is timed
        bench("gridtown", args.episode, planner, 3.0)
    results = [bench(m, args.episode, planner, args.time_cap) for m in maps for planner in ("independent", "admm")]
    table = print_table(
        "Fleet: one episode, 10 CAVs, DF dispatch",
        [
            "map",
            "planner",
            "sim s",
            "wall s",
            "x real time",
            "round ms median",
            "round p90",
            "planner ms/round median",
            "p90",
            "planner share",
            "served",
            "collisions",
        ],
        [
            [
                r["map"],
                r["planner"],
                r["sim_s"],
                r["wall_s"],
                r["realtime_factor"],
                r["round_ms_median"],
                r["round_ms_p90"],
                r["planner_ms_median"],
                r["planner_ms_p90"],
                r["planner_share"],
                f"{r['served']}/{r['requests']}",
                r["collisions"],
            ]
            for r in results
        ],
    )
    write_json("fleet", {"results": results, "table": table}, args.out)


if __name__ == "__main__":
    main()
