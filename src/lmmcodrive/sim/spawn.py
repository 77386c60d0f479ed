"""Where the fleet starts: positions on the kerb lanes, a separation apart, shrinking it down to a floor where the
fleet does not fit, and packing every driving lane at the floor (``World``'s start)."""

from __future__ import annotations

import logging

import numpy as np

from lmmcodrive.errors import ConfigError
from lmmcodrive.maps.network import LanePoint, RoadNetwork, sample_lane_points

log = logging.getLogger(__name__)


def min_spawn_separation(vehicle) -> float:
    """The least distance between start positions [m]: a car length and a metre."""
    return vehicle.length + 1.0


def spawn_points(
    network: RoadNetwork,
    rng: np.random.Generator,
    n: int,
    separation: float,
    floor: float | None = None,
    intervals: dict[int, tuple[float, float]] | None = None,
) -> list[LanePoint]:
    """Start positions of ``n`` vehicles on the kerb lanes, ``separation`` [m] apart. Where that many do not fit,
    the separation shrinks (by a fifth at a time) down to ``floor`` [m] (default ``separation``: no shrinking), and
    at the floor every driving lane is used (sampled, then packed, ``_fill``); ``ConfigError`` saying how many fit
    if they still do not. ``intervals``: where on each segment a car may start (``Router.routable_intervals``
    with ``arrive=False``: where a route can leave from)."""
    floor = separation if floor is None else min(floor, separation)
    gap = separation
    while True:
        points = sample_lane_points(network, rng, n, min_separation=gap, partial=True, intervals=intervals)
        if len(points) == n:
            break
        if gap <= floor + 1e-9:
            points = sample_lane_points(
                network, rng, n, min_separation=floor, kerb_only=False, partial=True, intervals=intervals
            )
            if len(points) == n:
                break
            room = _fill(network, floor, intervals=intervals)
            if len(room) < n:
                fit = max(len(room), len(points))
                raise ConfigError(
                    f"fleet.vehicles: {n} vehicles do not fit on {network.name}: {fit} fit {floor:g} m apart "
                    "(the least spawn separation, a car length and a metre) on its driving lanes; ask for fewer"
                )
            points = [room[k] for k in sorted(rng.choice(len(room), n, replace=False))]
            break
        gap = max(floor, 0.8 * gap)
    if gap < separation:
        log.info("%d vehicles on %s start %.3g m apart (fleet.spawn_separation %g)", n, network.name, gap, separation)
    return points


def _fill(network: RoadNetwork, separation: float, margin: float = 5.0, intervals=None) -> list[LanePoint]:
    """Every start position ``separation`` [m] apart that the driving lanes of the strongly connected component
    hold: points every ``separation`` metres along each lane outside junctions (kerb lanes first), kept where no
    point already kept is closer (a greedy packing, about what the lanes can take)."""
    spans = {i: (margin, network.segments[i].length - margin) for i in network.component}
    if intervals is not None:
        length = {i: network.segments[i].length for i in intervals}
        spans = {i: (max(lo, margin), min(hi, length[i] - margin)) for i, (lo, hi) in intervals.items()}
    segs = [network.segments[i] for i in sorted(spans)]
    segs = [g for g in segs if not g.is_junction and spans[g.index][1] > spans[g.index][0]]
    segs.sort(key=lambda g: not g.is_rightmost)
    kept: list[LanePoint] = []
    xy = np.empty((0, 2))
    for seg in segs:
        lo, hi = spans[seg.index]
        for s in np.arange(lo, hi + 1e-9, separation):
            p = seg.point_at(float(s))
            if len(xy) and (np.hypot(xy[:, 0] - p.x, xy[:, 1] - p.y) < separation).any():
                continue
            kept.append(p)
            xy = np.vstack((xy, [p.x, p.y]))
    return kept
