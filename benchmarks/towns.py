"""Towns benchmark: does the fleet drive on every town? DF and Hungarian dispatch, episodes 1-4, 10 CAVs, on the
built-in town and CARLA's Town10HD, Town01, Town02 and Town04 (and any ``--map FILE.xodr``), with the ADMM planner
and the independent planner side by side.

Per episode: delivered / requested, collisions, deadlocks (knots of cars standing >= 10 s with somewhere to go;
``lmmcodrive.sim.deadlock``) and the longest, back-offs (cars that reversed out of a knot, ``lmmcodrive.sim.backoff``),
vehicle-km, T_atc, planner ms per round. Goals (issue: every town):
every town delivers at least 95 % of its requests in episodes 1-3, zero ADMM collisions, no deadlock over 30 s.

    python benchmarks/towns.py [--map FILE.xodr ...] [--methods df,hungarian] [--episodes 1,2,3,4]
        [--planners admm,independent] [--duration S] [--time-cap S] [--jobs N] [--config YAML] [--out results.json]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

from _common import builtin_and, print_table, write_json
from lmmcodrive.config import load_config
from lmmcodrive.experiment.compare import build_scenario
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.schedule import make_dispatcher

_SCENARIOS: dict = {}
#: Per-episode columns of the table after delivered / requested.
COLUMNS = ("collisions", "deadlocks", "deadlock_max_s", "backoffs", "vehicle_km", "T_atc", "planner_ms_median")


def cell(args: tuple) -> dict:
    """One episode: (map, planner, method, episode, duration, time cap, config file) -> its row."""
    map_name, planner, method, episode, duration, time_cap, config_file = args
    overrides: dict = {"map": {"name": map_name}, "planner": {"name": planner}}
    if duration is not None:
        overrides["demand"] = {"duration": duration}
    if time_cap is not None:
        overrides["episode"] = {"time_cap": time_cap}
    config = load_config(config_file, overrides)
    if map_name not in _SCENARIOS:  # one scenario per map and process
        _SCENARIOS[map_name] = build_scenario(config)
    scenario = _SCENARIOS[map_name]
    t = time.perf_counter()
    result = run_episode(
        scenario, config, make_dispatcher(method), make_planner(config.planner, config.vehicle), episode
    )
    m = result.metrics
    return {
        "map": scenario.network.name,
        "planner": planner,
        "method": method,
        "episode": episode,
        "delivered": m["served"],
        "requests": m["requests"],
        "collisions": m["collisions"],
        "deadlocks": m["deadlocks"],
        "deadlock_max_s": m["deadlock_max_s"],
        "backoffs": m["backoffs"],
        "vehicle_km": m["vehicle_km"],
        "T_atc": m["T_atc"],
        "planner_ms_median": m["planner_ms_median"],
        "rejoins": m["rejoins"],
        "sim_s": m["sim_time_s"],
        "wall_s": time.perf_counter() - t,
    }


def summarize(rows: list[dict]) -> list[list[object]]:
    """Per map and planner: delivered share in episodes 1-3 and overall, collisions, deadlocks, the longest."""
    out = []
    keys = sorted({(r["map"], r["planner"]) for r in rows})
    for map_name, planner in keys:
        mine = [r for r in rows if r["map"] == map_name and r["planner"] == planner]
        early = [r for r in mine if r["episode"] in (1, 2, 3)] or mine
        share = sum(r["delivered"] for r in early) / max(1, sum(r["requests"] for r in early))
        out.append(
            [
                map_name,
                planner,
                len(mine),
                f"{100 * share:.1f} %",
                f"{sum(r['delivered'] for r in mine)}/{sum(r['requests'] for r in mine)}",
                sum(r["collisions"] for r in mine),
                sum(r["deadlocks"] for r in mine),
                max(r["deadlock_max_s"] for r in mine),
                sum(r["backoffs"] for r in mine),
            ]
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", action="append", default=[], help="another .xodr file (repeatable)")
    parser.add_argument("--methods", default="df,hungarian")
    parser.add_argument("--episodes", default="1,2,3,4")
    parser.add_argument("--planners", default="admm,independent")
    parser.add_argument("--duration", type=float, help="seconds of demand (default the config's, 200)")
    parser.add_argument("--time-cap", type=float, help="episode time cap [simulated s] (default 600)")
    parser.add_argument("--jobs", type=int, default=1, help="episodes run at once, one process each")
    parser.add_argument("--config", help="YAML overrides for every episode (as lmmcodrive --config)")
    parser.add_argument("--only", help="comma-separated map names to keep (e.g. Town02,Town04)")
    parser.add_argument("--out", help="JSON output path (default benchmarks/results/towns.json)")
    args = parser.parse_args()
    maps = builtin_and("Town10HD", "Town01", "Town02", "Town04") + args.map
    if args.only:
        keep = {n.lower() for n in args.only.split(",")}
        maps = [m for m in maps if m.rsplit("/", 1)[-1].removesuffix(".xodr").lower() in keep]
    cells = [
        (m, planner, method, int(e), args.duration, args.time_cap, args.config)
        for m in maps
        for planner in args.planners.split(",")
        for method in args.methods.split(",")
        for e in args.episodes.split(",")
    ]
    t = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(cell, cells))
    else:
        rows = [cell(c) for c in cells]
    wall = time.perf_counter() - t
    header = ["map", "planner", "method", "ep", "delivered", "collisions", "deadlocks", "longest s", "back-offs"]
    header += ["veh-km"]
    header += ["T_atc", "planner ms"]
    table = print_table(
        "Towns: 10 CAVs, every episode",
        header,
        [
            [r["map"], r["planner"], r["method"], r["episode"], f"{r['delivered']}/{r['requests']}"]
            + [r[k] for k in COLUMNS]
            for r in rows
        ],
    )
    summary = print_table(
        "Towns: per map and planner",
        [
            "map",
            "planner",
            "episodes",
            "delivered ep 1-3",
            "delivered",
            "collisions",
            "deadlocks",
            "longest s",
            "back-offs",
        ],
        summarize(rows),
    )
    write_json("towns", {"rows": rows, "wall_s": wall, "table": table, "summary": summary}, args.out)


if __name__ == "__main__":
    main()
