"""Routing benchmark: map load time, and routes per second with the compiled A* against networkx Dijkstra on the same
pairs; then the corridor fit of the maps whose turns are tighter than the car steers (``pathfit``): ms per fitted
stretch as built (the matrices from the Jacobian's band, one OSQP object set up again at each Gauss-Newton step)
against the fit before (scipy's sparse products and a new OSQP object at every step; kept here as the reference),
and how far the two fits' offsets differ (they should not).

Goal (issue: foundation): Town10HD loads (parse + graph) in under 0.5 s and routes at >= 500 routes/s on one core.

    python benchmarks/routing.py [--pairs 500] [--fit-routes 150] [--out results.json]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import sparse

from _common import best_of, print_table, shared_map, write_json
from lmmcodrive import pathfit
from lmmcodrive.config import RoutingConfig, VehicleConfig
from lmmcodrive.maps import BUILTIN_TOWN, load_map, read_xodr, sample_lane_points
from lmmcodrive.maps.opendrive import network_from_xodr
from lmmcodrive.maps.town import TownSpec, generate_town
from lmmcodrive.routing import Router, smooth_route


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


def fit_by_sparse_products(xy, normal, lo, hi) -> np.ndarray:
    """The corridor fit before its matrices came from the Jacobian's band: at every Gauss-Newton step the Jacobian
    as a scipy sparse matrix, ``P = triu(J'J + w I)`` and ``q`` by sparse products, and a new OSQP object."""
    import osqp

    n = len(xy)
    d = np.zeros(n)
    lo, hi = lo.copy(), hi.copy()
    lo[[0, 1, -2, -1]] = hi[[0, 1, -2, -1]] = 0.0
    eye = sparse.identity(n, format="csc")
    rows, cols = np.repeat(np.arange(n - 2), 3), (np.arange(n - 2)[:, None] + np.arange(3)).ravel()
    for _ in range(pathfit._GAUSS_NEWTON_STEPS):
        kappa, band = pathfit._curvature_rows(xy + d[:, None] * normal, normal)
        J = sparse.csr_matrix((band.ravel(), (rows, cols)), shape=(n - 2, n))
        P = sparse.triu(J.T @ J + pathfit._OFFSET_WEIGHT * eye, format="csc")
        q = J.T @ (kappa - J @ d)
        solver = osqp.OSQP()
        solver.setup(P, q, eye, lo, hi, verbose=False, eps_abs=1e-7, eps_rel=1e-7, polishing=True, max_iter=20000)
        d = np.clip(solver.solve(raise_error=False).x, lo, hi)
    return d


def bench_fit(label: str, network, n_routes: int) -> dict | None:
    """The corridor fit on the stretches of ``n_routes`` random drivable routes (None: no route needs one)."""
    routing, vehicle = RoutingConfig(), VehicleConfig()
    router = pathfit.make_router(network, routing)
    points = sample_lane_points(network, np.random.default_rng(1), 2 * n_routes, min_separation=1.0, kerb_only=False)
    target = routing.curvature_ratio * np.tan(vehicle.steer_max) / vehicle.wheelbase
    clearance = 0.5 * vehicle.width + routing.edge_clearance
    stretches = []
    for a, b in zip(points[::2], points[1::2], strict=True):
        smoothed = smooth_route(router.route(a, b), routing.smooth_window, routing.smooth_order)
        stretches += [inputs for _, inputs in pathfit.fit_stretches(smoothed, target, clearance)]
    if not stretches:
        return None
    pathfit._fit_stretch(*stretches[0])  # the osqp import, untimed
    times = {}
    offsets = {}
    for name, fit in (("built", pathfit._fit_stretch), ("sparse", fit_by_sparse_products)):
        t = time.perf_counter()
        offsets[name] = [fit(*inputs) for inputs in stretches]
        times[name] = (time.perf_counter() - t) / len(stretches)
    difference = max(float(np.abs(x - y).max()) for x, y in zip(offsets["built"], offsets["sparse"], strict=True))
    return {
        "map": label,
        "routes": n_routes,
        "stretches": len(stretches),
        "points_per_stretch": float(np.mean([len(inputs[0]) for inputs in stretches])),
        "built_ms": 1000 * times["built"],
        "sparse_products_ms": 1000 * times["sparse"],
        "speedup": times["sparse"] / times["built"],
        "max_offset_difference_m": difference,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=500)
    parser.add_argument("--fit-routes", type=int, default=150, help="routes per map for the corridor fit (0: skip)")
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
        # parsed each time: ``load_map`` returns a network it has loaded once before
        cases.append((name, lambda path=path, name=name: network_from_xodr(read_xodr(path), name, str(path))))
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
    fits = []
    for name in ("Town02", "Town04") if args.fit_routes > 0 else ():
        path = shared_map(name)
        if path is None:
            print(f"skip the corridor fit on {name}: not found in ../shared/maps (set LMMCODRIVE_TEST_MAPS)")
        elif (fit := bench_fit(name, load_map(path), args.fit_routes)) is not None:
            fits.append(fit)
    fit_table = print_table(
        "Corridor fit: ms per stretch, matrices from the Jacobian's band vs scipy's sparse products",
        ["map", "routes", "stretches", "points per stretch", "built ms", "sparse products ms", "speedup",
         "max |offset difference| m"],
        [[f["map"], f["routes"], f["stretches"], f["points_per_stretch"], f["built_ms"], f["sparse_products_ms"],
          f["speedup"], f["max_offset_difference_m"]] for f in fits],
    )  # fmt: skip
    write_json(
        "routing",
        {"generate_builtin_s": generate_s, "results": results, "table": table, "fits": fits, "fit_table": fit_table},
        args.out,
    )


if __name__ == "__main__":
    main()
