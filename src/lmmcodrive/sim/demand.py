"""Passenger demand (DESIGN §4): fixed roadside request points per map, and seeded request waves per episode."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmmcodrive.config import DemandConfig
from lmmcodrive.errors import MapError
from lmmcodrive.maps.network import LanePoint, RoadNetwork, sample_lane_points
from lmmcodrive.routing import Router


@dataclass(frozen=True)
class Request:
    """A passenger request: id, request time [s], pick-up and drop-off points, route length between them [m]."""

    id: int
    time: float
    origin: LanePoint
    destination: LanePoint
    trip_distance: float


def request_points(
    network: RoadNetwork, config: DemandConfig, intervals: dict[int, tuple[float, float]] | None = None
) -> list[LanePoint]:
    """The map's roadside request points (kerb lanes, outside junctions), fixed by ``points_seed``; ``intervals``:
    where points may lie (``Router.routable_intervals``: where a route can reach and leave them)."""
    rng = np.random.default_rng(config.points_seed)
    return sample_lane_points(
        network, rng, config.request_points, min_separation=config.point_separation, intervals=intervals
    )


def point_distances(router: Router, points: list[LanePoint]) -> np.ndarray:
    """Route distances ``(P, P)`` [m] between request points (row: from, column: to)."""
    return np.stack([router.distances_from(p, points) for p in points])


def generate_requests(
    points: list[LanePoint],
    distances: np.ndarray,
    rng: np.random.Generator,
    config: DemandConfig,
    until: float | None = None,
) -> list[Request]:
    """All requests of an episode: ``initial_requests`` at t = 0, then 0..``wave_max`` every ``wave_interval``
    seconds up to ``duration`` or ``until`` (the episode's time cap), whichever comes first: demand past the cap is
    never generated (a huge duration with a short cap finishes). The waves' sizes are drawn first, then every
    request's origin and destination, and the world draws from the same generator after them: a cap shorter than
    ``duration`` draws fewer waves, so its requests' points and the world's draws differ from the uncapped
    episode's (the same seed with a shorter cap is another episode, not its first part). Origin and destination
    are distinct request points at least ``min_trip`` apart."""
    ok = np.isfinite(distances) & (distances >= config.min_trip)
    np.fill_diagonal(ok, False)
    origins = np.flatnonzero(ok.any(axis=1))
    if len(origins) == 0:
        raise MapError(f"no two request points are at least {config.min_trip:g} m apart by road")
    times = [0.0] * config.initial_requests
    wave = 1
    last = config.duration if until is None else min(config.duration, until)
    while wave * config.wave_interval <= last + 1e-9:
        times += [wave * config.wave_interval] * int(rng.integers(0, config.wave_max + 1))
        wave += 1
    requests = []
    for rid, t in enumerate(times):
        o = int(rng.choice(origins))
        d = int(rng.choice(np.flatnonzero(ok[o])))
        requests.append(Request(rid, float(t), points[o], points[d], float(distances[o, d])))
    return requests
