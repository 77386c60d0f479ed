"""Hand-built planning scenarios: straight references, vehicles on collision courses."""

from __future__ import annotations

import numpy as np

from lmmcodrive.config import VehicleConfig
from lmmcodrive.geometry import boxes_overlap
from lmmcodrive.maps.network import LanePoint
from lmmcodrive.plan.reference import make_window, stack_windows
from lmmcodrive.routing import _make_route


def straight(start, direction, length=80.0):
    xy = np.asarray(start, float) + np.outer(np.arange(0.0, length + 1.0), direction)
    p = LanePoint(0, 0.0, float(xy[0, 0]), float(xy[0, 1]), 0.0)
    return _make_route(xy, (0,), p, p)


def scenario(starts, directions, speeds, v_ref=None, horizon=15):
    """``x0: (N, 4)``, ``U0: (N, T, 2)`` zeros, reference windows; ``v_ref`` per vehicle (default 10 m/s)."""
    v_ref = v_ref or [10.0] * len(starts)
    routes = [straight(s, d) for s, d in zip(starts, directions, strict=True)]
    ref = stack_windows([make_window(r, np.full(len(r.xy), vr), 0, 0, 45) for r, vr in zip(routes, v_ref, strict=True)])
    x0 = np.array([[*s, np.arctan2(d[1], d[0]), v] for s, d, v in zip(starts, directions, speeds, strict=True)])
    return x0, np.zeros((len(starts), horizon, 2)), ref


SCENARIOS = {
    # two cars reaching a junction centre together
    "crossing": scenario([(-13, -1.75), (1.75, -13)], [(1, 0), (0, 1)], [8, 8]),
    # four cars from four sides
    "four_way": scenario(
        [(-13, -1.75), (1.75, -13), (13, 1.75), (-1.75, 13)], [(1, 0), (0, 1), (-1, 0), (0, -1)], [8, 8, 8, 8]
    ),
    # a fast car 10 m behind a slow one in the same lane
    "following": scenario([(0, 0), (10, 0)], [(1, 0), (1, 0)], [10, 3], v_ref=[10.0, 3.0]),
    # opposite directions in adjacent lanes that are too close (2.2 m apart)
    "head_on": scenario([(0, 0), (30, 2.2)], [(1, 0), (-1, 0)], [9, 9]),
}


def boxes_touch(X) -> bool:
    """Whether the footprints the world checks (``VehicleConfig``'s 4.8 x 2.0 m boxes around the footprint centre)
    of any two vehicles overlap at any planned step: the safety criterion itself, which ``l >= 0`` alone does not
    imply (boxes can touch up to ``l = 0.160``, docs/architecture.md)."""
    v = VehicleConfig()
    centre = X[..., :2] + v.center_offset * np.stack((np.cos(X[..., 2]), np.sin(X[..., 2])), -1)
    a, b = np.triu_indices(len(X), k=1)
    ca, cb = centre[a, 1:].reshape(-1, 2), centre[b, 1:].reshape(-1, 2)
    ya, yb = X[a, 1:, 2].reshape(-1), X[b, 1:, 2].reshape(-1)
    return bool(boxes_overlap(ca, ya, cb, yb, v.length, v.width).any())
