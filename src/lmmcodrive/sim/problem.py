"""The round's planning problem as a pure function of what the world shows the planner (DESIGN §6).

The world first makes the round's stateful decisions (the junction gate's order, the lane-change and yield holds,
which cars back off: ``World.plan_view``) and hands them over as a ``PlanView``; ``build_problem`` turns that view
into the MPC problem and changes nothing: each active car's state (a reversing car's flipped, heading + pi and speed
-v, so that the model drives it forwards along its back path while ``RefWindow.orient`` -1 keeps its footprint),
the warm-start inputs, and its reference window along its route, the target speeds brought down to stop where a
hold says, and the lane's room widened for a car that stands outside it (``plan.reference.start_room``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.geometry import arc_length
from lmmcodrive.plan.collision import EllipseModel, stand_off
from lmmcodrive.plan.problem import PlanningProblem
from lmmcodrive.plan.reference import RefWindow, start_room, steer_along, window_into
from lmmcodrive.routing import Route
from lmmcodrive.sim.backoff import Footprints, blocked_by
from lmmcodrive.sim.junctions import GateRule, held_speeds
from lmmcodrive.sim.records import flip_states

#: A car at most this fast [m/s] that stands outside its room, or heads out of it, gets room to drive back into it
#: (``plan.reference.start_room``), turning back at ``START_ROOM_TURN`` of its full-lock curvature. Only a standing
#: car: one that moves can steer back, and widening the room of moving cars let them drift into the next lane in
#: jams (Town10HD, 100 CAVs, DF and Hungarian episodes 1-2, 150 s: 19 collisions before; 57 widening every car's
#: room, turning back at half of full lock; 45 for cars up to 1 m/s; 32 up to 0.3 m/s at 0.8 of full lock).
START_ROOM_SPEED = 0.3
START_ROOM_TURN = 0.8
#: ... and only where the car's box, moved along its path for ``START_ROOM_FREE`` metres, meets no other car's box
#: grown by ``START_ROOM_MARGIN`` [m]: the traced heads had nothing on their path; a car boxed in by others, given
#: room, squeezed into them (the full 600-s scenario, Hungarian episode 1: 195 collisions against 24 before). With
#: ``planner.start_room_beside`` a car beside it (its box centre no more than half a car's length ahead of the
#: car's) does not count: two cars standing side by side closer than their lanes, each outside its room, each
#: stopped the other's room and stood for good (docs/architecture.md, "Dense fleets").
START_ROOM_FREE = 8.0
START_ROOM_MARGIN = 0.2


@dataclass(frozen=True)
class PlanView:
    """What the planning problem of one round is built from (arrays over the whole fleet, N vehicles).

    Attributes:
        index: the vehicles that plan this round ``(n,)``, in the problem's row order.
        x: states ``(N, 4)`` (rear axle x, y [m], yaw [rad], speed [m/s]) in the cars' own frame.
        U: the last plan's inputs shifted by the executed steps ``(N, T, 2)``, the warm start.
        routes: each vehicle's route (None: none).
        speeds: each route's target speed profile [m/s] (None: no route).
        progress: index of each vehicle's nearest route point ``(N,)``.
        reversing: the vehicles backing off ``(N,)``, planned in the flipped state.
        holds: vehicle -> metres along its route ahead at which it must stand this round.
        knot: each vehicle's knot id while one of its cars reverses, -1 otherwise ``(N,)`` (``plan.admm``); None
            while no car reverses.
        height: each vehicle's road height ``(N,)`` [m] (``World.heights``; None: all at one level).
    """

    index: np.ndarray
    x: np.ndarray
    U: np.ndarray
    routes: list[Route | None]
    speeds: list[np.ndarray | None]
    progress: np.ndarray
    reversing: np.ndarray
    holds: dict[int, float]
    knot: np.ndarray | None = None
    height: np.ndarray | None = None


def target_speeds(view: PlanView, i: int, rule: GateRule) -> np.ndarray:
    """Vehicle ``i``'s target speed profile, brought down to stand at its hold (if it has one)."""
    if i not in view.holds:
        return view.speeds[i]
    route = view.routes[i]
    # the planners follow a falling target speed about a second late: the profile stops that much earlier
    hold = max(view.holds[i] - abs(float(view.x[i, 3])) * rule.lag, 0.0)
    return held_speeds(view.speeds[i], route.s, int(view.progress[i]), hold, rule.brake)


def stop_line(route: Route, progress: int, back: int, hold: float, xy: np.ndarray, yaw: np.ndarray, v: np.ndarray):
    """End a held car's reference window at its hold point, ``hold`` metres ahead of route point ``progress``:
    the window's points beyond it repeat it, with target speed 0, as at a route's end."""
    end = int(np.searchsorted(route.s, route.s[progress] + hold, side="right")) - 1
    w = max(end - (progress - back), 0)
    if w + 1 < len(v):
        xy[w + 1 :] = xy[w]
        yaw[w + 1 :] = yaw[w]
        v[w:] = 0.0


def stop_pose(route: Route, progress: int, hold: float, gap: float) -> tuple[float, float, float]:
    """The pose ``(x, y, yaw)`` of a car standing ``gap`` metres beyond the hold point, ``hold`` metres ahead of
    route point ``progress`` (along the route, then straight on past its end)."""
    s = float(route.s[progress]) + hold + gap
    yaw = route.yaw  # unwrapped already (``Route``)
    if s <= route.length:
        return (
            float(np.interp(s, route.s, route.xy[:, 0])),
            float(np.interp(s, route.s, route.xy[:, 1])),
            float(np.interp(s, route.s, yaw)),
        )
    beyond, (x, y), h = s - route.length, route.xy[-1], float(yaw[-1])
    return float(x + beyond * np.cos(h)), float(y + beyond * np.sin(h)), h


def _start_rooms(
    view: PlanView, v: VehicleConfig, xy: np.ndarray, yaw: np.ndarray, room: np.ndarray, beside: bool = False
) -> None:
    """Widen ``room`` (rows of ``view.index``) in place for the standing cars outside their room whose way ahead
    is free (``plan.reference.start_room``, ``START_ROOM_SPEED``, ``START_ROOM_FREE``; with ``beside``, of the cars
    ahead of them: ``planner.start_room_beside``)."""
    index = view.index
    forward = np.flatnonzero(~view.reversing[index] & (np.abs(view.x[index, 3]) <= START_ROOM_SPEED))
    if not len(forward):
        return
    wide = room[forward]
    start_room(
        view.x[index[forward]], xy[forward], yaw[forward], wide, START_ROOM_TURN * np.tan(v.steer_max) / v.wheelbase
    )
    changed = np.flatnonzero(np.any(wide != room[forward], axis=(1, 2)))
    if not len(changed):
        return
    heading = view.x[:, 2]
    boxes = Footprints(
        view.x[:, :2] + v.center_offset * np.column_stack((np.cos(heading), np.sin(heading))),
        heading,
        v.length,
        v.width,
    )
    for k in changed:
        row = forward[k]
        i = int(index[row])
        near = int(np.argmin(np.sum((xy[row] - view.x[i, :2]) ** 2, axis=1)))
        s = arc_length(xy[row, near:])
        ahead = slice(near + 1, near + int(np.searchsorted(s, START_ROOM_FREE, side="right")))
        hit = blocked_by(i, xy[row, ahead], yaw[row, ahead], boxes, v.center_offset, START_ROOM_MARGIN)
        if beside and hit.any():  # a car beside it (its box centre not ahead of the car's front half) does not count
            c, h = boxes.centres[i], boxes.yaw[i]
            along = (boxes.centres[:, 0] - c[0]) * np.cos(h) + (boxes.centres[:, 1] - c[1]) * np.sin(h)
            hit &= along > 0.5 * v.length
        if not hit.any():
            room[row] = wide[k]


def build_problem(view: PlanView, p: PlannerConfig, v: VehicleConfig, rule: GateRule) -> PlanningProblem:
    """The MPC problem of ``view.index`` (see the module docstring)."""
    index = view.index
    gap = stand_off(EllipseModel(eps=p.collision_margin))
    stops = []
    n, size = len(index), p.window_size
    xy, yaw, speed, room = np.empty((n, size, 2)), np.empty((n, size)), np.empty((n, size)), np.empty((n, size, 2))
    steer = np.empty((n, p.horizon if p.steer_reference else 0))
    for row, i in enumerate(index):
        progress = int(view.progress[i])
        speeds = target_speeds(view, int(i), rule)
        window_into(view.routes[i], speeds, progress, p.window_back, v.width, xy[row], yaw[row], speed[row], room[row])
        if int(i) in view.holds:
            hold = view.holds[int(i)]
            stop_line(view.routes[i], progress, p.window_back, hold, xy[row], yaw[row], speed[row])
            stops.append((row, *stop_pose(view.routes[i], progress, hold, gap)))
        if p.steer_reference:
            steer[row] = steer_along(
                view.routes[i],
                speeds,
                progress,
                abs(float(view.x[i, 3])),  # a reversing car's speed in its flipped state
                p.horizon,
                v.dt,
                v.wheelbase,
                v.steer_max,
                v.accel_max,
            )
    _start_rooms(view, v, xy, yaw, room, p.start_room_beside)
    orient = np.where(view.reversing[index], -1.0, 1.0)
    ref = RefWindow(xy, yaw, speed, room, steer, orient)
    if view.knot is not None:
        ref = dataclasses.replace(ref, knot=view.knot[index])
    x = view.x[index]  # a copy
    x = np.where(view.reversing[index, None], flip_states(x), x) if view.reversing.any() else x
    height = view.height[index] if view.height is not None else None
    stops = np.array(stops, dtype=float).reshape(-1, 4)
    return PlanningProblem(x, view.U[index].copy(), ref, stops=stops, height=height)
