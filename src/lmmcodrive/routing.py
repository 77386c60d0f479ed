"""Routing on the lane graph: projection of world points, A* between them, dense smoothed reference paths.

The lane graph (``RoadNetwork.graph``) has one node per lane segment, a ``follow`` edge ``u -> v`` of weight
``length(u)`` where ``v`` continues ``u``, and a ``change`` edge to a neighbour lane where a lane change is allowed.
A change keeps the progress along the road (the car arrives on the neighbour about as far along as it left) and
costs ``lane_change_cost`` metres, so routes prefer staying in lane. A trip from point ``a`` (on segment ``A`` at
``s_a``) to point ``b`` (on ``B`` at ``s_b``) has length ``d(A -> B) - s_a + s_b``, where ``d`` is the path
weight; A* uses the straight line from the start of a segment to the start of ``B`` as its heuristic, which never
overestimates (a change edge costs more than the lane width it crosses). A search may add a ``congestion`` cost to
entering segments (metres per segment: the world's cars queued there, ``routing.congestion_cost``) or to taking
single edges (a lane change a car waited too long for, ``sim.lanechange.ChangeRule.give_up``); it only adds, so the
heuristic still never overestimates.

A ``Route`` is a polyline at about ``spacing`` metres with heading, curvature, arc length and the lane corridor
around each point; a lane change is a smoothstep transition over ``lane_change_length`` metres whose corridor is
both lanes. ``smooth_route`` applies a Savitzky-Golay filter; ``ReferencePath`` answers nearest-point queries with a
KD-tree.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from lmmcodrive.errors import RouteError
from lmmcodrive.geometry import (
    arc_length,
    polyline_curvature,
    polyline_heading,
    resample_polyline,
    wrap_to_pi,
)
from lmmcodrive.graphs import astar_path, dijkstra_from
from lmmcodrive.maps.network import LanePoint, RoadNetwork

#: Spacing of the points on which lane projection is done [m].
_PROJECTION_STEP = 0.25


@dataclass(frozen=True, eq=False)
class Route:
    """A driveable path between two lane points.

    Attributes:
        xy: ``(M, 2)`` positions [m], about ``spacing`` apart; ``yaw: (M,)`` [rad] unwrapped;
        curvature: ``(M,)`` [1/m], left positive; ``s: (M,)`` cumulative length [m].
        segments: lane segment indices traversed, in order.
        start, goal: the projected end points.
    """

    xy: np.ndarray
    yaw: np.ndarray
    curvature: np.ndarray
    s: np.ndarray
    segments: tuple[int, ...]
    start: LanePoint
    goal: LanePoint
    corridor: np.ndarray

    @property
    def length(self) -> float:
        """Length of the route [m]."""
        return float(self.s[-1])

    def normals(self) -> np.ndarray:
        """Left unit normals ``(M, 2)`` of the route."""
        return np.column_stack((-np.sin(self.yaw), np.cos(self.yaw)))


#: Corridor of a route built without a map: a 3.5 m lane centred on the path [m].
DEFAULT_CORRIDOR = (-1.75, 1.75)


def _make_route(xy: np.ndarray, segments, start: LanePoint, goal: LanePoint, corridor=None) -> Route:
    """A route through ``xy: (M, 2)``; ``corridor: (M, 2)`` lateral positions [m] of the right and left edge of
    the drivable lane(s) relative to each point, along the left normal (default ``DEFAULT_CORRIDOR``)."""
    s = arc_length(xy)
    yaw = polyline_heading(xy)
    if corridor is None:
        corridor = np.tile(DEFAULT_CORRIDOR, (len(xy), 1))
    return Route(xy, yaw, polyline_curvature(yaw, s), s, tuple(segments), start, goal, np.asarray(corridor, float))


@functools.lru_cache(maxsize=64)
def _savgol_matrix(window: int, polyorder: int) -> np.ndarray:
    """``S: (window, window)``: the values at a window's points of the least-squares polynomial of degree
    ``polyorder`` through the window's samples (``S @ y``); its middle row is the Savitzky-Golay smoothing
    kernel, its first and last rows the fits that ``scipy.signal.savgol_filter``'s ``mode="interp"`` uses at the
    ends."""
    t = np.arange(window, dtype=float) - window // 2
    V = t[:, None] ** np.arange(polyorder + 1)
    S = V @ np.linalg.pinv(V)
    S.setflags(write=False)
    return S


def savgol_smooth(y: np.ndarray, window: int, polyorder: int) -> np.ndarray:
    """Savitzky-Golay smoothing of ``y: (M, D)`` along its first axis over an odd ``window <= M`` of samples, as
    ``scipy.signal.savgol_filter(y, window, polyorder, axis=0, mode="interp")`` (a test checks it against scipy):
    the middle row of ``_savgol_matrix`` slides over the inside, the first and last windows' polynomial fits give
    the ends. Routes are smoothed one after another at every task change; the kernel is built once per window
    instead of once per route, and scipy.signal's import (0.75 s) is not paid by every run."""
    y = np.asarray(y, dtype=float)
    S, half = _savgol_matrix(window, polyorder), window // 2
    out = np.empty_like(y)
    windows = np.lib.stride_tricks.sliding_window_view(y, window, axis=0)  # (M - window + 1, D, window)
    out[half : len(y) - half] = windows @ S[half]
    out[:half] = S[:half] @ y[:window]
    out[len(y) - half :] = S[half + 1 :] @ y[len(y) - window :]
    return out


def smooth_route(route: Route, window: float = 7.0, polyorder: int = 3) -> Route:
    """Savitzky-Golay smoothing of a route's positions over ``window`` metres (end points kept)."""
    n = len(route.xy)
    spacing = route.length / max(n - 1, 1)
    w = round(window / max(spacing, 1e-9)) | 1  # odd number of samples
    if n < 5 or w <= polyorder:
        return route
    w = min(w, n if n % 2 else n - 1)
    if w <= polyorder:
        return route
    xy = savgol_smooth(route.xy, w, polyorder)
    xy[0], xy[-1] = route.xy[0], route.xy[-1]
    shift = np.sum((xy - route.xy) * route.normals(), axis=1)  # the lane edges stay where they are
    return _make_route(xy, route.segments, route.start, route.goal, route.corridor - shift[:, None])


class _Weights:
    """Edge weights of one search (``Router._weight``): an array over the router's compressed rows (``edges``,
    ``Router._edge_weights``; NaN hides an edge) for the compiled searches, and called per edge as networkx and
    the path lengths ask (``None`` for a hidden edge)."""

    def __init__(self, router: Router, start: LanePoint | None, goal: LanePoint | None, congestion) -> None:
        self.router, self.start, self.goal, self.congestion = router, start, goal, congestion
        self._edges: np.ndarray | None = None

    def __call__(self, u: int, v: int, _data: dict) -> float | None:
        w = float(self.edges[self.router._edge_of[u, v]])
        return None if w != w else w

    @property
    def edges(self) -> np.ndarray:
        if self._edges is None:
            self._edges = self.router._edge_weights(self.start, self.goal, self.congestion)
        return self._edges


class Router:
    """A* routing inside the strongly connected component of a ``RoadNetwork``.

    Args:
        network: the road network.
        spacing: spacing of route polylines [m].
        search: ``"astar"`` (default) or ``"dijkstra"`` (same answers, no heuristic; the benchmark baseline).
        lane_change_length: length of a lane-change transition [m] (shorter where the lane leaves less room).
        lane_change_cost: what a lane change adds to a route's length in the search [m]; at least the lane width,
            so that the A* heuristic stays consistent.
    """

    def __init__(
        self,
        network: RoadNetwork,
        spacing: float = 1.0,
        search: str = "astar",
        lane_change_length: float = 25.0,
        lane_change_cost: float = 15.0,
    ) -> None:
        if search not in ("astar", "dijkstra"):
            raise ValueError(f"search must be 'astar' or 'dijkstra', not {search!r}")
        self.network = network
        self.spacing = spacing
        self.search = search
        self.lane_change_length = lane_change_length
        self.lane_change_cost = lane_change_cost
        graph = network.graph.subgraph(network.component).copy()
        for _, _, data in graph.edges(data=True):
            if data.get("kind") == "change":
                data["weight"] = lane_change_cost
        # a lane change needs room on its target lane; the part of the component that routes can cross under
        # that rule (all of it unless lane_change_length exceeds the map's shortest changeable lanes)
        transit = [(u, v) for u, v, d in graph.edges(data=True)
                   if d["kind"] != "change" or network.segments[v].length >= lane_change_length]  # fmt: skip
        parts = list(nx.strongly_connected_components(graph.edge_subgraph(transit))) if transit else []
        largest = max(parts, key=len) if parts else set()
        self.component: frozenset[int] = frozenset(largest) if len(largest) < len(graph) else network.component
        self.graph: nx.DiGraph = graph if len(largest) == len(graph) else graph.subgraph(largest).copy()
        self._start_xy = {i: network.segments[i].xy[0] for i in self.component}
        self._index_searches()
        self._intervals: dict[tuple[float, bool], dict[int, tuple[float, float]]] = {}
        seg_ids, s_vals, pts, yaws = [], [], [], []
        for i in sorted(self.component):
            seg = network.segments[i]
            s = np.linspace(0.0, seg.length, max(2, int(np.ceil(seg.length / _PROJECTION_STEP)) + 1))
            pts.append(np.column_stack((np.interp(s, seg.s, seg.xy[:, 0]), np.interp(s, seg.s, seg.xy[:, 1]))))
            yaws.append(np.interp(s, seg.s, seg.yaw))  # what LaneSegment.point_at gives, for the heading score
            s_vals.append(s)
            seg_ids.append(np.full(len(s), i))
        self._proj_yaw = np.concatenate(yaws)
        self._proj_seg = np.concatenate(seg_ids)
        self._proj_junction = np.array([network.segments[k].junction_id for k in self._proj_seg], dtype=int)
        self._proj_s = np.concatenate(s_vals)
        self._proj_tree = cKDTree(np.concatenate(pts))

    # -- projection -------------------------------------------------------------------------------------------

    def project(self, xy: np.ndarray, yaw: float | None = None, k: int = 48) -> LanePoint:
        """Nearest centreline point of the component to ``xy: (2,)``.

        With ``yaw`` [rad], among the ``k`` nearest candidates the one that best matches the heading wins
        (distance + 5 m per radian of heading error), which picks the right lane where lanes overlap.
        """
        if yaw is None:
            _, idx = self._proj_tree.query(xy)
            return self._lane_point(int(idx))
        dist, idx = self._proj_tree.query(xy, k=k)
        score = dist + 5.0 * np.abs(wrap_to_pi(self._proj_yaw[idx] - yaw))
        return self._lane_point(int(idx[int(np.argmin(score))]))

    def project_segments(self, xy: np.ndarray, yaw: np.ndarray, k: int = 48) -> np.ndarray:
        """The segment ``(M,)`` of ``project(xy[j], yaw[j])`` for each of ``xy: (M, 2)``, in one tree query (a
        frame's lanes)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if not len(xy):
            return np.zeros(0, dtype=int)
        dist, idx = self._proj_tree.query(xy, k=k)
        dist, idx = dist.reshape(len(xy), -1), idx.reshape(len(xy), -1)
        score = dist + 5.0 * np.abs(wrap_to_pi(self._proj_yaw[idx] - np.asarray(yaw, dtype=float)[:, None]))
        return self._proj_seg[idx[np.arange(len(xy)), np.argmin(score, axis=1)]]

    def junction_ids(self, xy: np.ndarray) -> np.ndarray:
        """Junction id ``(M,)`` of the nearest lane to each of ``xy: (M, 2)``; -1 where that lane is no junction."""
        _, idx = self._proj_tree.query(np.asarray(xy, dtype=float))
        return self._proj_junction[idx]

    def _lane_point(self, idx: int) -> LanePoint:
        return self.network.segments[int(self._proj_seg[idx])].point_at(float(self._proj_s[idx]))

    # -- search -----------------------------------------------------------------------------------------------

    def _index_searches(self) -> None:
        """The graph as compressed rows for the compiled searches (``graphs.astar_path``, ``graphs.dijkstra_from``):
        vertices in the graph's order, each one's edges in its adjacency's order (the order networkx visits them),
        with what ``_weight`` looks at per edge."""
        segs = self.network.segments
        self._vertices = np.array(list(self.graph.nodes), dtype=np.int64)
        self._vertex = {int(u): k for k, u in enumerate(self._vertices.tolist())}
        self._segment_vertex = np.full(len(self.network.segments), -1, dtype=np.int64)
        self._segment_vertex[self._vertices] = np.arange(len(self._vertices))
        sections: dict[tuple, int] = {}
        section = np.array([sections.setdefault(tuple(segs[u].lane_id[:2]), len(sections)) for u in self._vertices])
        start, heads, tails, base, change = [0], [], [], [], []
        self._edge_of: dict[tuple[int, int], int] = {}
        for k, u in enumerate(self._vertices.tolist()):
            for v, data in self.graph[u].items():
                self._edge_of[u, v] = len(heads)
                heads.append(self._vertex[v])
                tails.append(k)
                base.append(data["weight"])
                change.append(data["kind"] == "change")
            start.append(len(heads))
        self._csr = (np.array(start, dtype=np.int64), np.array(heads, dtype=np.int64))
        heads_, tails_ = self._csr[1], np.array(tails, dtype=np.int64)
        self._edge_base = np.array(base, dtype=float)
        self._edge_change = np.array(change, dtype=bool)
        keys = tails_ * len(self._vertices) + heads_  # each edge as tail * V + head, sorted: the kind of a step
        by_key = np.argsort(keys, kind="stable")
        self._edge_keys, self._edge_key_change = keys[by_key], self._edge_change[by_key]
        self._edge_section = section[tails_]  # the road section of the edge's tail (``_weight``'s ``here`` test)
        self._edge_head = heads_
        self._edge_head_segment = self._vertices[heads_]
        self._edge_head_length = np.array([segs[v].length for v in self._vertices[heads_].tolist()])
        self._sections = sections
        self._vertex_start = np.array([self._start_xy[int(u)] for u in self._vertices.tolist()]).reshape(-1, 2)
        self._h_arrays: dict[int, np.ndarray] = {}

    def _heuristic_array(self, goal: int) -> np.ndarray:
        """Straight-line distance from each vertex's segment start to the start of ``goal`` [m], over the
        vertices."""
        table = self._h_arrays.get(goal)
        if table is None:
            gx, gy = self._start_xy[goal]
            table = np.hypot(self._vertex_start[:, 0] - gx, self._vertex_start[:, 1] - gy)
            self._h_arrays[goal] = table
        return table

    def _heuristic(self, goal: int):
        """``_heuristic_array`` as networkx's A* asks for it (the routing benchmark's and the tests' reference)."""
        table = self._heuristic_array(goal)
        return lambda u, _goal: float(table[self._vertex[u]])

    def _weight(self, start: LanePoint | None, goal: LanePoint | None, congestion: dict | None = None):
        """Edge weights of a search from ``start`` (to ``goal``): a lane change out of the start segment needs
        room ahead of the start, and one into the goal segment must arrive before the goal; others are hidden.
        ``start`` None: a search that enters every segment at its beginning (a detour's tail). ``congestion``:
        metres added to entering a segment, or to taking an edge ``(u, v)`` (``_edge_weights``)."""
        return _Weights(self, start, goal, congestion)

    def _edge_weights(self, start: LanePoint | None, goal: LanePoint | None, congestion: dict | None):
        """Every edge's weight in the compressed rows for a search from ``start`` to ``goal`` (``_weight``): its
        length or a change's cost, plus the ``congestion`` of the segment it enters (keys that are segments) and of
        the edge itself (keys ``(u, v)``); NaN where a lane change has
        no room (``lane_change_length`` ahead of the start on its own section, else from the target's start,
        must fit on the target, and arrive before the goal on the goal's segment)."""
        w = self._edge_base
        if congestion:
            extra = np.zeros(len(self._vertices))
            on_edge = np.zeros(len(w))
            for key, metres in congestion.items():
                if isinstance(key, tuple):  # one edge (u, v) of the lane graph
                    if (e := self._edge_of.get((int(key[0]), int(key[1])))) is not None:
                        on_edge[e] += metres
                elif (k := self._vertex.get(int(key))) is not None:
                    extra[k] = metres
            w = w + extra[self._edge_head] + on_edge
        else:
            w = w.copy()
        room = self.lane_change_length
        ahead = 0.0
        if start is not None:
            here = self._sections.get(tuple(self.network.segments[start.segment].lane_id[:2]), -1)
            ahead = np.where(self._edge_section == here, start.s, 0.0)
        hidden = self._edge_change & (ahead + room > self._edge_head_length)
        if goal is not None:
            hidden |= self._edge_change & (self._edge_head_segment == goal.segment) & (goal.s < ahead + room)
        w[hidden] = np.nan
        return w

    def _shortest(self, a: int, b: int, weight: _Weights) -> list[int]:
        """The segments of the shortest path from ``a`` to ``b`` (``NetworkXNoPath`` if there is none): A*,
        compiled (``graphs.astar_path``, networkx's ``astar_path`` step for step), or networkx's Dijkstra."""
        if self.search == "dijkstra":
            return nx.dijkstra_path(self.graph, a, b, weight=weight)
        path = astar_path(*self._csr, weight.edges, self._heuristic_array(b), self._vertex[a], self._vertex[b])
        if not len(path):
            raise nx.NetworkXNoPath(f"Node {b} not reachable from {a}")
        return self._vertices[path].tolist()

    def segment_path(
        self, start: LanePoint, goal: LanePoint, congestion: dict | None = None
    ) -> tuple[list[int], float]:
        """Segments from ``start`` to ``goal`` and the trip's cost [m] (its length, plus the ``congestion`` it
        enters); ``RouteError`` if unreachable."""
        a, b = start.segment, goal.segment
        if a not in self.graph or b not in self.graph:
            raise RouteError(f"lane segment {a if a not in self.graph else b} is outside the routable network")
        if a == b and goal.s >= start.s:
            return [a], goal.s - start.s
        weight = self._weight(start, goal, congestion)
        if a != b:
            try:
                path = self._shortest(a, b, weight)
                return path, self._path_length(path, weight) - start.s + goal.s
            except nx.NetworkXNoPath:
                pass  # e.g. the goal lane is entered by a change that the start is too far along to make
        # Go around: leave the start segment at its end, then on from there (the goal behind the start on its
        # own segment, or a lane change the start has passed). Past the end of the start's section a later pass
        # through it enters at its beginning, so the tail is searched as from there. A segment that continues
        # into none is left by a lane change it still has room for; that tail keeps the start's progress (a
        # change keeps it: changing back never goes backwards).
        tail_weight = self._weight(None, goal, congestion)
        follows = [c for c in self.graph.successors(a) if self.graph[a][c]["kind"] == "follow"]
        firsts = [(c, tail_weight) for c in follows] or [
            (c, weight) for c in self.graph.successors(a) if c != b and weight(a, c, self.graph[a][c]) is not None
        ]
        best: tuple[float, list[int]] | None = None
        for c, w in firsts:
            try:
                tail = [c] if c == b else self._shortest(c, b, w)
            except nx.NetworkXNoPath:
                continue
            cost = weight(a, c, self.graph[a][c]) + self._path_length(tail, w)
            if best is None or cost < best[0]:
                best = (cost, [a, *tail])
        if best is None:
            raise RouteError(f"no route from lane segment {a} to lane segment {b}")
        return best[1], best[0] - start.s + goal.s

    def _path_length(self, path: list[int], weight) -> float:
        return float(sum(weight(u, v, self.graph[u][v]) for u, v in itertools.pairwise(path)))

    def distances_from(self, start: LanePoint, goals: list[LanePoint]) -> np.ndarray:
        """Route lengths ``(G,)`` [m] from ``start`` to each goal (one Dijkstra run; ``inf`` if unreachable).

        A goal that the one search reaches only by a lane change arriving behind it, or not at all (a change the
        start is too far along to make), is routed on its own (``segment_path`` goes around)."""
        if start.segment not in self.graph:
            return np.full(len(goals), np.inf)
        source = self._vertex[start.segment]
        reach, pred = dijkstra_from(*self._csr, self._weight(start, None).edges, source)
        seg = np.fromiter((int(g.segment) for g in goals), dtype=np.int64, count=len(goals))
        goal_s = np.fromiter((float(g.s) for g in goals), dtype=float, count=len(goals))
        v = np.full(len(goals), -1, dtype=np.int64)  # each goal's vertex, -1 for a segment not in the graph
        known = (seg >= 0) & (seg < len(self._segment_vertex))
        v[known] = self._segment_vertex[seg[known]]
        has = v >= 0
        reached = np.zeros(len(goals), dtype=bool)
        reached[has] = np.isfinite(reach[v[has]])
        # The one search hides no change edge for a goal: a goal whose last step is a change arriving behind it
        # is routed on its own (as is one on the start's segment, or one the search did not reach).
        late = np.zeros(len(goals), dtype=bool)
        last = np.flatnonzero(reached & (v != source))
        if len(last):
            before = pred[v[last]]
            kind = np.searchsorted(self._edge_keys, before * len(self._vertices) + v[last])
            behind = np.where(self._vertices[before] == start.segment, start.s, 0.0) + self.lane_change_length
            late[last] = self._edge_key_change[kind] & (goal_s[last] < behind)
        alone = (seg == start.segment) | late | (~reached & has)
        out = np.where(reached, reach[np.maximum(v, 0)], np.inf) - start.s + goal_s
        for k in np.flatnonzero(alone).tolist():
            try:
                out[k] = self.segment_path(start, goals[k])[1]
            except RouteError:
                out[k] = np.inf
        return out

    def routable_intervals(self, margin: float = 5.0, arrive: bool = True) -> dict[int, tuple[float, float]]:
        """Where on each segment a point can be routed to and from under this router's rules: ``{segment: (lo,
        hi)}`` [m along it], at least ``margin`` from either end. A lane entered by no follow link is reached only
        by a lane change, which arrives ``lane_change_length`` along it at the earliest (``arrive``: points must
        be reachable, as request points; false: only left, as start positions); a lane that continues into none
        must be left by a change with room on its target. Segments with no such room are left out."""
        key = (margin, arrive)
        if key in self._intervals:
            return dict(self._intervals[key])
        room = self.lane_change_length
        segs = self.network.segments
        out: dict[int, tuple[float, float]] = {}
        for i in sorted(self.component):
            lo, hi = margin, segs[i].length - margin
            kinds = [(self.graph[u][i]["kind"], u) for u in self.graph.predecessors(i)]
            if arrive and not any(k == "follow" for k, _ in kinds):
                lo = max(lo, room + 1.0)
            nexts = [(self.graph[i][v]["kind"], v) for v in self.graph.successors(i)]
            if not any(k == "follow" for k, _ in nexts):
                hi = min(hi, max((segs[v].length - room for k, v in nexts if k == "change"), default=-np.inf))
            if hi > lo:
                out[i] = (lo, hi)
        self._intervals[key] = out
        return dict(out)

    def routable_length(self) -> float:
        """Lane length [m] on which points can be routed to and from (``routable_intervals`` without margins)."""
        return float(sum(hi - lo for lo, hi in self.routable_intervals(margin=0.0).values()))

    def distance(self, start: LanePoint, goal: LanePoint) -> float:
        """Route length [m] between two lane points (no polyline is built)."""
        return self.segment_path(start, goal)[1]

    def route(
        self,
        start: np.ndarray | LanePoint,
        goal: np.ndarray | LanePoint,
        congestion: dict | None = None,
    ) -> Route:
        """Route between two world points ``(2,)`` or lane points; raises ``RouteError`` if unreachable.
        ``congestion``: metres added to entering a segment (keys: segments; the search prefers free lanes) or to
        taking one edge of the lane graph (keys ``(u, v)``: a lane change to stay out of)."""
        a = start if isinstance(start, LanePoint) else self.project(np.asarray(start, dtype=float))
        b = goal if isinstance(goal, LanePoint) else self.project(np.asarray(goal, dtype=float))
        path, _ = self.segment_path(a, b, congestion)
        xy, corridor = trace_path(self.network, path, a, b, self.lane_change_length)
        keep = np.concatenate(([True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6))
        xy, corridor = xy[keep], corridor[keep]
        if len(xy) < 2:
            xy = np.array([a.xy, a.xy + 1e-3 * np.array([np.cos(a.yaw), np.sin(a.yaw)])])
            corridor = np.repeat(corridor[:1], 2, axis=0)
        s = arc_length(xy)
        xy_new = resample_polyline(xy, self.spacing)
        s_new = arc_length(xy_new)
        corridor = np.column_stack([np.interp(s_new, s, corridor[:, k]) for k in range(2)])
        return _make_route(xy_new, path, a, b, corridor)


def _lane_piece(seg, s0: float, s1: float) -> tuple[np.ndarray, np.ndarray]:
    """Centreline points of ``seg`` from ``s0`` to ``s1`` [m] (both ends interpolated) and their corridor."""
    if s0 <= 0.0 and s1 >= seg.length:  # the whole segment: its own points
        return seg.xy, seg.corridor
    inner = (seg.s > s0) & (seg.s < s1)
    s = np.concatenate(([s0], seg.s[inner], [s1]))
    xy = np.column_stack((np.interp(s, seg.s, seg.xy[:, 0]), np.interp(s, seg.s, seg.xy[:, 1])))
    half = 0.5 * np.interp(s, seg.s, seg.width)
    return xy, np.column_stack((-half, half))


def _lane_change(seg, other, s0: float, length: float, spacing: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A smoothstep transition from ``seg`` at ``s0`` to the parallel lane ``other`` over ``length`` [m] of
    ``seg``; ``other`` is followed at the same fraction of its length. The corridor spans both lanes."""
    s = np.linspace(s0, s0 + length, max(2, int(np.ceil(length / spacing)) + 1))
    ratio = other.length / max(seg.length, 1e-9)
    pa = np.column_stack((np.interp(s, seg.s, seg.xy[:, 0]), np.interp(s, seg.s, seg.xy[:, 1])))
    pb = np.column_stack((np.interp(s * ratio, other.s, other.xy[:, 0]), np.interp(s * ratio, other.s, other.xy[:, 1])))
    yaw = np.interp(s, seg.s, seg.yaw)
    normal = np.column_stack((-np.sin(yaw), np.cos(yaw)))
    t = (s - s0) / max(length, 1e-9)
    blend = t * t * (3.0 - 2.0 * t)
    offset = np.sum((pb - pa) * normal, axis=1)  # the other lane's centre, left positive
    half_a = 0.5 * np.interp(s, seg.s, seg.width)
    half_b = 0.5 * np.interp(s * ratio, other.s, other.width)
    lateral = blend * offset
    corridor = np.column_stack(
        (np.minimum(-half_a, offset - half_b) - lateral, np.maximum(half_a, offset + half_b) - lateral)
    )
    return pa + blend[:, None] * (pb - pa), corridor


def trace_path(
    network: RoadNetwork, path: list[int], a: LanePoint, b: LanePoint, change_length: float
) -> tuple[np.ndarray, np.ndarray]:
    """The polyline ``(K, 2)`` [m] and corridor ``(K, 2)`` of a segment path from ``a`` to ``b``.

    Along follow edges the centrelines are joined; a run of change edges (one lane or several) is one transition
    of ``change_length`` [m] (less where the lanes leave less room) starting where the car is, arriving as far
    along the target lane."""
    segs = network.segments
    graph = network.graph
    xy_parts, cor_parts = [], []
    s_here = a.s
    k = 0
    while k < len(path):
        seg = segs[path[k]]
        m = k
        while m + 1 < len(path) and graph[path[m]][path[m + 1]].get("kind") == "change":
            m += 1
        if m > k:
            other = segs[path[m]]
            ratio = other.length / max(seg.length, 1e-9)
            end = b.s / ratio if m == len(path) - 1 else seg.length
            length = max(min(change_length, end - s_here - 1.0), 0.0)
            xy, cor = _lane_change(seg, other, s_here, length)
            s_here = (s_here + length) * ratio
        else:
            xy, cor = _lane_piece(seg, s_here, b.s if k == len(path) - 1 else seg.length)
            s_here = 0.0
        xy_parts.append(xy)
        cor_parts.append(cor)
        k = m if m > k else k + 1
    return np.concatenate(xy_parts), np.concatenate(cor_parts)


class ReferencePath:
    """Nearest-point queries on a route with a KD-tree (``scipy.spatial.cKDTree``)."""

    def __init__(self, route: Route) -> None:
        self.route = route
        self._tree = cKDTree(route.xy)

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index ``(P,)`` of the nearest route point to each of ``points: (P, 2)``, and the distances ``(P,)``."""
        dist, idx = self._tree.query(np.asarray(points, dtype=float))
        return idx, dist

    def lookup(self, points: np.ndarray) -> np.ndarray:
        """Reference ``(x, y, yaw, curvature)`` at the nearest route point to each of ``points: (P, 2)``; ``(P, 4)``."""
        idx, _ = self.nearest(points)
        r = self.route
        return np.column_stack((r.xy[idx], r.yaw[idx], r.curvature[idx]))
