"""Junction gating: a car does not enter a junction it would block.

Cooperative planning sees 1.5 s ahead (plus the braking tails); two cars whose paths cross inside a junction can
each move in far enough to block the other's way, and since cars do not reverse the knot never clears (seen on
Town02: a car turning left stopped across the path of an oncoming car that was turning too, nose to side, and eight
cars queued behind them for 440 s). Real fleets keep cars out of a junction they would block: SUMO and Autoware
do not let a car enter a junction it cannot leave, and CARLA's Traffic Manager queues unsignalised junctions by
arrival. The gate does both, each round, before the planners run:

- every car's next junction on its route is found (the run of route points whose nearest lane lies in a junction);
  a car inside a junction, or within ``approach`` metres of its entry, takes part;
- cars take the junction in the order they arrived in its approach zone (cars inside first): a car is granted
  unless its path through the junction passes within ``conflict`` metres of the path of a car granted before it
  (cars that enter from the same lane follow each other and do not conflict), or a car stands still within
  ``exit_room`` metres past its exit, on its path (within ``lateral`` of it: not a car waiting at the
  junction's other entries, which a radius around the exit point had also counted, so that two cars waiting
  beside each other's exits held each other for good once holds were kept; it could not leave), ``exit_room``
  more for each car granted before it that leaves by the same exit (``share_exit``: those take the room first,
  and the car that finds none left would stop inside; SUMO does not let a car enter a junction whose way out
  cannot hold it), or the body of a standing car comes within ``clearance`` of its path through the junction (a
  car standing at its own entry with its nose turned in, say: the car granted past it would stop inside, facing
  that nose);
- with ``pass_behind`` (``fleet.junction_pass``), a conflict with a car granted before it does not hold a car that
  would reach the first point where their paths come within ``conflict`` metres only after the other car has left
  the last such point of its own path, by ``pass_margin`` seconds: the other car at its speed now (at least
  ``pass_speed``: a slow or standing car may stay where it is), this one as early as it could be there
  (accelerating at ``pass_accel`` up to ``pass_vmax``), fronts and rears counted (``front``, ``rear`` from the rear
  axle). A reservation of the conflict zone in time (AIM's, without the server), where the plain rule reserves
  the whole path through the junction until the car has left: Town10HD's double junctions are 40 m long, and a
  car held at one entry waited for a car that had long crossed its way;
- with ``close`` (``fleet.junction_close``), two paths also conflict where two cars on them, heading along them,
  would be at the planner's collision value ``l`` (``plan.collision``: its two circles against its ellipse, either
  order) below ``close`` anywhere. Two turns about one corner of a T-junction whose paths stay 3.8 m apart pass
  the 3-m test, but bring two cars to ``l`` 0.36 (side by side in adjacent 3.5-m lanes: 0.47), where the planner
  stops both (traced on Town02: two such cars let in together stood nose to side inside for good);
- a car that is not granted holds ``hold_back`` metres before the entry: its target speed brakes to 0 there. A
  car that can no longer stop there at ``brake`` m/s^2 is granted (it is committed); a car held the round before
  stays held while it can still stop short of the entry at ``hold_brake`` m/s^2. The planners track target speeds
  late (a quadratic cost on the speed error), so a car told to stop at 3 m/s^2 runs on past the profile, and it
  had been granted, committed, the round after: traced on the built-in town, a car held 13 m before a junction at
  6 m/s entered it at 6 m/s a round later while the car it was held for crossed, which then had to stop for it.

The gate only shapes target speeds; the planners still keep every pair apart. Its decisions are pure functions of
the cars' routes and states; arrival times and the cars held are the only state carried between rounds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np

from lmmcodrive.geometry import arc_length
from lmmcodrive.jit import JIT
from lmmcodrive.maps.network import LEVEL_APART
from lmmcodrive.plan.collision import EllipseModel
from lmmcodrive.plan.kernels.ellipse import clear_distance, ellipse_into

_MODEL = EllipseModel()  # the planner's collision geometry, for ``GateRule.close``
_CIRCLES = np.array(_MODEL.circle_offsets)
_INV = 1.0 / np.array(_MODEL.semi_axes)
_CENTRE = float(_MODEL.center_offset)


@dataclass(frozen=True)
class GateRule:
    """approach, conflict, exit_room, hold_back, lateral, clearance, exit_look [m]; brake, hold_brake
    [m/s^2]; stand: a car slower than this [m/s] stands; share_exit: the room past a junction's exit must hold
    the car and each car granted before it that leaves by the same exit (else the car alone); pass_behind: a car
    may cross the path of a car granted before it where it gets there after that car has left (the module
    docstring; ``pass_margin`` [s], ``pass_speed``, ``pass_vmax`` [m/s], ``pass_accel`` [m/s^2], ``front``,
    ``rear`` [m]); close: with it, paths also conflict where cars on them would be at a collision value ``l``
    below it (the module docstring; None: the 3-m test alone)."""

    approach: float = 15.0
    conflict: float = 3.0
    exit_room: float = 8.0
    hold_back: float = 2.0
    brake: float = 3.0
    hold_brake: float = 4.5
    lag: float = 0.8
    stand: float = 0.5
    lateral: float = 1.5
    clearance: float = 1.0
    exit_look: float = 32.0
    share_exit: bool = True
    pass_behind: bool = False
    close: float | None = None
    pass_margin: float = 1.5
    pass_speed: float = 2.0
    pass_accel: float = 3.0
    pass_vmax: float = 12.0
    front: float = 3.6
    rear: float = 1.2


@dataclass(frozen=True)
class Crossing:
    """Car ``car``'s next junction ``junction``: its route points ``[enter, leave)`` inside it, how far ahead the
    entry is [m] (0 once inside), the path through it ``(K, 2)`` and its path past the exit ``(X, 2)`` [m] (empty:
    the exit point alone)."""

    car: int
    junction: int
    enter: int
    leave: int
    ahead: float
    path: np.ndarray
    exit_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


def next_crossing(
    car: int,
    xy: np.ndarray,
    s: np.ndarray,
    junction: np.ndarray,
    progress: int,
    look: float,
    exit_room: float = GateRule().exit_room,
):
    """The car's next junction run on its route from ``progress`` within ``look`` metres, or None; the crossing's
    exit path runs ``exit_room`` metres past the junction. For a car inside, the run is taken from where it entered
    (its identity across rounds) and its path from just behind the car: the way it has left behind no longer
    conflicts with anyone's."""
    j, enter, first, leave = _junction_run(s, junction, progress, look)
    if j < 0:
        return None
    # s never decreases along a route: the points within exit_room past the junction's last are one run
    end = s[leave - 1]
    past = slice(int(np.searchsorted(s, end, "left")), int(np.searchsorted(s, end + exit_room, "right")))
    return Crossing(car, j, enter, leave, max(0.0, float(s[enter] - s[progress])), xy[first:leave], xy[past])


@nb.njit(**JIT)
def _junction_run(s, junction, progress, look):
    """``next_crossing``'s search: the junction ``j`` (-1: none within ``look``), where the car entered or will
    enter its run of points, the first point of its path, and the point past the run."""
    first = progress
    if junction[progress] >= 0:  # inside one: back to where it entered
        j = junction[progress]
        enter = progress
        while enter > 0 and junction[enter - 1] == j:
            enter -= 1
        first = max(enter, progress - 2)
    else:
        enter = -1
        for k in range(progress, len(junction)):
            if s[k] - s[progress] > look:  # s never decreases: none further on is within look either
                break
            if junction[k] >= 0:
                enter = k
                break
        if enter < 0:
            return -1, -1, -1, -1
        first = enter
        j = junction[enter]
    leave = enter
    while leave < len(junction) and junction[leave] == j:
        leave += 1
    return j, enter, first, leave


def _conflict(a: Crossing, b: Crossing, rule: GateRule) -> bool:
    """Whether two paths through one junction come within ``conflict`` metres, or (with ``close``) bring two cars
    on them closer than the planner's collision value ``close`` anywhere; cars that enter along each other's path
    (from the same lane, or one already further along the other's way) follow each other and do not conflict."""
    return _paths_conflict(a.path, b.path, float(rule.conflict), _close_of(rule))


def _close_of(rule: GateRule) -> float:
    return -np.inf if rule.close is None else float(rule.close)


@nb.njit(**JIT)
def _poses(p):
    """States ``(K, 4)`` of a car on a path ``(K, 2)``: each point with the heading towards the next (the last:
    from the one before; a single point: 0), speed 0."""
    k = p.shape[0]
    out = np.zeros((k, 4))
    out[:, :2] = p
    for i in range(k - 1):
        out[i, 2] = np.arctan2(p[i + 1, 1] - p[i, 1], p[i + 1, 0] - p[i, 0])
    if k > 1:
        out[k - 1, 2] = out[k - 2, 2]
    return out


@nb.njit(**JIT)
def _too_close(xa, xb, close, value, scratch):
    """Whether two cars at states ``xa, xb: (4,)`` are at the planner's collision value ``l`` below ``close`` in
    either order (``plan.kernels.ellipse_into``; ``value: (2,)``, ``scratch: (2, 4)`` work arrays)."""
    ellipse_into(xa, xb, _CIRCLES, _INV, _CENTRE, 1.0, 1.0, False, value, scratch, scratch)
    if min(value[0], value[1]) < close:
        return True
    ellipse_into(xb, xa, _CIRCLES, _INV, _CENTRE, 1.0, 1.0, False, value, scratch, scratch)
    return min(value[0], value[1]) < close


@nb.njit(**JIT)
def _near_points(pa, pb, conflict, close):
    """``(K_a, K_b)`` bool: the point pairs of two paths within ``conflict`` metres of each other, or where two
    cars on them, heading along them, would be at a collision value ``l`` below ``close`` (``_too_close``)."""
    na, nb_ = pa.shape[0], pb.shape[0]
    near = np.zeros((na, nb_), dtype=np.bool_)
    xa, xb = _poses(pa), _poses(pb)
    reach = clear_distance(_CIRCLES, _INV, _CENTRE, close)  # rear axles farther apart are at l >= close
    value, scratch = np.empty(2), np.empty((2, 4))
    for i in range(na):
        for j in range(nb_):
            d = np.sqrt((pa[i, 0] - pb[j, 0]) ** 2 + (pa[i, 1] - pb[j, 1]) ** 2)
            near[i, j] = d < conflict or (d < reach and _too_close(xa[i], xb[j], close, value, scratch))
    return near


@nb.njit(**JIT)
def _paths_conflict(pa, pb, conflict, close=-np.inf):
    """``_conflict`` on the two paths: point distances as ``np.linalg.norm`` takes them (the root of two squares
    summed), compiled (a jam's gate asks some 18,000 times in 150 rounds at 100 CAVs); ``close`` as in
    ``_near_points`` (-inf: distances alone)."""
    na, nb_ = pa.shape[0], pb.shape[0]
    if na == 0 or nb_ == 0:
        raise ValueError("a crossing's path has no points")
    for j in range(nb_):  # a's first point on b's path: a follows b, or b follows it
        if np.sqrt((pa[0, 0] - pb[j, 0]) ** 2 + (pa[0, 1] - pb[j, 1]) ** 2) < 1.0:
            return False
    for i in range(na):
        if np.sqrt((pa[i, 0] - pb[0, 0]) ** 2 + (pa[i, 1] - pb[0, 1]) ** 2) < 1.0:
            return False
    for i in range(na):
        for j in range(nb_):
            if np.sqrt((pa[i, 0] - pb[j, 0]) ** 2 + (pa[i, 1] - pb[j, 1]) ** 2) < conflict:
                return True
    if close == -np.inf:
        return False
    xa, xb = _poses(pa), _poses(pb)
    reach = clear_distance(_CIRCLES, _INV, _CENTRE, close)
    value, scratch = np.empty(2), np.empty((2, 4))
    for i in range(na):
        for j in range(nb_):
            d = np.sqrt((pa[i, 0] - pb[j, 0]) ** 2 + (pa[i, 1] - pb[j, 1]) ** 2)
            if d < reach and _too_close(xa[i], xb[j], close, value, scratch):
                return True
    return False


def arrival_time(distance: float, v0: float, accel: float, vmax: float) -> float:
    """The least time [s] to drive ``distance`` [m] from ``v0`` [m/s], accelerating at ``accel`` [m/s^2] up to
    ``vmax`` [m/s]."""
    v0 = min(max(v0, 0.0), vmax)
    to_top = (vmax * vmax - v0 * v0) / (2.0 * accel)
    if distance <= to_top:
        return float((np.sqrt(v0 * v0 + 2.0 * accel * distance) - v0) / accel)
    return float((vmax - v0) / accel + (distance - to_top) / vmax)


def _passes_behind(c: Crossing, g: Crossing, speed: np.ndarray, rule: GateRule) -> bool:
    """Whether ``c`` reaches the first point where its path comes within ``conflict`` metres of ``g``'s only once
    ``g`` has left the last such point of its own path, ``pass_margin`` seconds before (the module docstring); for
    two crossings that conflict (``_conflict``), so that such points exist."""
    vg = float(speed[g.car])
    if vg < rule.pass_speed:
        return False
    near = _near_points(c.path, g.path, float(rule.conflict), _close_of(rule))
    first = np.flatnonzero(near.any(axis=1))[0]
    last = np.flatnonzero(near.any(axis=0))[-1]
    reach = max(c.ahead + arc_length(c.path)[first] - rule.front, 0.0)  # c's front at the first conflict point
    clear = g.ahead + arc_length(g.path)[last] + rule.rear  # g's rear past the last one
    return arrival_time(reach, float(speed[c.car]), rule.pass_accel, rule.pass_vmax) > clear / vg + rule.pass_margin


def _same_exit(a: Crossing, b: Crossing, within: float) -> bool:
    """Whether two crossings of one junction leave it at the same place (their last points within ``within``)."""
    return bool(np.hypot(*(a.path[-1] - b.path[-1])) < within)


def _exit_blocked(
    c: Crossing, standing_xy: np.ndarray, standing_ids: np.ndarray | None, rule: GateRule, room: float
) -> bool:
    """Whether a standing car other than ``c.car`` is on ``c``'s path within ``room`` metres past its exit."""
    if standing_ids is not None:
        standing_xy = standing_xy[np.asarray(standing_ids) != c.car]
    if not len(standing_xy):
        return False
    path, reach = c.path[-1:], rule.exit_room
    if len(c.exit_path):
        along = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(c.exit_path, axis=0).T))))
        path, reach = c.exit_path[along <= room], rule.lateral
    return _any_within(np.ascontiguousarray(standing_xy, dtype=float), np.ascontiguousarray(path), float(reach))


@nb.njit(**JIT)
def _any_within(points, path, reach):
    """Whether any of ``points: (S, 2)`` is within ``reach`` (strictly) of a point of ``path: (K, 2)``: numpy's
    ``norm(points[:, None] - path[None], axis=-1).min(axis=1) < reach``, its arithmetic, stopping at the first."""
    for i in range(points.shape[0]):
        for j in range(path.shape[0]):
            dx, dy = points[i, 0] - path[j, 0], points[i, 1] - path[j, 1]
            if np.sqrt(dx * dx + dy * dy) < reach:
                return True
    return False


def _obstructed(c: Crossing, boxes: np.ndarray, ids: np.ndarray, footprint: tuple[float, float], rule) -> bool:
    """Whether the footprint of a standing car other than ``c.car`` (``boxes: (S, 3)`` centre and heading) comes
    within ``clearance`` of ``c``'s path through the junction."""
    keep = ids != c.car
    if not keep.any():
        return False
    return _path_obstructed(c.path, boxes[keep], footprint[0], footprint[1], float(rule.clearance))


@nb.njit(**JIT)
def _path_obstructed(path, boxes, length, width, clearance):
    """``_obstructed``'s test: the distance from each path point to each box (its own frame, the box's half sides
    off), compiled."""
    lo_x, lo_y, hi_x, hi_y = path[:, 0].min(), path[:, 1].min(), path[:, 0].max(), path[:, 1].max()
    reach = clearance + 0.5 * np.hypot(length, width)
    for k in range(boxes.shape[0]):
        cx, cy = boxes[k, 0], boxes[k, 1]
        if cx < lo_x - reach or cx > hi_x + reach or cy < lo_y - reach or cy > hi_y + reach:
            continue
        c, s = np.cos(boxes[k, 2]), np.sin(boxes[k, 2])
        for i in range(path.shape[0]):
            dx, dy = path[i, 0] - cx, path[i, 1] - cy
            along = abs(dx * c + dy * s) - 0.5 * length
            side = abs(-dx * s + dy * c) - 0.5 * width
            if max(along, 0.0) ** 2 + max(side, 0.0) ** 2 < clearance * clearance:
                return True
    return False


@dataclass
class JunctionGate:
    """Grants junctions each round (see the module docstring); ``arrived[(car, junction)]`` is when a car first
    took part for that junction [s]; ``footprint``: the cars' (length, width) [m], for the standing cars' bodies
    (None: only their positions count)."""

    rule: GateRule = field(default_factory=GateRule)
    arrived: dict[tuple[int, int], float] = field(default_factory=dict)
    held: frozenset[int] = frozenset()  # the cars held by the last decision
    footprint: tuple[float, float] | None = None

    def decide(
        self,
        time: float,
        crossings: list[Crossing],
        speed: np.ndarray,
        standing_xy: np.ndarray,
        standing_ids: np.ndarray | None = None,
        standing_yaw: np.ndarray | None = None,
        height: np.ndarray | None = None,
    ) -> dict:
        """``{car: hold distance ahead [m]}`` for the cars that must stop before their junction.

        Args:
            crossings: each taking-part car's next junction (``next_crossing``).
            speed: ``(N,)`` [m/s] of every car; standing_xy: ``(S, 2)`` positions (footprint centres) of cars
                standing still [m], ``standing_ids: (S,)`` which cars they are (a car does not block its own
                exit) and ``standing_yaw: (S,)`` their headings [rad] (with ``footprint``: their bodies);
                ``height: (N,)`` each car's road height [m] (None: one level): a car standing on a road under a
                bridge, or on it, does not block the other level.
        """
        rule = self.rule
        live = {(c.car, c.junction) for c in crossings}
        self.arrived = {k: t for k, t in self.arrived.items() if k in live}
        for c in crossings:
            self.arrived.setdefault((c.car, c.junction), time)
        order = sorted(crossings, key=lambda c: (c.ahead > 0, self.arrived[(c.car, c.junction)], c.ahead))
        granted: dict[int, list[Crossing]] = {}
        holds: dict[int, float] = {}
        boxes, ids = None, None
        if self.footprint is not None and standing_yaw is not None and standing_ids is not None and len(standing_xy):
            boxes = np.column_stack((standing_xy, standing_yaw))
            ids = np.asarray(standing_ids)
        for c in order:
            stop_at = c.ahead - rule.hold_back
            if c.car in self.held:  # told to stop: held while it can still stop short of the entry
                committed = c.ahead <= 0 or speed[c.car] ** 2 / (2 * rule.hold_brake) > c.ahead
            else:
                committed = c.ahead <= 0 or speed[c.car] ** 2 / (2 * rule.brake) > stop_at
            mates = granted.get(c.junction, [])
            blocked = any(
                _conflict(c, g, rule) and not (rule.pass_behind and _passes_behind(c, g, speed, rule)) for g in mates
            )
            sxy, sids, cboxes, cids = standing_xy, standing_ids, boxes, ids
            if height is not None and standing_ids is not None and len(standing_xy):
                level = np.abs(height[np.asarray(standing_ids)] - height[c.car]) < LEVEL_APART
                sxy, sids = standing_xy[level], np.asarray(standing_ids)[level]
                if boxes is not None:
                    cboxes, cids = boxes[level], ids[level]
            same = 0
            if rule.share_exit:  # the cars granted before it that leave by its exit take their room there first
                same = sum(1 for g in mates if _same_exit(g, c, rule.lateral))
            blocked = blocked or _exit_blocked(c, sxy, sids, rule, rule.exit_room * (1 + same))
            if not blocked and cboxes is not None and not committed:
                blocked = _obstructed(c, cboxes, cids, self.footprint, rule)
            if blocked and not committed:
                holds[c.car] = max(stop_at, 0.0)
            else:
                granted.setdefault(c.junction, []).append(c)
        self.held = frozenset(holds)
        return holds


def held_speeds(speeds: np.ndarray, s: np.ndarray, progress: int, hold: float, brake: float) -> np.ndarray:
    """A speed profile ``(M,)`` [m/s] that stops ``hold`` metres ahead of route point ``progress``: braking at
    ``brake`` [m/s^2] into that point, 0 beyond it."""
    gap = np.maximum(s[progress] + hold - s, 0.0)
    return np.minimum(speeds, np.sqrt(2.0 * brake * gap))
