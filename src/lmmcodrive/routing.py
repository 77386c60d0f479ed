"""Routing on the lane graph: projection of world points, A* between them, dense smoothed reference paths.

The lane graph (``RoadNetwork.graph``) has one node per lane segment and an edge ``u -> v`` of weight
``length(u)`` where ``v`` continues ``u``. A trip from point ``a`` (on segment ``A`` at ``s_a``) to point ``b``
(on ``B`` at ``s_b``) has length ``d(A -> B) - s_a + s_b``, where ``d`` is the path weight; A* uses the straight
line from the start of a segment to the start of ``B`` as its heuristic, which never overestimates.

A ``Route`` is a polyline at about ``spacing`` metres with heading, curvature and arc length; ``smooth_route``
applies a Savitzky-Golay filter; ``ReferencePath`` answers nearest-point queries with a KD-tree.
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial import cKDTree

from lmmcodrive.errors import RouteError
from lmmcodrive.geometry import (
    arc_length,
    drop_duplicate_points,
    polyline_curvature,
    polyline_heading,
    resample_polyline,
    wrap_to_pi,
)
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

    @property
    def length(self) -> float:
        """Length of the route [m]."""
        return float(self.s[-1])


def _make_route(xy: np.ndarray, segments, start: LanePoint, goal: LanePoint) -> Route:
    s = arc_length(xy)
    yaw = polyline_heading(xy)
    return Route(xy, yaw, polyline_curvature(yaw, s), s, tuple(segments), start, goal)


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
    xy = savgol_filter(route.xy, w, polyorder, axis=0, mode="interp")
    xy[0], xy[-1] = route.xy[0], route.xy[-1]
    return _make_route(xy, route.segments, route.start, route.goal)


class Router:
    """A* routing inside the strongly connected component of a ``RoadNetwork``.

    Args:
        network: the road network.
        spacing: spacing of route polylines [m].
        search: ``"astar"`` (default) or ``"dijkstra"`` (same answers, no heuristic; the benchmark baseline).
    """

    def __init__(self, network: RoadNetwork, spacing: float = 1.0, search: str = "astar") -> None:
        if search not in ("astar", "dijkstra"):
            raise ValueError(f"search must be 'astar' or 'dijkstra', not {search!r}")
        self.network = network
        self.spacing = spacing
        self.search = search
        self.graph: nx.DiGraph = network.graph.subgraph(network.component).copy()
        self._start_xy = {i: network.segments[i].xy[0] for i in network.component}
        self._h_tables: dict[int, dict[int, float]] = {}
        seg_ids, s_vals, pts = [], [], []
        for i in sorted(network.component):
            seg = network.segments[i]
            s = np.linspace(0.0, seg.length, max(2, int(np.ceil(seg.length / _PROJECTION_STEP)) + 1))
            pts.append(np.column_stack((np.interp(s, seg.s, seg.xy[:, 0]), np.interp(s, seg.s, seg.xy[:, 1]))))
            s_vals.append(s)
            seg_ids.append(np.full(len(s), i))
        self._proj_seg = np.concatenate(seg_ids)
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
        points = [self._lane_point(int(i)) for i in idx]
        score = [d + 5.0 * abs(float(wrap_to_pi(p.yaw - yaw))) for d, p in zip(dist, points, strict=True)]
        return points[int(np.argmin(score))]

    def _lane_point(self, idx: int) -> LanePoint:
        return self.network.segments[int(self._proj_seg[idx])].point_at(float(self._proj_s[idx]))

    # -- search -----------------------------------------------------------------------------------------------

    def _heuristic(self, goal: int):
        """Straight-line distance from each segment start to the start of ``goal`` [m], as a lookup table."""
        table = self._h_tables.get(goal)
        if table is None:
            gx, gy = self._start_xy[goal]
            table = {u: float(np.hypot(x - gx, y - gy)) for u, (x, y) in self._start_xy.items()}
            self._h_tables[goal] = table
        return lambda u, _goal: table[u]

    def _shortest(self, a: int, b: int) -> list[int]:
        if self.search == "dijkstra":
            return nx.dijkstra_path(self.graph, a, b, weight="weight")
        return nx.astar_path(self.graph, a, b, heuristic=self._heuristic(b), weight="weight")

    def segment_path(self, start: LanePoint, goal: LanePoint) -> tuple[list[int], float]:
        """Segments from ``start`` to ``goal`` and the trip length [m]; ``RouteError`` if unreachable."""
        a, b = start.segment, goal.segment
        if a not in self.graph or b not in self.graph:
            raise RouteError(f"lane segment {a if a not in self.graph else b} is outside the routable network")
        if a == b and goal.s >= start.s:
            return [a], goal.s - start.s
        try:
            if a != b:
                path = self._shortest(a, b)
                return path, nx.path_weight(self.graph, path, "weight") - start.s + goal.s
            # Same segment, goal behind the start: go around through one of the successors.
            best: tuple[float, list[int]] | None = None
            for c in self.graph.successors(a):
                tail = self._shortest(c, a)
                cost = self.graph[a][c]["weight"] + nx.path_weight(self.graph, tail, "weight")
                if best is None or cost < best[0]:
                    best = (cost, [a, *tail])
        except nx.NetworkXNoPath:
            best = None
        if best is None:
            raise RouteError(f"no route from lane segment {a} to lane segment {b}")
        return best[1], best[0] - start.s + goal.s

    def distances_from(self, start: LanePoint, goals: list[LanePoint]) -> np.ndarray:
        """Route lengths ``(G,)`` [m] from ``start`` to each goal (one Dijkstra run; ``inf`` if unreachable)."""
        if start.segment not in self.graph:
            return np.full(len(goals), np.inf)
        reach = nx.single_source_dijkstra_path_length(self.graph, start.segment, weight="weight")
        out = np.empty(len(goals))
        for k, g in enumerate(goals):
            if g.segment == start.segment:
                out[k] = g.s - start.s if g.s >= start.s else self.segment_path(start, g)[1]
            else:
                out[k] = reach.get(g.segment, np.inf) - start.s + g.s
        return out

    def distance(self, start: LanePoint, goal: LanePoint) -> float:
        """Route length [m] between two lane points (no polyline is built)."""
        return self.segment_path(start, goal)[1]

    def route(self, start: np.ndarray | LanePoint, goal: np.ndarray | LanePoint) -> Route:
        """Route between two world points ``(2,)`` or lane points; raises ``RouteError`` if unreachable."""
        a = start if isinstance(start, LanePoint) else self.project(np.asarray(start, dtype=float))
        b = goal if isinstance(goal, LanePoint) else self.project(np.asarray(goal, dtype=float))
        path, _ = self.segment_path(a, b)
        segs = self.network.segments
        pieces = [segs[i].xy for i in path]
        first, last = segs[path[0]], segs[path[-1]]
        if len(path) == 1:
            pieces[0] = first.xy[(first.s > a.s) & (first.s < b.s)]
        else:
            pieces[0] = first.xy[first.s > a.s]
            pieces[-1] = last.xy[last.s < b.s]
        xy = drop_duplicate_points(np.concatenate([a.xy[None], *pieces, b.xy[None]]))
        if len(xy) < 2:
            xy = np.array([a.xy, a.xy + 1e-3 * np.array([np.cos(a.yaw), np.sin(a.yaw)])])
        return _make_route(resample_polyline(xy, self.spacing), path, a, b)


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
