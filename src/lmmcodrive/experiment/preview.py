"""The map preview job: load the map, route a handful of random trips, draw them, summarise."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.errors import MapError
from lmmcodrive.maps import load_map, sample_lane_points
from lmmcodrive.pathfit import drivable_route, make_router
from lmmcodrive.render.mapplot import save_network_png
from lmmcodrive.routing import Route, Router


def random_trips(router: Router, rng: np.random.Generator, n: int, min_trip: float) -> list[Route]:
    """``n`` routes between random kerb-side points at least ``min_trip`` [m] apart (straight line)."""
    points = sample_lane_points(router.network, rng, 2 * n + 20, min_separation=5.0,
                                intervals=router.routable_intervals())  # fmt: skip
    routes: list[Route] = []
    unused = list(points)
    while unused and len(routes) < n:
        a = unused.pop(0)
        far = [p for p in unused if np.hypot(p.x - a.x, p.y - a.y) >= min_trip]
        if far:
            b = far[0]
            unused.remove(b)
            routes.append(router.route(a, b))
    if len(routes) < n:
        raise MapError(f"{router.network.source}: found only {len(routes)} trips of at least {min_trip:g} m")
    return routes


def run_preview(config: ExperimentConfig, run_dir: Path, network=None) -> dict[str, Any]:
    """Write ``map.png`` and ``summary.json`` into ``run_dir``; return the summary. ``network``: the map loaded
    already (else it is loaded here)."""
    t0 = time.perf_counter()
    network = network or load_map(config.map.name, step=config.map.step)
    if not config.routing.lane_changes:
        network = network.without_lane_changes()
    load_s = time.perf_counter() - t0
    router = make_router(network, config.routing)
    rng = np.random.default_rng(config.preview.seed)
    t1 = time.perf_counter()
    routes = [
        drivable_route(r, config.routing, config.vehicle)
        for r in random_trips(router, rng, config.preview.trips, config.preview.min_trip)
    ]
    route_s = time.perf_counter() - t1
    save_network_png(run_dir / "map.png", network, routes, title=f"{network.name}: {len(routes)} routed trips")
    summary = {
        **network.summary(),
        "routable_lane_km": round(router.routable_length() / 1000.0, 3),
        "routes_planned": len(routes),
        "route_km": round(sum(r.length for r in routes) / 1000.0, 3),
        "load_s": round(load_s, 3),
        "routing_s": round(route_s, 3),
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary
