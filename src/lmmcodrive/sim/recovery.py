"""Bringing a car that stands off its path back onto it: a drivable connector from its pose into its route.

A car that braked hard in a turn, or swerved for another car, can come to rest a metre or so off its reference and
pointing away from it. From rest, a tracking MPC with DESIGN's weights (no heading cost, steering weighted 100x
the speed error) finds standing still cheaper than steering back, and the car stands for good (seen on Town04: a
car 1.2 m inside a right turn, 0.6 rad off, at rest for 140 s, and the cars behind it queued up). Routing again
from the projection of its pose does not help: the new route starts on the lane, as far from the car as before.

The world therefore splices a connector into the route: a cubic Hermite curve from the car's pose (position and
heading) to the first route point ahead at which the curve stays under the target curvature, then the rest of the
route. The planner then starts on its reference with no error and drives the car back in its own lane corridor.
"""

from __future__ import annotations

import numpy as np

from lmmcodrive.routing import Route, _make_route

#: Connector lengths tried [m], shortest first.
_REACH = np.arange(4.0, 40.1, 2.0)


def _hermite(p0: np.ndarray, t0: np.ndarray, p1: np.ndarray, t1: np.ndarray, n: int):
    """Points ``(n, 2)`` and curvature ``(n,)`` [1/m] of the cubic Hermite curve from ``p0`` (unit tangent ``t0``)
    to ``p1`` (``t1``), tangent lengths equal to the chord."""
    m = np.linalg.norm(p1 - p0)
    t = np.linspace(0.0, 1.0, n)[:, None]
    h = ((2 * t**3 - 3 * t**2 + 1), (t**3 - 2 * t**2 + t), (-2 * t**3 + 3 * t**2), (t**3 - t**2))
    d1 = ((6 * t**2 - 6 * t), (3 * t**2 - 4 * t + 1), (-6 * t**2 + 6 * t), (3 * t**2 - 2 * t))
    d2 = ((12 * t - 6), (6 * t - 4), (-12 * t + 6), (6 * t - 2))
    coef = (p0, m * t0, p1, m * t1)
    p = sum(hk * c for hk, c in zip(h, coef, strict=True))
    v = sum(hk * c for hk, c in zip(d1, coef, strict=True))
    a = sum(hk * c for hk, c in zip(d2, coef, strict=True))
    speed = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    return p, (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / speed**3


def off_route(route: Route, pose: np.ndarray, index: int) -> tuple[float, float]:
    """Lateral distance [m] and heading error [rad] of ``pose = (x, y, yaw)`` from route point ``index``."""
    normal = np.array([-np.sin(route.yaw[index]), np.cos(route.yaw[index])])
    lateral = float(abs((pose[:2] - route.xy[index]) @ normal))
    heading = float(abs((pose[2] - route.yaw[index] + np.pi) % (2 * np.pi) - np.pi))
    return lateral, heading


def connect_from_pose(route: Route, pose: np.ndarray, index: int, target: float, room: float) -> Route | None:
    """``route`` from ``pose = (x, y, yaw)`` on: a connector to the nearest point ahead of route point ``index``
    that it reaches with |curvature| <= ``target`` [1/m], then the route from there. The connector's corridor is
    the route's, moved with it and widened to leave ``room`` [m] on either side of it. None if no point within
    40 m can be reached so."""
    p0 = np.asarray(pose[:2], dtype=float)
    t0 = np.array([np.cos(pose[2]), np.sin(pose[2])])
    for reach in _REACH:
        j = int(np.searchsorted(route.s, route.s[index] + reach))
        if j >= len(route.xy) - 1:
            return None
        p1 = route.xy[j]
        if (p1 - p0) @ t0 <= 0.0:  # behind the car: no forward connector
            continue
        t1 = np.array([np.cos(route.yaw[j]), np.sin(route.yaw[j])])
        n = max(3, int(np.ceil(np.linalg.norm(p1 - p0) / 0.5)) + 1)
        xy, kappa = _hermite(p0, t0, p1, t1, n)
        if np.abs(kappa).max() > target:
            continue
        near = np.clip(np.searchsorted(route.s, np.linspace(route.s[index], route.s[j], n)), 0, j)
        normal = np.column_stack((-np.sin(route.yaw[near]), np.cos(route.yaw[near])))
        shift = np.sum((xy - route.xy[near]) * normal, axis=1)
        corridor = route.corridor[near] - shift[:, None]
        corridor = np.column_stack((np.minimum(corridor[:, 0], -room), np.maximum(corridor[:, 1], room)))
        xy_all = np.concatenate((xy[:-1], route.xy[j:]))
        corridor_all = np.concatenate((corridor[:-1], route.corridor[j:]))
        return _make_route(xy_all, route.segments, route.start, route.goal, corridor_all)
    return None
