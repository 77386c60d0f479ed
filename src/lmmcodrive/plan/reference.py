"""Tracking references for the planners: speed profiles along routes and local reference windows.

Each vehicle follows a ``Route`` (1 m polyline). The planner's reference at a predicted state is the nearest point
of the route to it, as in DESIGN §10, but searched only in a window of the route around the vehicle's progress
(``back`` points behind, ``size`` points in all). A whole-route KD-tree would snap to another part of the same
route wherever it passes nearby, e.g. the opposite lane 3.5 m away after a loop around a block. Inside the window
the nearest point is the foot of the perpendicular on the polyline, so the along-track error is zero and the
position cost measures the lateral deviation only.

Shapes: ``N`` vehicles, window of ``W`` points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmmcodrive.config import VehicleConfig
from lmmcodrive.geometry import wrap_to_pi
from lmmcodrive.plan import kernels
from lmmcodrive.routing import DEFAULT_CORRIDOR, Route


def speed_profile(route: Route, v_max: float, a_lat: float, a_dec: float, v_end: float = 0.0) -> np.ndarray:
    """Target speed ``(M,)`` [m/s] along ``route``: at most ``v_max``, lateral acceleration at most ``a_lat``
    [m/s^2] in curves, braking at ``a_dec`` [m/s^2] into slower points and into ``v_end`` at the end."""
    kappa = np.abs(route.curvature)
    v = np.minimum(v_max, np.sqrt(a_lat / np.maximum(kappa, 1e-6)))
    v[-1] = min(v[-1], v_end)
    kernels.brake_back(v, np.diff(route.s), float(a_dec), 2.0)  # be able to brake to the next point's target
    return v


#: The least lateral room a road row leaves on either side of the reference [m], also where a lane is narrower than
#: the car (the rows must leave the reference itself feasible).
MIN_ROOM = 0.05


def lateral_room(corridor: np.ndarray, car_width: float) -> np.ndarray:
    """Room ``(..., 2)`` [m] of the rear axle to the right (negative) and left of each reference point, from the
    lane corridor ``(..., 2)`` (``Route.corridor``): the car's sides stay inside the lane(s)."""
    half = 0.5 * car_width
    return np.stack(
        (np.minimum(corridor[..., 0] + half, -MIN_ROOM), np.maximum(corridor[..., 1] - half, MIN_ROOM)), axis=-1
    )


@dataclass(frozen=True)
class RefWindow:
    """Reference windows of ``N`` vehicles: ``xy: (N, W, 2)`` [m], ``yaw: (N, W)`` [rad], ``v: (N, W)`` [m/s], and
    ``room: (N, W, 2)`` [m], the lateral room right (negative) and left of each point that the road rows keep (by
    default a 2 m car in a 3.5 m lane, ``routing.DEFAULT_CORRIDOR``), and ``steer: (N, T)`` [rad], the steering
    that follows the path's curvature at each step of the horizon (``steer_along``; empty: ``u_ref = 0``), and
    ``orient: (N,)``, +1 for a car whose footprint lies ahead of its state's rear axle along its heading, -1 for a
    car that reverses: the world hands the planner its state flipped (heading + pi, speed -v, so that the model
    drives it "forward" along a window that leads backwards) and the collision rows mirror its footprint; and
    ``knot: (N,)``, the back-off a car takes part in (-1: none): a reversing car and the cars of the knot it backs
    out of share an id, and only their pairs keep the reversing margin (``plan.admm``)."""

    xy: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    room: np.ndarray | None = None
    steer: np.ndarray | None = None
    orient: np.ndarray | None = None
    knot: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.room is None:
            default = lateral_room(np.asarray(DEFAULT_CORRIDOR), VehicleConfig().width)
            object.__setattr__(self, "room", np.broadcast_to(default, (*self.yaw.shape, 2)).copy())
        if self.steer is None:
            object.__setattr__(self, "steer", np.zeros((self.yaw.shape[0], 0)))
        if self.orient is None:
            object.__setattr__(self, "orient", np.ones(self.yaw.shape[0]))
        if self.knot is None:
            object.__setattr__(self, "knot", np.full(self.yaw.shape[0], -1, dtype=np.int64))

    def take(self, index: np.ndarray) -> RefWindow:
        """The windows of the vehicles at ``index`` (an int array)."""
        return RefWindow(
            self.xy[index],
            self.yaw[index],
            self.v[index],
            self.room[index],
            self.steer[index],
            self.orient[index],
            self.knot[index],
        )

    def steer_reference(self, horizon: int) -> np.ndarray:
        """The steering reference ``u_ref[0]`` per step ``(N, horizon)`` [rad] (zeros when none was set: DESIGN)."""
        if self.steer.shape[1] == 0:
            return np.zeros((self.yaw.shape[0], horizon))
        if self.steer.shape[1] != horizon:
            raise ValueError(f"steering reference has {self.steer.shape[1]} steps, the horizon {horizon}")
        return np.ascontiguousarray(self.steer, dtype=float)


def start_room(x: np.ndarray, xy: np.ndarray, yaw: np.ndarray, room: np.ndarray, curvature: float) -> None:
    """Widen the lateral room ``room: (N, W, 2)`` of windows ``xy: (N, W, 2)``, ``yaw: (N, W)`` in place where a
    car at ``x: (N, 4)`` stands beyond it or heads out of it: on that side the room becomes at least the car's
    lateral offset plus the excursion of turning back at ``curvature`` [1/m] (``psi^2 / 2 kappa`` for a heading
    error ``psi`` outwards), narrowing back to the lane's along that return arc.

    The road rows keep a car inside the room, and a car cannot move sideways: one that stands outside it with its
    heading pointing further out (a car routed again from where it stood, a new route's first point beside it)
    drives further out with any move forwards, so the plan that breaks the rows least was standing still, round
    after round (traced on Town10HD at 100 CAVs: the free heads of the longest knots stood 0.2-0.4 m outside their
    room, 0.2-0.3 rad off their path's heading; with the room widened each planned off at once). A car inside its
    room and parallel to its path is left as it is, so the room cannot creep outwards round by round; the caller
    widens only the rooms of standing cars with a free way ahead (``sim.problem._start_rooms``)."""
    n, w = yaw.shape
    if n == 0 or w == 0:
        return
    d = np.sum((xy - x[:, None, :2]) ** 2, axis=-1)
    k = np.argmin(d, axis=1)
    rows = np.arange(n)
    normal = np.column_stack((-np.sin(yaw[rows, k]), np.cos(yaw[rows, k])))
    e0 = np.sum((x[:, :2] - xy[rows, k]) * normal, axis=1)
    psi = wrap_to_pi(x[:, 2] - yaw[rows, k])
    side = np.where(np.abs(e0) > 1e-3, np.sign(e0), np.sign(psi))
    out = np.maximum(psi * side, 0.0)
    peak = np.abs(e0) + out**2 / (2.0 * curvature)  # how far out it gets before it heads back
    s = np.concatenate([np.zeros((n, 1)), np.cumsum(np.linalg.norm(np.diff(xy, axis=1), axis=-1), axis=1)], axis=1)
    past = np.maximum(s - s[rows, k][:, None] - (out / curvature)[:, None], 0.0)
    env = peak[:, None] - 0.5 * curvature * past**2
    left = side > 0
    room[left, :, 1] = np.maximum(room[left, :, 1], env[left])
    room[~left, :, 0] = np.minimum(room[~left, :, 0], -env[~left])


def window_arrays(
    route: Route, speeds: np.ndarray, progress: int, back: int, size: int, car_width: float = VehicleConfig().width
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points ``(size, 2)``, headings, target speeds ``(size,)`` and lateral room ``(size, 2)`` of a window of
    ``size`` route points starting ``back`` points behind index ``progress`` (``make_window``)."""
    out = np.empty((size, 2)), np.empty(size), np.empty(size), np.empty((size, 2))
    window_into(route, speeds, progress, back, car_width, *out)
    return out


def window_into(
    route: Route,
    speeds: np.ndarray,
    progress: int,
    back: int,
    car_width: float,
    xy: np.ndarray,
    yaw: np.ndarray,
    v: np.ndarray,
    room: np.ndarray,
) -> None:
    """``window_arrays`` into the given arrays (their length is the window's size), compiled
    (``kernels.windows.window_into``): the route's points clamped to its ends, target speed 0 beyond its end,
    ``lateral_room``."""
    kernels.window_into(
        route.xy,
        route.yaw,
        route.corridor,
        speeds,
        int(progress),
        int(back),
        0.5 * car_width,
        MIN_ROOM,
        xy,
        yaw,
        v,
        room,
    )


def make_window(
    route: Route, speeds: np.ndarray, progress: int, back: int, size: int, car_width: float = VehicleConfig().width
) -> RefWindow:
    """Window of ``size`` route points starting ``back`` points behind index ``progress`` (padded at the ends:
    beyond the route's end the last point repeats with target speed 0), with the room that ``route``'s corridor
    leaves a car ``car_width`` [m] wide. Returns a batch of one."""
    xy, yaw, v, room = window_arrays(route, speeds, progress, back, size, car_width)
    return RefWindow(xy[None], yaw[None], v[None], room[None])


def stack_windows(windows: list[RefWindow]) -> RefWindow:
    """Concatenate windows of equal size into one batch."""
    fields = ("xy", "yaw", "v", "room", "steer", "orient", "knot")
    return RefWindow(*(np.concatenate([getattr(w, f) for w in windows]) for f in fields))


def steer_along(
    route: Route,
    speeds: np.ndarray,
    progress: int,
    v0: float,
    horizon: int,
    dt: float,
    wheelbase: float,
    steer_max: float,
    accel_max: float,
) -> np.ndarray:
    """Steering ``(horizon,)`` [rad] that follows ``route``'s curvature where the car would be at each step,
    driving from route point ``progress`` at ``v0`` [m/s] towards the speed profile ``speeds`` (accelerating at
    ``accel_max`` at most): ``atan(wheelbase * kappa)``, within the steering bound. The planners' input cost is
    then ``r (u - u_ref)^2`` with this ``u_ref``, so steering that the path needs costs nothing."""
    out = np.empty(int(horizon))
    kernels.steer_into(
        np.ascontiguousarray(route.s, dtype=float),
        np.ascontiguousarray(speeds, dtype=float),
        np.ascontiguousarray(route.curvature, dtype=float),
        int(progress),
        float(v0),
        float(dt),
        float(wheelbase),
        float(steer_max),
        float(accel_max),
        out,
    )
    return out


def nearest_on_window(points: np.ndarray, ref: RefWindow) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Foot of the perpendicular from each point onto its vehicle's window polyline.

    Args:
        points: ``(..., N, P, 2)`` positions [m] (``...`` batches candidate trajectories).
        ref: windows of the ``N`` vehicles.

    Returns:
        ``foot: (..., N, P, 2)`` [m], ``yaw: (..., N, P)`` [rad] and ``v: (..., N, P)`` [m/s] of the reference there.
    """
    lead = points.shape[:-1]
    n = ref.xy.shape[0]
    owner = np.broadcast_to(np.arange(n)[:, None], (*lead[:-2], n, lead[-1])).reshape(-1)
    flat = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
    foot, yaw, v = kernels.nearest_on_polylines(flat, owner, ref.xy, ref.yaw, ref.v)
    foot, yaw, v = foot.reshape(*lead, 2), yaw.reshape(lead), v.reshape(lead)
    return foot, yaw, v


def room_at(foot: np.ndarray, ref: RefWindow) -> np.ndarray:
    """The window's lateral room ``(N, P, 2)`` [m] interpolated at feet ``foot: (N, P, 2)`` on the windows."""
    n, m = foot.shape[:2]
    owner = np.repeat(np.arange(n), m)
    _, _, right = kernels.nearest_on_polylines(foot.reshape(-1, 2), owner, ref.xy, ref.yaw, ref.room[..., 0])
    _, _, left = kernels.nearest_on_polylines(foot.reshape(-1, 2), owner, ref.xy, ref.yaw, ref.room[..., 1])
    return np.stack((right, left), axis=-1).reshape(n, m, 2)
