"""Resolving a deadlock: one car of the knot backs off, then yields.

The junction gate (``sim.junctions``) keeps most knots from forming; this resolves those that form anyway: two
cars nose to side inside a junction, four cars in a pinwheel where each stands across the path of the next. No car
of such a knot can move forwards without contact, and a planner that keeps every pair apart keeps them all
standing. Once a knot (``sim.deadlock``) has lived ``after`` seconds, the world picks one of its cars by
``choose``:

- it stands (``|v| <= standstill``) and cannot move forwards: a car's box, moved along its own path ahead by up to
  ``look`` metres, meets another car's box (grown by ``margin`` on every side);
- it stands in the way of another car of the knot (the same test, from that car);
- it has room behind it: its box, moved straight back along its heading in steps of ``step`` metres, meets no
  other box and stays on the road (its rear axle within ``road_reach`` metres of a lane centreline) for
  ``clearance`` metres more than it will back off, which is at least ``min_distance`` and at most ``distance``.

Of these, the car in the way of most others backs off (then the one with most room, then the higher index: the
later car yields). If none qualifies but one would except for a car standing close behind it, that car backs off
first (the one with most room). A knot has one back-off at a time: the next one may start ``cooldown`` seconds
after the last car has stopped reversing.

The car reverses straight back at up to ``speed`` m/s, planned like every other car (its state handed to the
planner flipped, ``plan.reference.RefWindow.orient``), while the cars it stood in the way of or was stopped by
hold; with them its pairs keep a smaller margin (``plan.admm``), with every other car the usual one. Then it stops,
takes a connector back into its route, and yields: it holds where it stands until its path ahead is clear for
``look`` metres and the cars it stood in the way of or was stopped by have moved ``moved`` metres, or ``hold``
seconds have passed. A manoeuvre that has not ended after ``timeout`` seconds brakes to a stop and ends.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lmmcodrive.geometry import boxes_overlap
from lmmcodrive.routing import Route


@dataclass(frozen=True)
class BackoffRule:
    """Thresholds of the back-off (see the module docstring): times [s], distances [m], speeds [m/s]."""

    after: float = 10.0
    look: float = 3.0
    margin: float = 0.2
    step: float = 0.5
    distance: float = 6.0
    min_distance: float = 2.0
    clearance: float = 1.0
    road_reach: float = 2.5
    speed: float = 1.5
    standstill: float = 0.05
    hold: float = 10.0
    moved: float = 4.0
    cooldown: float = 5.0
    timeout: float = 15.0


@dataclass(frozen=True)
class Footprints:
    """The fleet's boxes now: centres ``(N, 2)`` [m], headings ``(N,)`` [rad], and the car's size [m]."""

    centres: np.ndarray
    yaw: np.ndarray
    length: float
    width: float

    def hits(self, centres: np.ndarray, yaw: np.ndarray, skip: int, margin: float) -> np.ndarray:
        """Which cars ``(N,)`` a box of the car's size at any of the poses ``centres: (M, 2)``, ``yaw: (M,)`` meets,
        both boxes grown by ``margin / 2`` on every side (car ``skip`` itself never)."""
        n, m = len(self.centres), len(centres)
        if m == 0:
            return np.zeros(n, dtype=bool)
        a = np.repeat(np.arange(m), n)
        b = np.tile(np.arange(n), m)
        touch = boxes_overlap(
            centres[a], yaw[a], self.centres[b], self.yaw[b], self.length + margin, self.width + margin
        ).reshape(m, n)
        out = touch.any(axis=0)
        out[skip] = False
        return out


def sweep_ahead(path_xy: np.ndarray, path_yaw: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Box centres ``(M, 2)`` and headings ``(M,)`` of a car whose rear axle follows ``path_xy: (M, 2)``
    (headings ``path_yaw``), its box centred ``offset`` [m] ahead of the axle."""
    direction = np.column_stack((np.cos(path_yaw), np.sin(path_yaw)))
    return path_xy + offset * direction, path_yaw


def blocked_by(i: int, path_xy: np.ndarray, path_yaw: np.ndarray, boxes: Footprints, offset: float, margin: float):
    """The cars ``(N,)`` bool that car ``i``'s box meets along its path ahead ``path_xy, path_yaw``."""
    c, yaw = sweep_ahead(path_xy, path_yaw, offset)
    return boxes.hits(c, yaw, i, margin)


def behind(i: int, pose: np.ndarray, boxes: Footprints, offset: float, rule: BackoffRule) -> np.ndarray:
    """The cars ``(N,)`` bool whose boxes car ``i`` at ``pose`` would meet backing straight off by up to
    ``rule.min_distance + rule.clearance`` metres: those that leave it too little room to back off."""
    back = -np.array([np.cos(pose[2]), np.sin(pose[2])])
    d = np.arange(rule.step, rule.min_distance + rule.clearance + 1e-9, rule.step)
    centres = pose[:2] + d[:, None] * back - offset * back
    return boxes.hits(centres, np.full(len(d), pose[2]), i, rule.margin)


def room_behind(
    i: int, pose: np.ndarray, boxes: Footprints, offset: float, rule: BackoffRule, on_road: Callable[[np.ndarray], bool]
) -> float:
    """How far [m] car ``i`` at ``pose = (x, y, yaw)`` can back straight off (in steps of ``rule.step``, at most
    ``rule.distance + rule.clearance``) with its box meeting no other and its rear axle on the road: 0 if not one
    step."""
    back = -np.array([np.cos(pose[2]), np.sin(pose[2])])
    room = 0.0
    for d in np.arange(rule.step, rule.distance + rule.clearance + 1e-9, rule.step):
        axle = pose[:2] + d * back
        centre = axle - offset * back
        if boxes.hits(centre[None], np.array([pose[2]]), i, rule.margin).any() or not on_road(axle):
            break
        room = float(d)
    return room


def choose(
    members: list[int],
    x: np.ndarray,
    paths: dict[int, tuple[np.ndarray, np.ndarray]],
    boxes: Footprints,
    offset: float,
    rule: BackoffRule,
    on_road: Callable[[np.ndarray], bool],
) -> tuple[int, float] | None:
    """The car of a knot that backs off and how far [m], or None (see the module docstring).

    Args:
        members: the knot's cars; x: every car's state ``(N, 4)`` (rear axle, heading, speed).
        paths: each member's path ahead over ``rule.look`` metres, rear-axle points and headings.
        boxes: every car's footprint; offset: box centre ahead of the rear axle [m].
        on_road: whether a rear-axle position ``(2,)`` is on the road.
    """
    blocked = {i: blocked_by(i, *paths[i], boxes, offset, rule.margin) for i in members if i in paths}
    distances: dict[int, float] = {}

    def distance(i: int) -> float:
        if i not in distances:
            room = room_behind(i, x[i, :3], boxes, offset, rule, on_road)
            distances[i] = min(rule.distance, room - rule.clearance)
        return distances[i]

    standing = [i for i in sorted(blocked) if abs(float(x[i, 3])) <= rule.standstill and blocked[i].any()]
    in_way_of = {i: sum(1 for j in blocked if j != i and blocked[j][i]) for i in standing}
    best: tuple | None = None
    for i in standing:
        if in_way_of[i] == 0 or distance(i) < rule.min_distance - 1e-9:
            continue
        key = (in_way_of[i], distance(i), i)
        if best is None or key > best[0]:
            best = (key, i, distance(i))
    if best is None:  # a car in the way that cannot back off for the car behind it: that car backs off first
        for i in standing:
            if in_way_of[i] == 0:
                continue
            for k in np.flatnonzero(behind(i, x[i, :3], boxes, offset, rule)):
                k = int(k)
                if k in standing and distance(k) >= rule.min_distance - 1e-9:
                    key = (0, distance(k), k)
                    if best is None or key > best[0]:
                        best = (key, k, distance(k))
    return None if best is None else (best[1], best[2])


@dataclass
class Manoeuvre:
    """A car's back-off (``sim.backoff``): while ``reversing`` it drives its back path, then it yields; the knot it
    resolves; the cars it stood in the way of or was stopped by (they hold while it reverses, and it yields until
    they have moved on) and where they were when it began to yield; the route it left, its speeds and its progress
    there; when it started and when this phase did [s]."""

    knot: int
    conflicts: tuple[int, ...]
    route: Route
    speeds: np.ndarray
    progress: int
    start: float
    since: float
    reversing: bool = True
    conflicts_xy: np.ndarray | None = None
