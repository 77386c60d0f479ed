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

Each dense episode is also run by a fleet of ghosts (``FREE_FLOW``: cars that plan alone and drive through each
other, no junction or lane-change gate, no back-off), unless ``--no-free-flow``: what they deliver is what the
fleet can drive on the town's roads at its demand, the yardstick against which the targets count deliveries (a
town short of road, Town04 with its long trips, cannot deliver 95 % of its requests whatever the planner does).
The summary per town and fleet: delivered against the requests and against the free flow, collisions, knots over
30 s and open at the end, the median planner time and the median whole round against the 10-CAV ones, and which
targets are not met (no collision, no knot over 30 s, none open, 95 % of the free flow's deliveries).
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
#: A fleet of ghosts: the settings over each dense episode's for its free-flow run.
FREE_FLOW = {
    "planner": {"name": "independent"},
    "fleet": {"junction_gate": False, "lane_change_gate": False, "backoff": False},
}
#: The targets: the share of the free flow's deliveries, the longest knot [s], the round against the 10-CAV round
#: (the 200-CAV town's, and the 100-CAV median of the linear-round target).
TARGET_SHARE, TARGET_KNOT, TARGET_RATIO = 0.95, 30.0, {"bigtown": 20.0, "Town10HD": 10.0}


def ghost_settings(settings: dict) -> dict:
    """``settings`` with ``FREE_FLOW`` over them."""
    out = {section: dict(values) for section, values in settings.items()}
    for section, values in FREE_FLOW.items():
        out[section] = {**out.get(section, {}), **values}
    return out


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
    settings[, free flow]) -> its row; with ``free flow`` true, the episode of a fleet of ghosts (``FREE_FLOW``)."""
    label, map_name, vehicles, separation, scenario, method, episode, duration, time_cap, settings = args[:10]
    free_flow = bool(args[10]) if len(args) > 10 else False
    if free_flow:
        settings = ghost_settings(settings)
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
        "free_flow": free_flow,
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
        "round_ms_median": median([1000.0 * r["round_s"] for r in rounds]),
        "max_group_median": median([r["max_group"] for r in rounds]),
        "levels_median": median([r["levels"] for r in rounds]),
        "mean_speed": 1000.0 * m["vehicle_km"] / (vehicles * max(m["sim_time_s"], 1e-9)),
        "sim_s": m["sim_time_s"],
        "wall_s": time.perf_counter() - t,
    }


def _summary(rows: list[dict], ghosts: dict, reference: dict, round_reference: dict) -> list[list]:
    """The summary table's rows: per dense town and fleet, its episodes together (``main``)."""
    out = []
    for town, vehicles in sorted({(r["town"], r["vehicles"]) for r in rows if r["vehicles"] != 10}):
        mine = [r for r in rows if r["town"] == town and r["vehicles"] == vehicles]
        delivered, requests = sum(r["delivered"] for r in mine), sum(r["requests"] for r in mine)
        free = [ghosts.get((town, vehicles, r["method"], r["episode"])) for r in mine]
        free_delivered = sum(g["delivered"] for g in free) if all(g is not None for g in free) else None
        share = float("nan") if free_delivered is None else delivered / free_delivered if free_delivered else 1.0
        collisions = sum(r["collisions"] for r in mine)
        long_knots = sum(1 for r in mine if r["deadlock_max_s"] > TARGET_KNOT)
        still_open = sum(r["deadlocks_open"] for r in mine)
        longest = max(r["deadlock_max_s"] for r in mine)
        planner = median([r["planner_ms_median"] for r in mine]) / median(reference.get(town, [float("nan")]))
        whole = median([r["round_ms_median"] for r in mine]) / median(round_reference.get(town, [float("nan")]))
        missed = [
            name
            for name, failed in (
                ("collisions", collisions > 0),
                ("knots", long_knots > 0 or still_open > 0),
                ("delivered", not share >= TARGET_SHARE),
                ("round", town in TARGET_RATIO and not whole <= TARGET_RATIO[town]),
            )
            if failed
        ]
        out.append(
            [
                town,
                vehicles,
                f"{delivered}/{requests} ({100 * delivered / max(1, requests):.0f} %)",
                "-" if free_delivered is None else free_delivered,
                f"{100 * share:.0f} %" if free_delivered else "-",  # nothing the fleet could drive: no target
                collisions,
                long_knots,
                still_open,
                f"{longest:.0f}",
                f"{planner:.1f}",
                f"{whole:.1f}",
                ", ".join(missed) or "none",
            ]
        )
    return out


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
        "--no-free-flow", action="store_true", help="skip the ghost fleets' episodes (the free-flow yardstick)"
    )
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
        (label, towns[label], n, sep, scenario, method, int(e), args.duration, args.time_cap, settings, ghosts)
        for label, vehicles, sep, scenario in cases
        for n, ghosts in ((vehicles, False), (10, False), (vehicles, True))
        if not (ghosts and args.no_free_flow)
        for method in args.methods.split(",")
        for e in args.episodes.split(",")
    ]
    cells.sort(key=lambda c: (c[10], -c[2]))  # the largest fleets first, so that no worker idles at the end
    t = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(cell, cells))
    else:
        rows = [cell(c) for c in cells]
    wall = time.perf_counter() - t
    ghosts = {(r["town"], r["vehicles"], r["method"], r["episode"]): r for r in rows if r["free_flow"]}
    rows = [r for r in rows if not r["free_flow"]]
    reference, round_reference = {}, {}
    for r in rows:
        if r["vehicles"] == 10:
            reference.setdefault(r["town"], []).append(r["planner_ms_median"])
            round_reference.setdefault(r["town"], []).append(r["round_ms_median"])
    table_rows = []
    for r in sorted(rows, key=lambda r: (r["town"], -r["vehicles"], r["method"], r["episode"])):
        ratio = r["planner_ms_median"] / median(reference.get(r["town"], [float("nan")]))
        ghost = ghosts.get((r["town"], r["vehicles"], r["method"], r["episode"]))
        table_rows.append(
            [
                r["town"],
                r["vehicles"],
                r["method"],
                r["episode"],
                f"{r['delivered']}/{r['requests']} ({100 * r['delivered'] / max(1, r['requests']):.0f} %)",
                "-" if ghost is None else ghost["delivered"],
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
            "free flow",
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
    summary = print_table(
        "Dense fleets: the targets, per town and fleet (episodes together)",
        [
            "town",
            "CAVs",
            "delivered",
            "free flow",
            "of free flow",
            "collisions",
            "episodes with a knot > 30 s",
            "open",
            "longest knot s",
            "planner x 10-CAV",
            "round x 10-CAV",
            "not met",
        ],
        _summary(rows, ghosts, reference, round_reference),
    )
    payload = {"rows": rows, "free_flow": list(ghosts.values()), "settings": settings, "wall_s": wall}
    write_json("dense", payload | {"table": table, "summary": summary}, args.out)
    tmp.cleanup()


if __name__ == "__main__":
    main()
