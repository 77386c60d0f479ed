"""Dense fleets: does the fleet keep moving as it grows, and does a round grow with the fleet, not faster?

The targets of the dense-fleet work, measured in one run: Town10HD with 100 CAVs, Town01 and Town04 with 50,
Town02 with 30, and ``bigtown`` (the built-in writer, 8 x 6 junction sites 110 m apart, two-lane rows through the
middle) with 200; demand in proportion to the paper's 10-CAV scenario (N requests at t = 0, then 0..N/2 every
10 s). The demand and request points of each CARLA town are those of its scenario file in ../shared/scenarios
(``dense-100-town10hd.yaml``, ``dense-50.yaml``, ``dense-30.yaml``: 200, 150 and 100 request points); ``bigtown``,
or a town whose file is missing (said so), has 2N points. Each town also runs 10 CAVs with the paper's demand, the
reference for the round-time ratio. Per case: delivered (served / requests), collisions, knots (the longest, open
at the end), back-offs, planner ms per round (median, p90), the ratio of the median to the 10-CAV median of the
same town, the largest group (median), the mean speed of the fleet (vehicle-km over CAVs x simulated time), wall
seconds.

    python benchmarks/dense.py [--methods df,hungarian] [--episodes 1,2] [--duration S] [--time-cap S]
        [--only Town10HD,bigtown] [--jobs N] [--set planner.coupling=joint] [--out results.json]

The defaults are the full targets (200 s of demand, 600 s cap); ``--duration 60 --time-cap 150`` is the quick look.
Towns missing from ../shared/maps are skipped and said so.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import yaml

from _common import median, percentile, print_table, shared_map, shared_scenario, write_json
from lmmcodrive.config import load_config
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.maps.town import TownSpec, generate_town
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.schedule import make_dispatcher

#: The big generated town of the 200-CAV case.
BIGTOWN = TownSpec(columns=8, rows=6, block=110.0, wide_row=3)
#: (town, CAVs, request point separation [m], scenario file): the cases; demand in proportion to the fleet.
CASES = (
    ("Town10HD", 100, 3.0, "dense-100-town10hd.yaml"),
    ("Town01", 50, 4.0, "dense-50.yaml"),
    ("Town04", 50, 4.0, "dense-50.yaml"),
    ("Town02", 30, 5.0, "dense-30.yaml"),
    ("bigtown", 200, 3.0, None),
)
_SCENARIOS: dict = {}


def demand(vehicles: int, separation: float, scenario: str | None = None) -> dict:
    """The demand of ``vehicles`` CAVs: the paper's at 10, else the ``demand`` section of the scenario file
    ``scenario`` of ../shared/scenarios, else the paper's 10-CAV demand scaled to the fleet with 2N request points
    ``separation`` apart."""
    if vehicles == 10:
        return {}
    path = shared_scenario(scenario) if scenario else None
    if path is not None:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        if (data.get("fleet") or {}).get("vehicles", vehicles) != vehicles:
            raise SystemExit(f"{path}: a scenario for {data['fleet']['vehicles']} CAVs, not {vehicles}")
        return dict(data.get("demand") or {})
    return {
        "request_points": 2 * vehicles,
        "point_separation": separation,
        "initial_requests": vehicles,
        "wave_max": vehicles // 2,
    }


def cell(args: tuple) -> dict:
    """One episode: (town label, map, CAVs, point separation, scenario file, method, episode, duration, cap,
    settings) -> its row."""
    label, map_name, vehicles, separation, scenario, method, episode, duration, time_cap, settings = args
    overrides: dict = {section: dict(values) for section, values in settings.items()}
    overrides |= {"map": {"name": map_name}, "fleet": {**overrides.get("fleet", {}), "vehicles": vehicles}}
    scaled = demand(vehicles, separation, scenario) | ({"duration": duration} if duration is not None else {})
    overrides["demand"] = {**overrides.get("demand", {}), **scaled}
    if time_cap is not None:
        overrides["episode"] = {**overrides.get("episode", {}), "time_cap": time_cap}
    config = load_config(None, overrides)
    key = (map_name, config.demand.request_points, config.demand.point_separation)
    if key not in _SCENARIOS:
        _SCENARIOS[key] = build_scenario(config)
    t = time.perf_counter()
    result = run_episode(
        _SCENARIOS[key], config, make_dispatcher(method), make_planner(config.planner, config.vehicle), episode
    )
    m, rounds = result.metrics, result.rounds
    ms = [1000.0 * r["planner_s"] for r in rounds]
    return {
        "town": label,
        "vehicles": vehicles,
        "method": method,
        "episode": episode,
        "delivered": m["served"],
        "requests": m["requests"],
        "collisions": m["collisions"],
        "deadlocks": m["deadlocks"],
        "deadlock_max_s": m["deadlock_max_s"],
        "deadlocks_open": m["deadlocks_open"],
        "backoffs": m["backoffs"],
        "changes_given_up": m["changes_given_up"],
        "planner_ms_median": median(ms),
        "planner_ms_p90": percentile(ms, 90),
        "max_group_median": median([r["max_group"] for r in rounds]),
        "levels_median": median([r["levels"] for r in rounds]),
        "mean_speed": 1000.0 * m["vehicle_km"] / (vehicles * max(m["sim_time_s"], 1e-9)),
        "sim_s": m["sim_time_s"],
        "wall_s": time.perf_counter() - t,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", default="df,hungarian")
    parser.add_argument("--episodes", default="1,2")
    parser.add_argument("--duration", type=float, help="seconds of demand (default the config's, 200)")
    parser.add_argument("--time-cap", type=float, help="episode time cap [simulated s] (default 600)")
    parser.add_argument("--only", help="comma-separated towns to keep (e.g. Town10HD,bigtown)")
    parser.add_argument("--jobs", type=int, default=1, help="episodes run at once, one process each")
    parser.add_argument("--out", help="JSON output path (default benchmarks/results/dense.json)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="a config setting for every episode, the value in YAML (e.g. planner.name=independent); repeatable",
    )
    args = parser.parse_args()
    settings: dict = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or not section or not name:
            parser.error(f"--set {item}: expected SECTION.KEY=VALUE")
        settings.setdefault(section, {})[name] = yaml.safe_load(value)
    try:
        load_config(None, settings)  # an unknown key or a bad value stops here, in one line
    except ConfigError as exc:
        parser.error(f"--set: {exc}")
    tmp = tempfile.TemporaryDirectory()
    towns = {}
    for label, _, _, scenario in CASES:
        if scenario is not None and shared_scenario(scenario) is None:
            print(f"{label}: no {scenario} in ../shared/scenarios (set LMMCODRIVE_TEST_SCENARIOS); 2N request points")
        if label == "bigtown":
            path = f"{tmp.name}/bigtown.xodr"
            with open(path, "w", encoding="utf-8") as f:
                f.write(generate_town(BIGTOWN))
            towns[label] = path
        elif (path := shared_map(label)) is not None:
            towns[label] = str(path)
        else:
            print(f"skip {label}: not found in ../shared/maps (set LMMCODRIVE_TEST_MAPS)")
    keep = {t.lower() for t in args.only.split(",")} if args.only else None
    cases = [c for c in CASES if c[0] in towns and (keep is None or c[0].lower() in keep)]
    cells = [
        (label, towns[label], n, sep, scenario, method, int(e), args.duration, args.time_cap, settings)
        for label, vehicles, sep, scenario in cases
        for n in (vehicles, 10)
        for method in args.methods.split(",")
        for e in args.episodes.split(",")
    ]
    cells.sort(key=lambda c: -c[2])  # the largest fleets first, so that no worker idles at the end
    t = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(cell, cells))
    else:
        rows = [cell(c) for c in cells]
    wall = time.perf_counter() - t
    reference = {}
    for r in rows:
        if r["vehicles"] == 10:
            reference.setdefault(r["town"], []).append(r["planner_ms_median"])
    table_rows = []
    for r in sorted(rows, key=lambda r: (r["town"], -r["vehicles"], r["method"], r["episode"])):
        ratio = r["planner_ms_median"] / median(reference.get(r["town"], [float("nan")]))
        table_rows.append(
            [
                r["town"],
                r["vehicles"],
                r["method"],
                r["episode"],
                f"{r['delivered']}/{r['requests']} ({100 * r['delivered'] / max(1, r['requests']):.0f} %)",
                r["collisions"],
                f"{r['deadlocks']} ({r['deadlock_max_s']:.0f} s, {r['deadlocks_open']} open)",
                r["backoffs"],
                f"{r['planner_ms_median']:.1f} / {r['planner_ms_p90']:.1f}",
                f"{ratio:.1f}",
                f"{r['max_group_median']:.0f}",
                f"{r['mean_speed']:.2f}",
                f"{r['wall_s']:.0f}",
            ]
        )
    table = print_table(
        "Dense fleets: every episode",
        [
            "town",
            "CAVs",
            "method",
            "ep",
            "delivered",
            "collisions",
            "knots (longest, open)",
            "back-offs",
            "planner ms median / p90",
            "x 10-CAV median",
            "largest group",
            "mean speed m/s",
            "wall s",
        ],
        table_rows,
    )
    write_json("dense", {"rows": rows, "settings": settings, "wall_s": wall, "table": table}, args.out)
    tmp.cleanup()


if __name__ == "__main__":
    main()
