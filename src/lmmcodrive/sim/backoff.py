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
first (the one with most room). A knot of one car that stands off its path (slower than ``astray_speed``: it
creeps) where no connector reaches its route backs off too, though nothing blocks it: the distance gives the
connector its run-up. A knot has one back-off at a time: the next one may start ``cooldown`` seconds
after the last car has stopped reversing.

The car reverses straight back at up to ``speed`` m/s, planned like every other car (its state handed to the
planner flipped, ``plan.reference.RefWindow.orient``), while the cars it stood in the way of or was stopped by
hold; with them its pairs keep a smaller margin (``plan.admm``), with every other car the usual one. Then it stops,
takes a connector back into its route, and yields: it holds where it stands until its path ahead is clear for
``look`` metres and the cars it stood in the way of or was stopped by have moved ``moved`` metres, or ``hold``
seconds have passed. A manoeuvre that has not ended after ``timeout`` seconds brakes to a stop and ends.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np

from lmmcodrive.geometry import boxes_overlap
from lmmcodrive.jit import JIT
from lmmcodrive.plan.reference import MIN_ROOM, speed_profile
from lmmcodrive.routing import Route, _make_route
from lmmcodrive.sim.records import Status
from lmmcodrive.sim.recovery import connect_from_pose, off_route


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
    astray_speed: float = 0.5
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
        out = np.zeros(n, dtype=bool)
        if m == 0:
            return out
        # Two such boxes whose centres are farther apart than two half-diagonals cannot meet: only the pose-car
        # pairs within that reach go to the exact test (the same answer as testing all m * n, in a jam a few
        # dozen pairs instead of thousands). The reach is padded by a millimetre against rounding.
        length, width = self.length + margin, self.width + margin
        a, b = _within(
            np.ascontiguousarray(centres, dtype=float), np.ascontiguousarray(self.centres, dtype=float),
            float(np.hypot(length, width)) + 1e-3,
        )  # fmt: skip
        if len(a):
            touch = boxes_overlap(centres[a], yaw[a], self.centres[b], self.yaw[b], length, width)
            out[b[touch]] = True
        out[skip] = False
        return out


@nb.njit(**JIT)
def _within(poses, cars, reach):
    """The pairs ``(a, b)`` of pose ``a`` and car ``b`` whose centres are at most ``reach`` apart, pose by pose."""
    m, n = poses.shape[0], cars.shape[0]
    a = np.empty(m * n, dtype=np.int64)
    b = np.empty(m * n, dtype=np.int64)
    k = 0
    r2 = reach * reach
    for i in range(m):
        for j in range(n):
            dx, dy = poses[i, 0] - cars[j, 0], poses[i, 1] - cars[j, 1]
            if dx * dx + dy * dy <= r2:
                a[k], b[k] = i, j
                k += 1
    return a[:k], b[:k]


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
    astray: frozenset[int] = frozenset(),
) -> tuple[int, float] | None:
    """The car of a knot that backs off and how far [m], or None (see the module docstring).

    Args:
        members: the knot's cars; x: every car's state ``(N, 4)`` (rear axle, heading, speed).
        paths: each member's path ahead over ``rule.look`` metres, rear-axle points and headings.
        boxes: every car's footprint; offset: box centre ahead of the rear axle [m].
        on_road: whether a rear-axle position ``(2,)`` is on the road.
        astray: cars standing off their path that no connector reaches from where they stand; alone in a knot,
            such a car backs off though nothing blocks it, for the run-up a connector needs (when slower than
            ``rule.astray_speed``: such a car creeps, its plans turning it no further towards its path).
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
    if best is None and len(members) == 1 and members[0] in astray:
        i = members[0]
        if abs(float(x[i, 3])) <= rule.astray_speed and distance(i) >= rule.min_distance - 1e-9:
            best = ((0, distance(i), i), i, distance(i))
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


class BackoffManoeuvres:
    """The world's back-off manoeuvres (``World`` mixes them in; they act on its fleet arrays and routes): start
    one in each knot that has lasted ``backoff.after`` seconds (``choose``), drive the reversing car back
    (``_reverse_step``), end a back-off once the car has yielded, and hold the cars it stood in the way of
    (``_hold_yielding``)."""

    def _hold_yielding(self) -> None:
        """While a car backs off, the cars it stood in the way of or was stopped by hold where they stand; once it
        has, it holds while it yields (``sim.backoff``)."""
        for i, m in self.manoeuvres.items():
            for j in m.conflicts if m.reversing else (i,):
                if self.routes[j] is not None and j not in self._replan:
                    self.holds[j] = 0.0

    def _footprints(self) -> Footprints:
        v = self.config.vehicle
        return Footprints(self.footprint_centres(), self.x[:, 2].copy(), v.length, v.width)

    def _on_road(self, xy: np.ndarray) -> bool:
        p = self.router.project(np.asarray(xy, dtype=float))
        return math.hypot(p.x - xy[0], p.y - xy[1]) <= self.backoff.road_reach

    def _resolve_knots(self) -> None:
        """End the back-offs that are done, and start one in each knot that has lasted ``backoff.after`` seconds
        and has none going."""
        rule, v = self.backoff, self.config.vehicle
        for i, m in list(self.manoeuvres.items()):
            if m.reversing:
                self._reverse_step(i, m)
            elif self.routes[i] is None or self.time - m.since >= rule.hold - 1e-9 or self._yielded(i, m):
                del self.manoeuvres[i]
        # a knot waits while one of its cars reverses, and ``cooldown`` seconds after, while it yields
        busy = {m.knot for m in self.manoeuvres.values() if m.reversing or self.time - m.since < rule.cooldown - 1e-9}
        for knot in self.deadlocks.open:
            if knot.id in busy or self.time - knot.start < rule.after - 1e-9:
                continue
            members = [i for i in sorted(knot.members) if i not in self.manoeuvres and i not in self._replan]
            paths = {i: self.path_ahead(i, rule.look, rule.step) for i in members if self.routes[i] is not None}
            astray = frozenset(members) if len(members) == 1 and self._astray(members[0]) else frozenset()
            picked = choose(members, self.x, paths, self._footprints(), v.center_offset, rule, self._on_road, astray)
            if picked is not None:
                self._start_backoff(picked[0], picked[1], knot.id)

    def _astray(self, i: int) -> bool:
        """Car ``i`` stands off its path (``routing.recover_offset``, ``recover_heading``) and no connector reaches
        its route from where it stands (traced on the generated star town, Hungarian episode 2: a car that had
        swerved round a car braking ahead stood 60 degrees off its lane for 230 s, routed again from where it stood
        every 10 s, creeping further off)."""
        route = self.routes[i]
        if route is None:
            return False
        rc = self.config.routing
        lateral, heading = off_route(route, self.x[i, :3], int(self.progress[i]))
        if lateral <= rc.recover_offset and heading <= rc.recover_heading:
            return False
        return self._connector(i, route, int(self.progress[i])) is None

    def _connector(self, i: int, route: Route, index: int) -> Route | None:
        """``sim.recovery.connect_from_pose`` from car ``i``'s pose into ``route`` ahead of point ``index``, at
        most ``routing.curvature_ratio`` of full lock, leaving ``MIN_ROOM`` beside the car; None if none fits."""
        v = self.config.vehicle
        target = self.config.routing.curvature_ratio * np.tan(v.steer_max) / v.wheelbase
        return connect_from_pose(route, self.x[i, :3], index, target, 0.5 * v.width + MIN_ROOM)

    def _yielded(self, i: int, m: Manoeuvre) -> bool:
        """A car that backed off has yielded once its path ahead is clear and the cars it stood in the way of or
        was stopped by have moved ``backoff.moved`` metres since it began to yield."""
        if self._blocked(i).any():
            return False
        if not m.conflicts:
            return True
        moved = np.linalg.norm(self.x[list(m.conflicts), :2] - m.conflicts_xy, axis=1)
        return bool((moved >= self.backoff.moved - 1e-9).all())

    def _blocked(self, i: int) -> np.ndarray:
        rule = self.backoff
        path = self.path_ahead(i, rule.look, rule.step)
        return blocked_by(i, *path, self._footprints(), self.config.vehicle.center_offset, rule.margin)

    def _start_backoff(self, i: int, distance: float, knot: int) -> None:
        """Car ``i`` reverses ``distance`` [m] straight back: its route becomes the back path, in its flipped
        frame (heading + pi), driven at up to ``backoff.speed``."""
        rule, p = self.backoff, self.config.planner
        others = frozenset(next(k.members for k in self.deadlocks.open if k.id == knot) - {i})
        stopped_by = set(np.flatnonzero(self._blocked(i)).tolist())
        in_way_of = {j for j in others if self.routes[j] is not None and self._blocked(j)[i]}
        conflicts = tuple(sorted(stopped_by | in_way_of))
        self.manoeuvres[i] = Manoeuvre(
            knot, conflicts, self.routes[i], self.speeds[i], int(self.progress[i]), self.time, self.time
        )
        back = np.array([-math.cos(self.x[i, 2]), -math.sin(self.x[i, 2])])
        d = np.arange(0.0, distance + 1e-9, rule.step)
        old = self.routes[i]
        path = _make_route(self.x[i, :2] + d[:, None] * back, old.segments, old.start, old.goal)
        self.routes[i], self.speeds[i] = path, speed_profile(path, rule.speed, p.a_lat, p.a_dec)
        self.junction_of[i] = None
        self.progress[i] = 0
        self.x[i, 3] = 0.0  # at a standstill (|v| <= backoff.standstill)
        self.U[i] = 0.0
        self.reversing[i] = True
        self.backoffs += 1

    def _reverse_step(self, i: int, m: Manoeuvre) -> None:
        """A reversing car: brake at the timeout; once it stands at the end of its back path (or after the
        timeout), back into its own frame, a connector into the route it left, and yield."""
        rule = self.backoff
        late = self.time - m.start >= rule.timeout - 1e-9
        if late:
            self.speeds[i] = np.zeros_like(self.speeds[i])
        if abs(float(self.x[i, 3])) > rule.standstill or (self.route_left()[i] > rule.step and not late):
            return
        self.reversing[i] = False
        self.x[i, 3] = 0.0
        self.U[i] = 0.0
        route = m.route
        lo = max(0, m.progress - 2 * self.config.planner.window_size)
        near = lo + int(np.argmin(np.sum((route.xy[lo : m.progress + 1] - self.x[i, :2]) ** 2, axis=1)))
        joined = self._connector(i, route, near)
        v_max = self.config.planner.v_cruise if self.status[i] == Status.FREE else self.config.planner.v_ref
        if joined is not None:
            p = self.config.planner
            self._assign_route(i, joined, speed_profile(joined, v_max, p.a_lat, p.a_dec))
        elif self._route_or_none(i, route.goal, v_max) is None:
            self._route_ahead(i, v_max)
        m.reversing, m.since = False, self.time
        m.conflicts_xy = self.x[list(m.conflicts), :2].copy()
