"""The AMoD world: fleet state as arrays, tasks, pick-ups and drop-offs, collision accounting, odometers.

The world does not decide anything. Each MPC round the episode loop (``experiment.episode``) asks it for a
``DispatchSnapshot`` when a scheduling period starts, applies the returned assignment, asks it for a
``PlanningProblem``, lets a planner solve it, and hands the plan back to ``execute``, which advances the world
T_e steps of dt along the planned (exact, input-bounded) trajectories and records what happened at every step.

Vehicle states: FREE (cruising on a random route, or parked at the kerb), ASSIGNED (driving to a pick-up), OCCUPIED
(driving to a drop-off). A pick-up or drop-off happens at the first step within ``pickup_radius`` of the point; the
new route starts at the next round. A slow vehicle off its path gets a connector from its pose into its route
(``sim.recovery``), or, if none reaches and it stands well off (``routing.rejoin_distance``), a new route. Vehicles
never stop being obstacles: collisions are oriented-box overlaps of every pair at every step, whatever their state;
they are counted, not prevented.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from lmmcodrive.config import WorldConfig
from lmmcodrive.errors import RouteError
from lmmcodrive.geometry import boxes_overlap
from lmmcodrive.maps.network import LEVEL_APART, LanePoint, RoadNetwork
from lmmcodrive.pathfit import drivable_route
from lmmcodrive.plan import kernels
from lmmcodrive.plan.problem import PlanningProblem, PlanResult, shift_inputs
from lmmcodrive.plan.reference import speed_profile
from lmmcodrive.routing import Route, Router
from lmmcodrive.sim.backoff import BackoffManoeuvres, BackoffRule, Manoeuvre
from lmmcodrive.sim.deadlock import DeadlockTracker
from lmmcodrive.sim.demand import Request
from lmmcodrive.sim.junctions import GateRule, JunctionGate, next_crossing
from lmmcodrive.sim.lanechange import ChangeRule, next_change, transitions
from lmmcodrive.sim.lanechange import decide as lane_change_holds
from lmmcodrive.sim.problem import PlanView, build_problem
from lmmcodrive.sim.records import Collision, CollisionLog, RequestRecord, Status, flip_states
from lmmcodrive.sim.recovery import off_route
from lmmcodrive.sim.spawn import min_spawn_separation, spawn_points
from lmmcodrive.snapshot import DispatchSnapshot, GroupingSnapshot, WorldSnapshot

_REJOIN_ROUNDS = 10  # a vehicle is routed again from where it stands at most once in this many MPC rounds
log = logging.getLogger(__name__)

_ROUTE_TRIES = 3  # a request to which this many cars in turn could not be routed is given up

# Plain ints for the per-step loops (an IntEnum member lookup costs a metaclass __getattr__ each time).
_FREE, _ASSIGNED, _OCCUPIED = int(Status.FREE), int(Status.ASSIGNED), int(Status.OCCUPIED)


class World(BackoffManoeuvres):
    """The fleet and its requests over one episode.

    Args:
        network, router: the road network and its router.
        config: the sections of the experiment config it reads (``WorldConfig.of(config)``).
        requests: the episode's requests (``sim.demand.generate_requests``).
        rng: randomness for spawn positions and cruise destinations.
        cruise_points: destinations for cruising free vehicles (the request points).
    """

    def __init__(
        self,
        network: RoadNetwork,
        router: Router,
        config: WorldConfig,
        requests: list[Request],
        rng: np.random.Generator,
        cruise_points: list[LanePoint],
    ) -> None:
        self.network, self.router, self.config, self.rng = network, router, config, rng
        self.cruise_points = cruise_points
        self.requests = sorted(requests, key=lambda r: (r.time, r.id))
        self.records = {
            r.id: RequestRecord(r.id, r.time, r.origin.x, r.origin.y, r.destination.x, r.destination.y, r.trip_distance)
            for r in self.requests
        }
        self._by_id = {r.id: r for r in self.requests}
        self._unreleased = list(self.requests)
        self.pending: list[int] = []
        self.time = 0.0
        n = config.fleet.vehicles
        spawn = spawn_points(network, rng, n, config.fleet.spawn_separation, min_spawn_separation(config.vehicle),
                             router.routable_intervals(arrive=False))  # fmt: skip
        self.x = np.array([[p.x, p.y, p.yaw, 0.0] for p in spawn])
        self.status = np.full(n, Status.FREE, dtype=int)
        self.task = np.full(n, -1)
        self.parked = np.zeros(n, dtype=bool)
        self.routes: list[Route | None] = [None] * n
        self.speeds: list[np.ndarray | None] = [None] * n
        self.progress = np.zeros(n, dtype=int)
        self.U = np.zeros((n, config.planner.horizon, 2))
        self.odometer = np.zeros(n)
        self.empty_odometer = np.zeros(n)
        self.collisions = CollisionLog()
        self._pairs = np.triu_indices(n, k=1)
        self._overlap = np.zeros(len(self._pairs[0]), dtype=bool)
        self._lanes_at = (np.full((n, 3), np.nan), np.zeros((n, 3), dtype=int))  # the poses and lanes last seen
        self._heights_at = (np.full((n, 3), np.nan), np.zeros(n))  # the poses and road heights last seen
        self._window_start = np.zeros(n, dtype=int)
        self._replan: set[int] = set()  # vehicles whose task changed this round; new route next round
        self.rejoins = 0  # connectors or new routes for vehicles that stood off their path (sim.recovery)
        self.deadlocks = DeadlockTracker()
        footprint = (config.vehicle.length, config.vehicle.width)
        fleet = config.fleet
        rule = GateRule(pass_behind=fleet.junction_pass, close=fleet.junction_close)
        self.gate = JunctionGate(rule=rule, footprint=footprint) if fleet.junction_gate else None
        self.junction_of: list[np.ndarray | None] = [None] * n
        self.change_rule = ChangeRule(give_up=fleet.lane_change_give_up) if fleet.lane_change_gate else None
        self._change_waits: dict[int, tuple[tuple[int, int], float]] = {}  # car -> (its route and change, held since)
        self.changes_given_up = 0  # cars routed again after waiting too long for a lane change (_give_up_changes)
        self.changes_of: list[list[tuple[int, int]]] = [[] for _ in range(n)]  # lane-change runs per route
        self.holds: dict[int, float] = {}  # this round: vehicle -> metres ahead at which it holds (sim.junctions)
        self._last_rejoin = np.full(n, -np.inf)
        self._queued: tuple = (None, np.zeros(0, dtype=int), np.zeros(0, dtype=int))  # (time, cars, their segments)
        self.backoff = BackoffRule() if config.fleet.backoff else None
        self.manoeuvres: dict[int, Manoeuvre] = {}  # car -> its back-off (sim.backoff)
        self.reversing = np.zeros(n, dtype=bool)  # planned in the flipped state (RefWindow.orient = -1)
        self.backoffs = 0  # back-offs started
        self.unroutable = 0  # routes asked for that the router could not find (the run goes on: see _route_or_none)
        self.unreachable: list[int] = []  # requests given up: no car could be routed to them, or them to their goal
        self._route_failures: dict[int, int] = {}  # request -> failed tries to route a car to it
        for i in range(n):
            self._become_free(i)

    # -- routes ---------------------------------------------------------------------------------------------

    def _lane_point(self, i: int) -> LanePoint:
        return self.router.project(self.x[i, :2], yaw=float(self.x[i, 2]))

    def _set_route(self, i: int, goal: LanePoint, v_max: float, avoid: dict | None = None) -> float:
        """Route vehicle ``i`` from where it is to ``goal`` (round the queues of other cars,
        ``routing.congestion_cost``, and with ``avoid``'s metres added to entering its segments or taking its
        edges ``(u, v)``, ``Router.route``); returns the route length [m]."""
        cost = self._congestion(i)
        if avoid:
            cost = dict(cost or {})
            for seg, metres in avoid.items():
                cost[seg] = cost.get(seg, 0.0) + metres
        route = self.router.route(self._lane_point(i), goal, cost)
        route = drivable_route(route, self.config.routing, self.config.vehicle)
        p = self.config.planner
        self._assign_route(i, route, speed_profile(route, v_max, p.a_lat, p.a_dec))
        return route.length

    def _congestion(self, i: int) -> dict[int, float] | None:
        """What entering each lane segment costs car ``i``'s route search on top of its length [m]:
        ``routing.congestion_cost`` for each other car queued on it (slower than ``routing.congestion_speed``).
        The cars' segments are found once a round."""
        cost = self.config.routing.congestion_cost
        if cost <= 0:
            return None
        if self._queued[0] != self.time:
            slow = np.flatnonzero(np.abs(self.x[:, 3]) < self.config.routing.congestion_speed)
            self._queued = (self.time, slow, self.router.project_segments(self.x[slow, :2], self.x[slow, 2]))
        _, slow, segments = self._queued
        out: dict[int, float] = {}
        for car, seg in zip(slow.tolist(), segments.tolist(), strict=True):
            if car != i:
                out[seg] = out.get(seg, 0.0) + cost
        return out

    def _route_or_none(self, i: int, goal: LanePoint, v_max: float) -> float | None:
        """``_set_route``, or None (counted in ``unroutable``) where the router finds no route: one unroutable
        trip never stops a run."""
        try:
            return self._set_route(i, goal, v_max)
        except RouteError as exc:
            self.unroutable += 1
            log.info("t = %.1f s, vehicle %d: %s", self.time, i, exc)
            return None

    def _route_ahead(self, i: int, v_max: float) -> None:
        """A route along the car's own lane (to its end, or into the lane that follows), which always exists: for
        a car whose own goal cannot be routed. It parks if even that fails."""
        here = self._lane_point(i)
        seg = self.network.segments[here.segment]
        nexts = [v for v in self.router.graph.successors(here.segment)
                 if self.router.graph[here.segment][v]["kind"] == "follow"]  # fmt: skip
        if seg.length - here.s > 10.0 or not nexts:
            goal = seg.point_at(max(here.s, seg.length - 2.0))
        else:
            nxt = self.network.segments[nexts[0]]
            goal = nxt.point_at(min(20.0, 0.5 * nxt.length))
        if self._route_or_none(i, goal, v_max) is None:
            self._park(i)

    def _assign_route(self, i: int, route: Route, speeds: np.ndarray) -> None:
        if self.reversing[i]:  # a new task while it backs off: the route it takes once it has (sim.backoff)
            m = self.manoeuvres[i]
            m.route, m.speeds, m.progress = route, speeds, 0
            return
        self.routes[i], self.speeds[i] = route, speeds
        self.junction_of[i] = self.router.junction_ids(route.xy) if self.gate is not None else None
        self.changes_of[i] = transitions(route.corridor, self.change_rule.wide) if self.change_rule else []
        self.progress[i] = 0

    def _become_free(self, i: int) -> None:
        self.status[i], self.task[i] = Status.FREE, -1
        if self.config.fleet.idle_policy == "park":
            self._park(i)
            return
        here = self._lane_point(i)
        far = [p for p in self.cruise_points if math.hypot(p.x - here.x, p.y - here.y) > 50.0]
        goal = far[int(self.rng.integers(len(far)))] if far else self.cruise_points[0]
        if self._route_or_none(i, goal, self.config.planner.v_cruise) is None:
            self._route_ahead(i, self.config.planner.v_cruise)

    def _park(self, i: int) -> None:
        """Move vehicle ``i`` off its lane to the kerb and stop it (the manoeuvre itself is not simulated)."""
        p = self._lane_point(i)
        seg = self.network.segments[p.segment]
        half = 0.5 * float(np.interp(p.s, seg.s, seg.width))
        offset = half + 0.5 * self.config.vehicle.width + 0.2
        self.x[i] = [p.x + offset * math.sin(p.yaw), p.y - offset * math.cos(p.yaw), p.yaw, 0.0]
        self.parked[i] = True
        self.routes[i] = self.speeds[i] = self.junction_of[i] = None
        self.changes_of[i] = []
        self.U[i] = 0.0

    def _unpark(self, i: int) -> None:
        p = self.router.project(self.x[i, :2], yaw=float(self.x[i, 2]))
        self.x[i] = [p.x, p.y, p.yaw, 0.0]
        self.parked[i] = False

    # -- scheduling -----------------------------------------------------------------------------------------

    def release_requests(self) -> None:
        """Make requests whose time has come pending."""
        while self._unreleased and self._unreleased[0].time <= self.time + 1e-9:
            self.pending.append(self._unreleased.pop(0).id)

    def dispatch_snapshot(self) -> DispatchSnapshot:
        """Free vehicles, pending requests (oldest first) and route distances between them."""
        free = np.flatnonzero(self.status == Status.FREE)
        reqs = [self._by_id[r] for r in self.pending]
        origins = [r.origin for r in reqs]
        if len(free) and reqs:
            dist = np.stack([self.router.distances_from(self._lane_point(int(i)), origins) for i in free])
        else:
            dist = np.zeros((len(free), len(reqs)))
        return DispatchSnapshot(
            time=self.time,
            vehicle_ids=free,
            vehicle_xy=self.x[free, :2].copy(),
            request_ids=np.array([r.id for r in reqs], dtype=int),
            request_times=np.array([r.time for r in reqs]),
            request_xy=np.array([[r.origin.x, r.origin.y] for r in reqs]).reshape(-1, 2),
            distance=dist,
            scene=lambda: self.snapshot(free_distance=dist),
        )

    def apply_assignment(self, assignment: dict[int, int]) -> None:
        """Send vehicle ``v`` to pick up request ``r`` for each ``r: v`` (already validated)."""
        for r, v in assignment.items():
            was_parked = bool(self.parked[v])
            if was_parked:
                self._unpark(v)
            self.status[v], self.task[v] = Status.ASSIGNED, r
            distance = self._route_or_none(v, self._by_id[r].origin, self.config.planner.v_ref)
            if distance is None:  # no route to the pick-up: the car stays free, the request waits for another
                self.status[v], self.task[v] = Status.FREE, -1
                if was_parked:
                    self._park(v)
                self._route_failures[r] = self._route_failures.get(r, 0) + 1
                if self._route_failures[r] >= _ROUTE_TRIES:
                    self.pending.remove(r)
                    self.unreachable.append(r)
                    log.warning("t = %.1f s: request %d given up: no car could be routed to it", self.time, r)
                continue
            self.pending.remove(r)
            rec = self.records[r]
            rec.vehicle, rec.assign_time = v, self.time
            rec.pickup_distance = distance

    def snapshot(
        self,
        with_distances: bool = False,
        planned_xy: np.ndarray | None = None,
        free_distance: np.ndarray | None = None,
    ) -> WorldSnapshot:
        """The scene now, for rendering and text; ``with_distances`` adds free-vehicle-to-request distances
        (``free_distance``: those of a ``dispatch_snapshot`` of this instant, not computed again)."""
        n = len(self.x)
        target = np.full((n, 2), np.nan)
        dest = np.full((n, 2), np.nan)
        for i, task, status in zip(range(n), self.task.tolist(), self.status.tolist(), strict=True):
            if task >= 0:
                req = self._by_id[task]
                if status == _ASSIGNED:
                    target[i] = req.origin.x, req.origin.y
                else:
                    dest[i] = req.destination.x, req.destination.y
        lanes = self._lanes()
        reqs = [self._by_id[r] for r in self.pending]
        dist = free_distance
        if dist is None and with_distances:
            dist = self.dispatch_snapshot().distance
        v = self.config.vehicle
        return WorldSnapshot(
            network=self.network,
            time=self.time,
            vehicle_ids=np.arange(n),
            x=self.x.copy(),
            status=self.status.copy(),
            target_xy=target,
            destination_xy=dest,
            lanes=lanes.reshape(n, 3),
            request_ids=np.array([r.id for r in reqs], dtype=int),
            request_xy=np.array([[r.origin.x, r.origin.y] for r in reqs]).reshape(-1, 2),
            request_wait=np.array([self.time - r.time for r in reqs]),
            planned_xy=planned_xy,
            free_distance=dist,
            vehicle_length=v.length,
            vehicle_width=v.width,
            center_offset=v.center_offset,
        )

    def _lanes(self) -> np.ndarray:
        """The lane ``(N, 3)`` each car is on (``Router.project_segments``: one tree query for the cars that moved
        since the last snapshot; a car that stands, parked or waiting, keeps its lane)."""
        seen, lanes = self._lanes_at
        moved = np.flatnonzero(~np.all(self.x[:, :3] == seen, axis=1))
        if len(moved):
            on = self.router.project_segments(self.x[moved, :2], self.x[moved, 2])
            lanes[moved] = [tuple(self.network.segments[k].lane_id) for k in on]
            seen[moved] = self.x[moved, :3]
        return lanes.copy()

    def heights(self) -> np.ndarray:
        """The height ``(N,)`` [m] of each car's road where it is: of the nearest point of the lane it is on
        (``Router.project_segments``, by position and heading, for the cars that moved since last asked), so that
        a car on a bridge and one on the road under it are told apart (``plan.problem.same_level``); zeros on a
        map whose lanes lie at one level (``RoadNetwork.levelled``)."""
        seen, height = self._heights_at
        if not self.network.levelled:
            return height.copy()
        moved = np.flatnonzero(~np.all(self.x[:, :3] == seen, axis=1))
        if len(moved):
            on = self.router.project_segments(self.x[moved, :2], self.x[moved, 2])
            for i, k in zip(moved.tolist(), on, strict=True):
                seg = self.network.segments[int(k)]
                if seg.z is not None:
                    height[i] = seg.z[int(np.argmin(np.sum((seg.xy - self.x[i, :2]) ** 2, axis=1)))]
            seen[moved] = self.x[moved, :3]
        return height.copy()

    def _levels(self) -> np.ndarray | None:
        """``heights`` on a map whose lanes lie at several levels, else None (one level: nothing to tell apart)."""
        return self.heights() if self.network.levelled else None

    # -- planning and execution -----------------------------------------------------------------------------

    @property
    def active(self) -> np.ndarray:
        """Indices of the vehicles that plan this round (all but the parked)."""
        return np.flatnonzero(~self.parked)

    def _gate_junctions(self, index: np.ndarray) -> None:
        """This round's holds of the vehicles at ``index``: before a junction (``sim.junctions``) and before a
        lane change (``sim.lanechange``), the nearer where both hold a car."""
        self.holds = {}
        if self.change_rule is not None:
            self._gate_lane_changes(index)
        if self.gate is None:
            return
        rule = self.gate.rule
        crossings = []
        for i in index:
            if int(i) in self.manoeuvres:  # backing off or yielding (sim.backoff): neither granted nor held
                continue
            route = self.routes[i]
            look = rule.approach + self.x[i, 3] ** 2 / (2 * rule.brake)
            c = next_crossing(
                int(i), route.xy, route.s, self.junction_of[i], int(self.progress[i]), look, rule.exit_look
            )
            if c is not None:
                crossings.append(c)
        standing = np.flatnonzero(np.abs(self.x[:, 3]) < rule.stand)
        centres = self.footprint_centres()[standing]
        height = self._levels()
        held = self.gate.decide(self.time, crossings, self.x[:, 3], centres, standing, self.x[standing, 2], height)
        for i, hold in held.items():
            self.holds[i] = min(hold, self.holds.get(i, np.inf))

    def _gate_lane_changes(self, index: np.ndarray) -> None:
        """The lane-change holds (``sim.lanechange``) of the vehicles at ``index``."""
        rule = self.change_rule
        changes = []
        for i in index:
            if int(i) in self.manoeuvres or not self.changes_of[i]:
                continue
            c = next_change(int(i), self.routes[i], self.changes_of[i], int(self.progress[i]), self.x[i, 3], rule)
            if c is not None:
                changes.append(c)
        held = {}
        if changes:
            paths = lambda j, reach: self.path_ahead(j, reach, 1.0)[0] if self.routes[j] is not None else []  # noqa: E731
            held = lane_change_holds(changes, self.x[:, :2], self.x[:, 2], self.x[:, 3], paths, rule)
            self.holds.update(held)
        self._give_up_changes(changes, held)

    def _give_up_changes(self, changes, held) -> None:
        """A car held before the same lane change for ``ChangeRule.give_up`` seconds and standing is routed again
        from where it is to the same goal, with that change (the lane graph's change edge, else entering its
        target lane) costing ``give_up_cost`` more: a way that needs no change there wins if it is not much
        longer. Traced on Town10HD at 100 CAVs (DF episode 1, 100 s): before a T-junction, cars in one lane
        waited 12-32 s for gaps in the other, whose queue crawled behind cars stopping at their kerb points, and
        stood in their own lane's way meanwhile."""
        rule = self.change_rule
        if rule.give_up <= 0:
            return
        waits: dict[int, tuple[tuple[int, int], float]] = {}
        for c in changes:
            i = c.car
            if i not in held:
                continue
            key = (id(self.routes[i]), c.start)
            was = self._change_waits.get(i)
            since = was[1] if was is not None and was[0] == key else self.time
            if self.time - since < rule.give_up - 1e-9 or abs(self.x[i, 3]) >= 0.5:
                waits[i] = (key, since)
                continue
            route = self.routes[i]
            ends = np.array([route.xy[c.start], c.arrive])
            source, target = self.router.project_segments(ends, np.array([route.yaw[c.start], c.target_yaw[-1]]))
            edge = (int(source), int(target))
            avoid = {edge if self.router.graph.has_edge(*edge) else int(target): rule.give_up_cost}
            v_max = self.config.planner.v_cruise if self.status[i] == Status.FREE else self.config.planner.v_ref
            try:
                self._set_route(i, route.goal, v_max, avoid)
            except RouteError:
                waits[i] = (key, self.time)  # no way at all from here: wait on, and look again after give_up
                continue
            self.changes_given_up += 1
        self._change_waits = waits

    def grouping_snapshot(self) -> GroupingSnapshot:
        """What a grouping sees: the active vehicles (rows in the order of ``active``, as in ``planning_problem``)
        and the whole scene on demand."""
        idx = self.active
        horizon = self.config.planner.horizon * self.config.vehicle.dt
        scene = lambda: self.snapshot(planned_xy=self.paths_ahead(horizon))  # noqa: E731
        return GroupingSnapshot(self.time, idx.copy(), self.x[idx].copy(), scene)

    def paths_ahead(self, seconds: float, points: int = 16, minimum: float = 5.0) -> np.ndarray:
        """``(N, points, 2)``: each vehicle's route ahead over ``seconds`` at its current speed (at least
        ``minimum`` metres); a parked vehicle's is its position."""
        out = np.repeat(self.x[:, None, :2], points, axis=1)
        for i, route in enumerate(self.routes):
            if route is None or self.parked[i]:
                continue
            s0 = float(route.s[min(int(self.progress[i]), len(route.s) - 1)])
            s = np.linspace(s0, min(s0 + max(self.x[i, 3] * seconds, minimum), route.length), points)
            out[i] = np.column_stack((np.interp(s, route.s, route.xy[:, 0]), np.interp(s, route.s, route.xy[:, 1])))
        return out

    def plan_view(self) -> PlanView:
        """This round's view for its planning problem (``sim.problem``), after the round's stateful decisions: the
        junction gate's and the lane changes' holds, and the holds of the cars in a back-off's way."""
        idx = self.active
        self._gate_junctions(idx)
        self._hold_yielding()
        knot = None
        if self.reversing.any():
            knot = np.full(len(self.x), -1, dtype=np.int64)  # a reversing car and the cars of its knot (plan.admm)
            for i, m in self.manoeuvres.items():
                if m.reversing:
                    knot[[i, *m.conflicts]] = m.knot
        height = self._levels()
        return PlanView(
            idx, self.x, self.U, self.routes, self.speeds, self.progress, self.reversing, self.holds, knot, height
        )

    def planning_problem(self) -> PlanningProblem:
        """The MPC problem of the active vehicles (rows in the order of ``active``): ``build_problem`` of this
        round's ``plan_view``."""
        view = self.plan_view()
        self._window_start[view.index] = self.progress[view.index] - self.config.planner.window_back
        rule = self.gate.rule if self.gate is not None else GateRule()
        return build_problem(view, self.config.planner, self.config.vehicle, rule)

    def execute(self, plan: PlanResult) -> None:
        """Advance T_e steps along ``plan`` (rows: ``active`` vehicles), recording events and collisions."""
        idx = self.active
        dt, steps = self.config.vehicle.dt, self.config.planner.execute
        changed: set[int] = set()
        watch, targets = self._event_targets()
        X = plan.X
        if self.reversing.any():  # back to the cars' own frame
            X = np.where(self.reversing[idx, None, None], flip_states(X), X)
        states = np.repeat(self.x[None], steps + 1, axis=0)  # (steps + 1, N, 4): now, then each step
        states[1:, idx] = np.swapaxes(X[:, 1 : steps + 1], 0, 1)
        moved = np.linalg.norm(np.diff(states[..., :2], axis=0), axis=-1)  # (steps, N)
        times = [self.time + k * dt for k in range(1, steps + 1)]
        radius = self.config.schedule.pickup_radius
        # candidates of every step at once; the exact test is the scalar one in _events
        near = np.hypot(states[1:, watch, 0] - targets[:, 0], states[1:, watch, 1] - targets[:, 1]) <= radius + 1e-6
        empty = self.status != _OCCUPIED
        for k in range(1, steps + 1):
            self.odometer += moved[k - 1]
            self.empty_odometer += np.where(empty, moved[k - 1], 0.0)
            if near[k - 1].any():
                events = self._events(times[k - 1], states[k], watch[near[k - 1]], targets[near[k - 1]])
                if events:
                    changed |= events
                    empty = self.status != _OCCUPIED
        self.x = states[steps].copy()
        self._check_collisions(times, states[1:])
        self.U[idx] = shift_inputs(plan.U, steps)
        self.time = round(self.time + steps * dt, 9)
        self._update_progress(idx)
        height = self._levels()
        self.deadlocks.update(self.time, self.footprint_centres(), np.abs(self.x[:, 3]), self.route_left(), height)
        for i in sorted(changed):
            self._on_event(i)
        if self.backoff is not None:
            self._resolve_knots()

    def _event_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """The vehicles that can reach a point this round and those points ``(M, 2)``: the pick-up of an assigned
        vehicle, the drop-off of an occupied one, the route's end of a cruising one. They stay fixed within a
        round: a vehicle whose task changes waits in ``_replan`` for its new route until the next round."""
        watch = [
            int(i)
            for i in np.flatnonzero(((self.status != _FREE) | ~self.parked) & ~self.reversing)
            if int(i) not in self._replan
        ]
        targets = np.empty((len(watch), 2))
        for row, i in enumerate(watch):
            if self.status[i] == _ASSIGNED:
                point = self._by_id[int(self.task[i])].origin
                targets[row] = point.x, point.y
            elif self.status[i] == _OCCUPIED:
                point = self._by_id[int(self.task[i])].destination
                targets[row] = point.x, point.y
            else:
                targets[row] = self.routes[i].xy[-1]
        return np.asarray(watch, dtype=int), targets

    def _events(self, t: float, x: np.ndarray, watch: np.ndarray, targets: np.ndarray) -> set[int]:
        """Pick-ups and drop-offs at time ``t`` with the fleet at ``x: (N, 4)``: a vehicle of ``watch`` within
        ``pickup_radius`` of its target ``targets: (M, 2)``."""
        radius = self.config.schedule.pickup_radius
        changed: set[int] = set()
        for row in range(len(watch)):
            i = int(watch[row])
            if i in self._replan:
                continue
            if math.hypot(x[i, 0] - targets[row, 0], x[i, 1] - targets[row, 1]) > radius:
                continue
            rec = self.records.get(int(self.task[i]))
            if self.status[i] == _ASSIGNED:
                rec.pickup_time = t
                self.status[i] = _OCCUPIED
            elif self.status[i] == _OCCUPIED:
                rec.dropoff_time = t
                self.status[i] = _FREE
            self._replan.add(i)
            changed.add(i)
        return changed

    def _on_event(self, i: int) -> None:
        """Replan the route of a vehicle whose task changed during the last round."""
        self._replan.discard(i)
        if self.status[i] == Status.OCCUPIED:
            r = int(self.task[i])
            if self._route_or_none(i, self._by_id[r].destination, self.config.planner.v_ref) is None:
                self.unreachable.append(r)  # its destination cannot be routed to: given up, the car takes another
                log.warning("t = %.1f s: request %d given up: its destination cannot be routed to", self.time, r)
                self._become_free(i)
        else:
            self._become_free(i)

    def _update_progress(self, idx: np.ndarray) -> None:
        """Advance each vehicle's route index to the route point nearest to it within its window."""
        size = self.config.planner.window_size
        for i in idx:
            route = self.routes[i]
            lo = max(0, int(self._window_start[i]))
            hi = min(len(route.xy), lo + size)
            k, d = kernels.nearest_vertex(route.xy, lo, hi, self.x[i, 0], self.x[i, 1])
            self.progress[i] = k
            self._rejoin_if_off_route(int(i), math.sqrt(d))

    def _rejoin_if_off_route(self, i: int, off: float) -> None:
        """A slow car off its path gets a connector from its pose into its route (``sim.recovery``); one that
        no connector reaches and stands farther than ``routing.rejoin_distance`` off is routed again."""
        rc = self.config.routing
        period = _REJOIN_ROUNDS * self.config.planner.execute * self.config.vehicle.dt
        if self.x[i, 3] >= 1.0 or i in self._replan or self.parked[i] or i in self.manoeuvres:
            return
        if self.time - self._last_rejoin[i] < period - 1e-9:
            return
        route, progress = self.routes[i], int(self.progress[i])
        lateral, heading = off_route(route, self.x[i, :3], progress)
        far = rc.rejoin_distance > 0 and off > rc.rejoin_distance
        if lateral <= rc.recover_offset and heading <= rc.recover_heading and not far:
            return
        joined = self._connector(i, route, progress)
        v_max = self.config.planner.v_cruise if self.status[i] == Status.FREE else self.config.planner.v_ref
        if joined is not None:
            p = self.config.planner
            self._assign_route(i, joined, speed_profile(joined, v_max, p.a_lat, p.a_dec))
        elif far:
            if self._route_or_none(i, route.goal, v_max) is None:
                return
        else:
            return
        self._last_rejoin[i] = self.time
        self.rejoins += 1

    def route_left(self) -> np.ndarray:
        """Length of route ahead of each vehicle ``(N,)`` [m]; NaN for parked vehicles (no route)."""
        out = np.full(len(self.x), np.nan)
        for i, route in enumerate(self.routes):
            if route is not None and not self.parked[i]:
                out[i] = route.length - float(route.s[min(int(self.progress[i]), len(route.s) - 1)])
        return out

    def min_gap(self) -> float:
        """The smallest distance between two footprint centres of cars at one level now [m] (inf with fewer than
        two vehicles)."""
        if len(self._pairs[0]) == 0:
            return math.inf
        c = self.footprint_centres()
        gaps = np.linalg.norm(c[self._pairs[0]] - c[self._pairs[1]], axis=1)
        if self.network.levelled:
            height = self.heights()
            gaps[np.abs(height[self._pairs[0]] - height[self._pairs[1]]) >= LEVEL_APART] = np.inf
        return float(gaps.min())

    def footprint_centres(self) -> np.ndarray:
        """Footprint centres ``(N, 2)`` [m] (the state is the rear axle)."""
        off = self.config.vehicle.center_offset
        return self.x[:, :2] + off * np.column_stack((np.cos(self.x[:, 2]), np.sin(self.x[:, 2])))

    def _check_collisions(self, times: list[float], states: np.ndarray) -> None:
        """Collisions at the steps ``times`` with states ``(S, N, 4)``: a pair whose boxes overlap at a step and did
        not at the step before is one collision event."""
        if len(self._pairs[0]) == 0:
            return
        off, v = self.config.vehicle.center_offset, self.config.vehicle
        c = states[..., :2] + off * np.stack((np.cos(states[..., 2]), np.sin(states[..., 2])), axis=-1)
        a, b = self._pairs
        if self.network.levelled:  # a car on a bridge passes over the road under it
            height = self.heights()
            apart = np.abs(height[a] - height[b]) >= LEVEL_APART
        else:
            apart = np.zeros(len(a), dtype=bool)
        # Boxes whose centres are farther apart than their diagonal cannot touch: only the others are tested.
        step, near, least = kernels.near_at_steps(c, a, b, apart, math.hypot(v.length, v.width) + 1e-6)
        overlap = np.zeros((len(c), len(a)), dtype=bool)
        if len(near):
            an, bn = a[near], b[near]
            overlap[step, near] = boxes_overlap(
                c[step, an], states[step, an, 2], c[step, bn], states[step, bn, 2], v.length, v.width
            )
        starts = overlap & ~np.concatenate((self._overlap[None], overlap[:-1]))  # touching now, not the step before
        for k, p in zip(*np.nonzero(starts), strict=True):  # in step order, then pair order
            self.collisions.events.append(Collision(times[k], int(a[p]), int(b[p])))
        self._overlap = overlap[-1].copy()
        self.collisions.overlap_steps += int(overlap.sum())
        self.collisions.min_distance = min(self.collisions.min_distance, float(least))

    # -- paths --------------------------------------------------------------------------------------------

    def path_ahead(self, i: int, look: float, step: float) -> tuple[np.ndarray, np.ndarray]:
        """Rear-axle points ``(M, 2)`` and headings ``(M,)`` of car ``i``'s route ``step``, ``2 step`` .. ``look``
        metres ahead of its progress."""
        route = self.routes[i]
        s0 = float(route.s[min(int(self.progress[i]), len(route.s) - 1)])
        s = np.minimum(s0 + np.arange(step, look + 1e-9, step), route.length)
        xy = np.column_stack((np.interp(s, route.s, route.xy[:, 0]), np.interp(s, route.s, route.xy[:, 1])))
        return xy, np.interp(s, route.s, route.yaw)  # unwrapped already (``Route``)

    # -- end ------------------------------------------------------------------------------------------------

    def all_released(self) -> bool:
        return not self._unreleased

    def done(self) -> bool:
        """Every request delivered (or given up: `unreachable`), or the time cap reached."""
        if self.time >= self.config.episode.time_cap - 1e-9:
            return True
        gone = set(self.unreachable)
        return self.all_released() and all(
            not math.isnan(r.dropoff_time) or r.id in gone for r in self.records.values()
        )
