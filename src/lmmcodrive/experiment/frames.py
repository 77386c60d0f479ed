"""Per-round frames of an episode, stored compactly (``frames.npz``) and turned back into ``WorldSnapshot``s.

Frame 0 is the scene at t = 0 after the first requests are released and before any assignment (the paper's
"initial BEV"); frame k is the scene after k MPC rounds.

Beside the scenes, the log keeps what the viewer (``lmmcodrive view``) shows of each round's planning, in the same
file: round k (planned from frame k - 1) has each car's planned positions (every ``PLAN_STRIDE``-th step of the
horizon, NaN for a parked car), each new route (from the round it is first driven, every ``ROUTE_STRIDE``-th
point), its group of graph evolution (-1: planned alone), whether the junction or
lane-change gate held it, whether it was backing off, its group's solve (outer iterations and status), and the
one-way couplings (follower, leader); frame k has
each car's knot (``sim.deadlock``, -1: none). The episode's collisions are stored as ``(time, a, b)`` rows.
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lmmcodrive.errors import ConfigError
from lmmcodrive.maps.network import RoadNetwork
from lmmcodrive.plan.problem import PlanningProblem, PlanResult
from lmmcodrive.sim.world import World
from lmmcodrive.snapshot import WorldSnapshot

_FIELDS = ("time", "x", "status", "target_xy", "destination_xy", "lanes")
PLAN_STRIDE = 2  # a planned position every this many steps of the horizon is kept for the viewer
ROUTE_STRIDE = 4  # a route point every this many (about a metre apart) is kept for the viewer


class FrameLog:
    """Collects snapshots of a world, one per call of ``add``; the frames numbered in ``distance_frames`` also
    keep the route distances from free vehicles to requests (in memory, for the prompts of the Fig. 4 pair);
    ``on_frame`` is told each frame as it is added."""

    def __init__(
        self, distance_frames: tuple[int, ...] = (), on_frame: Callable[[WorldSnapshot], None] | None = None
    ) -> None:
        self.frames: list[WorldSnapshot] = []
        self.distance_frames = distance_frames
        self.on_frame = on_frame  # told each frame as it is added (a streamed animation, ``report``)
        self.plan: list[np.ndarray] = []  # per round (N, P, 2) float32
        self.group: list[np.ndarray] = []  # per round (N,) int16
        self.flags: list[np.ndarray] = []  # per round (N,) uint8: 1 held by a gate, 2 backing off
        self.solve_iter: list[np.ndarray] = []  # per round (N,) int16: its group's outer iterations (-1: alone)
        self.solve_status: list[np.ndarray] = []  # per round (N,) int16 into status_names (-1: alone)
        self.status_names: list[str] = []
        self.follow: list[np.ndarray] = []  # per round (F, 2) vehicle ids (follower, leader)
        self.knot: list[np.ndarray] = []  # per frame (N,) int32
        self._collisions: list = []  # the world's collision log (its events list), read when saving
        self.routes: list[tuple[int, int, np.ndarray]] = []  # (round, vehicle, (M, 2) every ROUTE_STRIDE-th point)
        self._route_of: dict[int, object] = {}

    def add(self, world: World) -> None:
        """The scene now (a frame), and the knots in it."""
        self.frames.append(world.snapshot(with_distances=len(self.frames) in self.distance_frames))
        if self.on_frame is not None:
            self.on_frame(self.frames[-1])
        knot = np.full(len(world.x), -1, dtype=np.int32)
        for k in world.deadlocks.open:
            knot[list(k.members)] = k.id
        self.knot.append(knot)
        self._collisions = world.collisions.events

    def add_round(self, world: World, active: np.ndarray, problem: PlanningProblem, result: PlanResult) -> None:
        """This round's planning, before its plan is executed: ``active`` are the vehicles of ``problem``'s rows."""
        n = len(world.x)
        plan = np.full((n, len(range(0, result.X.shape[1], PLAN_STRIDE)), 2), np.nan, dtype=np.float32)
        plan[active] = result.X[:, ::PLAN_STRIDE, :2]  # a reversing car's flipped state has the same position
        group = np.full(n, -1, dtype=np.int16)
        for k, rows in enumerate(problem.groups):
            if len(rows) > 1:
                group[active[np.asarray(rows, dtype=int)]] = k
        flags = np.zeros(n, dtype=np.uint8)
        flags[[i for i in world.holds if 0 <= i < n]] |= 1
        flags[world.reversing] |= 2
        solve_iter = np.full(n, -1, dtype=np.int16)
        solve_status = np.full(n, -1, dtype=np.int16)
        for rows, iterations, status in result.info.get("solves", ()):
            if status not in self.status_names:
                self.status_names.append(status)
            solve_iter[active[rows]] = iterations
            solve_status[active[rows]] = self.status_names.index(status)
        self.plan.append(plan)
        self.group.append(group)
        self.flags.append(flags)
        self.solve_iter.append(solve_iter)
        self.solve_status.append(solve_status)
        self.follow.append(active[np.asarray(problem.follow, dtype=int).reshape(-1, 2)])
        for i, route in enumerate(world.routes):  # a route is kept once, from the round it is first driven
            if route is not None and self._route_of.get(i) is not route:
                self._route_of[i] = route
                self.routes.append((len(self.plan) - 1, i, np.asarray(route.xy[::ROUTE_STRIDE], dtype=np.float32)))

    def save(self, path: Path) -> None:
        """Write the frames as arrays; pending requests are padded to the most pending at any frame."""
        if not self.frames:
            return
        r = max(len(f.request_ids) for f in self.frames)
        pad = lambda a, fill, shape: np.concatenate([a, np.full((r - len(a), *shape), fill)])  # noqa: E731
        first = self.frames[0]
        np.savez_compressed(
            path,
            **{k: np.stack([np.asarray(getattr(f, k)) for f in self.frames]) for k in _FIELDS},
            vehicle_ids=first.vehicle_ids,
            request_ids=np.stack([pad(f.request_ids, -1, ()) for f in self.frames]),
            request_xy=np.stack([pad(f.request_xy, np.nan, (2,)) for f in self.frames]),
            request_wait=np.stack([pad(f.request_wait, np.nan, ()) for f in self.frames]),
            footprint=np.array([first.vehicle_length, first.vehicle_width, first.center_offset]),
            **self._rounds(),
        )

    def _rounds(self) -> dict[str, np.ndarray]:
        """The planning of each round and the knots of each frame, as arrays (K rounds, N vehicles; an episode
        that ended before its first round has K = 0)."""
        n = len(self.frames[0].vehicle_ids)
        stack = lambda parts, shape, dtype: np.stack(parts) if parts else np.zeros((0, *shape), dtype=dtype)  # noqa: E731
        return {
            "plan": stack(self.plan, (n, 1, 2), np.float32),
            "group": stack(self.group, (n,), np.int16),
            "flags": stack(self.flags, (n,), np.uint8),
            "follow": np.concatenate([np.zeros((0, 2), int), *self.follow]).astype(np.int32).reshape(-1, 2),
            "follow_count": np.array([len(f) for f in self.follow], dtype=np.int32),
            "knot": stack(self.knot, (n,), np.int32),
            "solve_iter": stack(self.solve_iter, (n,), np.int16),
            "solve_status": stack(self.solve_status, (n,), np.int16),
            "status_names": np.array(self.status_names, dtype=str),
            "collisions": np.array([tuple(e) for e in self._collisions], dtype=float).reshape(-1, 3),
            "route_start": np.array([[k, i, len(xy)] for k, i, xy in self.routes], dtype=np.int32).reshape(-1, 3),
            "route_xy": np.concatenate([np.zeros((0, 2), np.float32), *(xy for _, _, xy in self.routes)]),
        }


def load_frames(path: Path, network: RoadNetwork) -> list[WorldSnapshot]:
    """The snapshots saved by ``FrameLog.save``, on ``network``; ``ConfigError`` naming the file when it is
    damaged (truncated, or not such an archive)."""

    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        missing = [k for k in (*_FIELDS, "vehicle_ids", "request_ids", "footprint") if k not in data]
        if missing:
            raise ValueError(f"no {', '.join(missing)}")
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, AttributeError) as exc:
        raise ConfigError(f"{path}: damaged frames file, cannot be read ({exc})") from None
    length, width, offset = (float(v) for v in data["footprint"])
    frames = []
    for k in range(len(data["time"])):
        keep = data["request_ids"][k] >= 0
        frames.append(
            WorldSnapshot(
                network=network,
                time=float(data["time"][k]),
                vehicle_ids=data["vehicle_ids"],
                x=data["x"][k],
                status=data["status"][k],
                target_xy=data["target_xy"][k],
                destination_xy=data["destination_xy"][k],
                lanes=data["lanes"][k],
                request_ids=data["request_ids"][k][keep],
                request_xy=data["request_xy"][k][keep],
                request_wait=data["request_wait"][k][keep],
                vehicle_length=length,
                vehicle_width=width,
                center_offset=offset,
            )
        )
    return frames
