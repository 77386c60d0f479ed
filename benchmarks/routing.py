"""Routing benchmark: map load time, and routes per second with A* against networkx Dijkstra on the same pairs.

Goal (issue: foundation): Town10HD loads (parse + graph) in under 0.5 s and routes at >= 500 routes/s on one core.

    python benchmarks/routing.py [--pairs 500] [--out results.json]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _common import best_of, print_table, shared_map, write_json
from lmmcodrive.maps import BUILTIN_TOWN, load_map, sample_lane_points
from lmmcodrive.maps.opendrive import network_from_xodr
from lmmcodrive.maps.town import TownSpec, generate_town
from lmmcodrive.routing import Router


def bench_map(label: str, load, n_pairs: int) -> dict:
    load_s = best_of(load, repeat=5)
    network = load()
    rng = np.random.default_rng(0)
    points = sample_lane_points(network, rng, 2 * n_pairs, min_separation=1.0, kerb_only=False)
    pairs = list(zip(points[::2], points[1::2], strict=True))
    result = {
        "map": label,
        "load_s": load_s,
        "segments": len(network.segments),
        "component": len(network.component),
        "pairs": len(pairs),
    }
    lengths = {}
    for search in ("astar", "dijkstra"):
        router = Router(network, search=search)  # fresh: no heuristic table is warm
        t = time.perf_counter()
        for a, b in pairs:
            router.segment_path(a, b)
        result[f"{search}_searches_per_s"] = len(pairs) / (time.perf_counter() - t)
        router = Router(network, search=search)
        t = time.perf_counter()
        routes = [router.route(a, b) for a, b in pairs]
        result[f"{search}_routes_per_s"] = len(pairs) / (time.perf_counter() - t)
        lengths[search] = np.array([r.length for r in routes])
    result["max_length_difference_m"] = float(np.abs(lengths["astar"] - lengths["dijkstra"]).max())
    result["astar_speedup_route"] = result["astar_routes_per_s"] / result["dijkstra_routes_per_s"]
    result["astar_speedup_search"] = result["astar_searches_per_s"] / result["dijkstra_searches_per_s"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=500)
    parser.add_argument("--out", help="JSON output path (default benchmarks/results/routing.json)")
    args = parser.parse_args()

    text = generate_town(TownSpec())
    t = time.perf_counter()
    generate_town.cache_clear()
    generate_town(TownSpec())
    generate_s = time.perf_counter() - t
    cases = [(BUILTIN_TOWN, lambda: network_from_xodr(text, BUILTIN_TOWN, "builtin"))]
    for name in ("Town10HD", "Town01", "Town04"):
        path = shared_map(name)
        if path is None:
            print(f"skip {name}: not found in ../shared/maps (set LMMCODRIVE_TEST_MAPS)")
            continue
        cases.append((name, lambda path=path: load_map(path)))
    results = [bench_map(label, load, args.pairs) for label, load in cases]
    rows = [
        [
            r["map"],
            r["segments"],
            r["component"],
            r["load_s"] * 1000,
            r["astar_routes_per_s"],
            r["dijkstra_routes_per_s"],
            r["astar_speedup_route"],
            r["astar_searches_per_s"],
            r["dijkstra_searches_per_s"],
            r["astar_speedup_search"],
            r["max_length_difference_m"],
        ]
        for r in results
    ]
    table = print_table(
        "Routing: load and routes per second (A* vs Dijkstra, same pairs)",
        [
            "map",
            "segments",
            "component",
            "load ms",
            "A* routes/s",
            "Dijkstra routes/s",
            "ratio",
            "A* searches/s",
            "Dijkstra searches/s",
            "ratio",
            "max |Δlength| m",
        ],
        rows,
    )
    print(f"built-in town generation (OpenDRIVE writer): {generate_s * 1000:.0f} ms, once per process")
    write_json("routing", {"generate_builtin_s": generate_s, "results": results, "table": table}, args.out)


if __name__ == "__main__":
    main()
