"""Routing on the built-in town and on CARLA's Town10HD and Town01: 200 random trips each."""

from __future__ import annotations

import dataclasses
import itertools

import networkx as nx
import numpy as np
import pytest
from scipy.signal import savgol_filter

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.errors import RouteError
from lmmcodrive.geometry import heading_change_per_metre
from lmmcodrive.maps import LanePoint, load_map, sample_lane_points
from lmmcodrive.pathfit import drivable_route, make_router
from lmmcodrive.routing import ReferencePath, Router, savgol_smooth, smooth_route
from tests.support import shared_map

#: Sharpest heading change a route may have [rad/m]: the vehicle's full-lock curvature, tan(0.6) / 2.4 m.
MAX_HEADING_RATE = np.tan(0.6) / 2.4
#: How far smoothing may move a route point [m].
SMOOTHING_TOLERANCE = 0.15


@pytest.fixture(scope="module", params=["gridtown", "Town10HD", "Town01"])
def trips(request):
    network = load_map() if request.param == "gridtown" else load_map(shared_map(request.param))
    router = Router(network)
    rng = np.random.default_rng(7)
    points = sample_lane_points(network, rng, 400, min_separation=1.0, kerb_only=False)
    pairs = list(zip(points[::2], points[1::2], strict=True))
    return router, pairs, [router.route(a, b) for a, b in pairs]


def test_all_pairs_route(trips):
    _, pairs, routes = trips
    assert len(routes) == len(pairs) == 200
    assert all(
        r.segments[0] == a.segment and r.segments[-1] == b.segment for r, (a, b) in zip(routes, pairs, strict=True)
    )


def test_routes_are_continuous(trips):
    _, _, routes = trips
    for r in routes:
        assert np.diff(r.s).max() <= 1.5
        assert np.allclose(np.diff(r.s), np.linalg.norm(np.diff(r.xy, axis=0), axis=1))


def _changes(router, route) -> int:
    return sum(router.graph[u][v]["kind"] == "change" for u, v in itertools.pairwise(route.segments))


def test_routes_stay_in_their_lanes(trips):
    router, _, routes = trips
    segs = router.network.segments
    for r in routes:
        dist, idx = router._proj_tree.query(r.xy)
        half_width = np.array([0.5 * segs[int(router._proj_seg[k])].width.min() for k in idx])
        assert (dist <= half_width + 0.02).all()  # a lane change passes over the line between the lanes
        # the corridor holds the point, and is one lane wide outside lane changes, two inside
        width = r.corridor[:, 1] - r.corridor[:, 0]
        assert (r.corridor[:, 0] <= 1e-9).all() and (r.corridor[:, 1] >= -1e-9).all()
        assert width.min() >= 2 * half_width.min() - 1e-6
        if _changes(router, r) == 0:
            assert np.allclose(width, 2 * half_width, atol=0.05)


def test_heading_change_is_bounded(trips):
    _, _, routes = trips
    worst = max(heading_change_per_metre(r.yaw, r.s).max() for r in routes if len(r.s) > 1)
    assert worst <= MAX_HEADING_RATE


def test_route_is_at_least_the_straight_line(trips):
    _, pairs, routes = trips
    for r, (a, b) in zip(routes, pairs, strict=True):
        assert r.length >= np.hypot(b.x - a.x, b.y - a.y) - 1e-6


def test_astar_length_equals_dijkstra(trips):
    router, pairs, routes = trips
    dijkstra = Router(router.network, search="dijkstra")
    for r, (a, b) in zip(routes, pairs, strict=True):
        if a.segment == b.segment and b.s >= a.s:
            expected = b.s - a.s
        elif _changes(router, r) == 0 and a.segment != b.segment:
            follow = router.graph.edge_subgraph(
                [(u, v) for u, v, k in router.graph.edges(data="kind") if k == "follow"]
            )
            assert router.distance(a, b) <= nx.dijkstra_path_length(follow, a.segment, b.segment) - a.s + b.s + 1e-6
            expected = nx.path_weight(router.graph, list(r.segments), "weight") - a.s + b.s
        else:
            expected = dijkstra.distance(a, b)
        assert router.distance(a, b) == pytest.approx(dijkstra.distance(a, b), abs=1e-6)
        assert router.distance(a, b) == pytest.approx(expected, abs=1e-6)
        # the polyline: the trip less what the search charges for lane changes (a transition is a little longer
        # than the lane beside it, and in a curve the two lanes differ in length)
        driven = expected - router.lane_change_cost * _changes(router, r)
        segs = router.network.segments
        slack = sum(
            0.5 + abs(segs[u].length - segs[v].length)
            for u, v in itertools.pairwise(r.segments)
            if router.graph[u][v]["kind"] == "change"
        )
        assert r.length == pytest.approx(driven, abs=0.05 + 0.002 * expected + slack)


def test_smoothing_moves_points_little_and_keeps_ends(trips):
    _, _, routes = trips
    for r in routes:
        sm = smooth_route(r)
        assert np.linalg.norm(sm.xy - r.xy, axis=1).max() <= SMOOTHING_TOLERANCE
        assert np.array_equal(sm.xy[[0, -1]], r.xy[[0, -1]])


def test_smoothing_removes_a_kink():
    from lmmcodrive.routing import _make_route

    xy = np.column_stack((np.arange(0.0, 40.0), np.zeros(40)))
    xy[20:, 1] = 0.5 * np.arange(20)  # a sudden 26.6 degree bend
    p = LanePoint(0, 0.0, 0.0, 0.0, 0.0)
    raw = _make_route(xy, (0,), p, p)
    smooth = smooth_route(raw)
    raw_rate = heading_change_per_metre(raw.yaw, raw.s).max()
    assert heading_change_per_metre(smooth.yaw, smooth.s).max() < 0.7 * raw_rate


def test_kdtree_nearest_equals_brute_force(trips, rng):
    _, _, routes = trips
    route = max(routes, key=lambda r: r.length)
    ref = ReferencePath(route)
    lo, hi = route.xy.min(axis=0) - 5, route.xy.max(axis=0) + 5
    pts = rng.uniform(lo, hi, size=(500, 2))
    idx, dist = ref.nearest(pts)
    brute = np.linalg.norm(pts[:, None, :] - route.xy[None], axis=2)
    assert np.allclose(dist, brute.min(axis=1))
    assert np.allclose(brute[np.arange(len(pts)), idx], brute.min(axis=1))
    looked = ref.lookup(pts)
    assert np.allclose(looked[:, :2], route.xy[idx]) and np.allclose(looked[:, 2], route.yaw[idx])


def test_same_segment_behind_goes_around(town):
    router = Router(town)
    seg = next(s for s in town.segments if not s.is_junction and s.length > 50)
    a, b = seg.point_at(30.0), seg.point_at(10.0)
    r = router.route(a, b)
    assert r.segments[0] == r.segments[-1] == seg.index and len(r.segments) > 2
    assert r.length > 100.0


def test_projection_with_heading_picks_the_lane_of_that_direction(town):
    router = Router(town)
    seg = next(s for s in town.segments if not s.is_junction and s.length > 50 and s.left.type == "Solid")
    p = seg.point_at(25.0)
    # 1.75 m to the left is the lane boundary; the opposite lane's centre is 3.5 m away.
    left = p.xy + 1.6 * np.array([-np.sin(p.yaw), np.cos(p.yaw)])
    assert router.project(left, yaw=p.yaw).segment == seg.index
    assert router.project(left, yaw=p.yaw + np.pi).segment != seg.index


def test_projecting_many_points_at_once_finds_the_lanes_of_one_at_a_time(town, rng):
    router = Router(town)
    pts = np.concatenate([s.xy for s in town.segments])
    xy = pts[rng.choice(len(pts), 60, replace=False)] + rng.normal(0.0, 1.5, (60, 2))
    yaw = rng.uniform(-np.pi, np.pi, 60)
    one = [router.project(p, yaw=float(a)).segment for p, a in zip(xy, yaw, strict=True)]
    assert router.project_segments(xy, yaw).tolist() == one
    assert router.project_segments(np.zeros((0, 2)), np.zeros(0)).shape == (0,)


def test_outside_component_is_a_route_error(town10hd):
    # without lane changes part of Town10HD is outside the component
    network = dataclasses.replace(town10hd, component=town10hd.component_without_changes)
    router = Router(network)
    outside = next(i for i in range(len(town10hd.segments)) if i not in network.component)
    inside = next(iter(network.component))
    with pytest.raises(RouteError, match="outside"):
        router.route(town10hd.segments[outside].point_at(1.0), town10hd.segments[inside].point_at(1.0))


@pytest.mark.parametrize("name", ["gridtown", "Town10HD", "Town01", "Town02", "Town04"])
def test_drivable_routes_have_feasible_curvature(name):
    """Hundreds of trips on every map: after smoothing and the corridor fit, no kink and no turn tighter than 0.9
    of the full-lock curvature; the curvature changes at most 0.1 1/m per metre."""
    network = load_map() if name == "gridtown" else load_map(shared_map(name))
    config = ExperimentConfig()
    router = make_router(network, config.routing)
    points = sample_lane_points(network, np.random.default_rng(3), 400, min_separation=1.0, kerb_only=False)
    full_lock = np.tan(config.vehicle.steer_max) / config.vehicle.wheelbase
    for a, b in zip(points[::2], points[1::2], strict=True):
        raw = router.route(a, b)
        r = drivable_route(raw, config.routing, config.vehicle)
        assert np.abs(r.curvature).max() <= 0.9 * full_lock
        assert (np.abs(np.diff(r.curvature)) / np.diff(r.s)).max() <= 0.1
        # where the fit moved the path, the car stays inside its lane(s) with the clearance
        smoothed = smooth_route(raw, config.routing.smooth_window, config.routing.smooth_order)
        moved = np.linalg.norm(r.xy - smoothed.xy, axis=1) > 1e-3
        room = 0.5 * config.vehicle.width + config.routing.edge_clearance - 1e-3
        assert (r.corridor[moved, 0] <= -room).all() and (r.corridor[moved, 1] >= room).all()


def test_multi_lane_roads_gain_kerb_lanes_with_lane_changes(town10hd):
    assert len(town10hd.component_without_changes) == 149
    assert town10hd.component > town10hd.component_without_changes
    summary = town10hd.summary()
    assert summary["component_segments_without_lane_changes"] == 149
    assert summary["lane_change_links"] > 0


def test_lane_change_is_a_smooth_transition(town):
    router = Router(town)
    seg = next(
        s
        for s in town.segments
        if not s.is_junction and s.left_neighbour >= 0 and router.graph.has_edge(s.index, s.left_neighbour)
    )
    other = town.segments[seg.left_neighbour]
    a, b = seg.point_at(2.0), other.point_at(other.length - 2.0)
    r = router.route(a, b)
    assert r.segments == (seg.index, other.index)
    lateral = np.sum((r.xy - a.xy) * np.array([-np.sin(a.yaw), np.cos(a.yaw)]), axis=1)
    moved = np.flatnonzero((lateral > 0.1) & (lateral < 3.4))
    assert 15.0 <= r.s[moved[-1]] - r.s[moved[0]] <= router.lane_change_length + 1.0
    assert np.abs(r.curvature).max() < 0.1
    assert router.distance(a, b) == pytest.approx(b.s - a.s + router.lane_change_cost, abs=0.5)


def test_lane_changes_can_be_turned_off(town10hd):
    network = town10hd.without_lane_changes()
    assert len(network.component) == 149
    assert all(k == "follow" for _, _, k in network.graph.edges(data="kind"))
    router = Router(network)
    assert all(router.graph[u][v]["kind"] == "follow" for u, v in router.graph.edges)


@pytest.mark.parametrize(("n", "window", "order"), [(5, 5, 3), (9, 7, 3), (40, 7, 3), (200, 9, 2), (31, 31, 3)])
def test_savgol_smooth_is_scipys_interp_mode(n, window, order):
    y = np.cumsum(np.random.default_rng(n).normal(size=(n, 2)), axis=0) * 10.0
    want = savgol_filter(y, window, order, axis=0, mode="interp")
    got = savgol_smooth(y, window, order)
    assert got.shape == want.shape and np.allclose(got, want, rtol=0, atol=1e-10)
    assert not np.allclose(got, y)  # it smooths


def test_congestion_sends_a_route_round_a_queue(trips):
    """A search told that entering a segment costs more takes another way where one is no longer (Dijkstra on the
    same weights is the reference), and a congestion-free search is the plain shortest route."""
    router, pairs, routes = trips
    detoured = 0
    for (a, b), plain in list(zip(pairs, routes, strict=True))[:60]:
        path, cost = router.segment_path(a, b)
        assert router.route(a, b, {}).segments == plain.segments
        inner = path[1:-1]
        if not inner:
            continue
        jam = {inner[len(inner) // 2]: 500.0}  # 25 cars queued there at routing.congestion_cost 20 m
        around, around_cost = router.segment_path(a, b, jam)
        assert around_cost <= cost + 500.0 + 1e-6  # never worse than going through the queue
        if jam.keys().isdisjoint(around):
            detoured += 1
            assert around_cost >= cost - 1e-6  # the detour is no shorter than the shortest route
        assert router.route(a, b, jam).segments == tuple(around)
    assert detoured >= 5


def test_a_route_too_tight_for_its_lane_is_said_once(caplog):
    """A route the corridor fit cannot bring within full lock is warned about once per process, the rest at debug
    level: a town with lanes that narrow has hundreds of such turns."""
    import logging

    from lmmcodrive import pathfit
    from lmmcodrive.routing import _make_route

    config = ExperimentConfig()
    s = np.linspace(0.0, 6.0, 61)
    xy = np.column_stack((2.0 * np.cos(s / 2.0), 2.0 * np.sin(s / 2.0)))  # a 2 m radius: 0.5 > 0.285 1/m
    corridor = np.tile([-1.15, 1.15], (len(xy), 1))  # a 2 m car keeps 0.1 m to each edge: no room to widen it
    network = load_map()
    point = Router(network).project(np.zeros(2))
    tight = _make_route(xy, [point.segment], point, point, corridor)
    saved = list(pathfit._TOO_TIGHT)
    pathfit._TOO_TIGHT.clear()
    try:
        with caplog.at_level(logging.DEBUG, logger="lmmcodrive.pathfit"):
            routes = [pathfit.drivable_route(tight, config.routing, config.vehicle) for _ in range(3)]
    finally:
        pathfit._TOO_TIGHT[:] = saved
    assert np.abs(routes[0].curvature).max() > np.tan(config.vehicle.steer_max) / config.vehicle.wheelbase
    levels = [r.levelno for r in caplog.records if "tighter than full lock" in r.getMessage()]
    assert levels == [logging.WARNING, logging.DEBUG, logging.DEBUG]


@pytest.mark.parametrize("n", [7, 12, 40])
def test_corridor_fit_normal_equations_are_scipys_sparse_products(n, rng):
    """The corridor fit's banded ``J'J + w I`` (upper triangle, in its CSC pattern) and ``J' r`` are scipy's sparse
    products of the same Jacobian to the bit (the fit's QPs, and so every route, as they were with those)."""
    from scipy import sparse

    from lmmcodrive import pathfit

    p = np.cumsum(rng.uniform(0.5, 1.5, (n, 2)), axis=0)
    normal = rng.normal(size=(n, 2))
    kappa, band = pathfit._curvature_rows(p, normal)
    residual = rng.normal(size=n - 2)
    values, grad = pathfit._normal_equations(band, residual, n, 1e-4)
    rows, cols = np.repeat(np.arange(n - 2), 3), (np.arange(n - 2)[:, None] + np.arange(3)).ravel()
    J = sparse.csr_matrix((band.ravel(), (rows, cols)), shape=(n - 2, n))
    indptr, indices = pathfit._band_pattern(n)
    mine = sparse.csc_matrix((values, indices, indptr), shape=(n, n)).toarray()
    reference = sparse.triu(J.T @ J + 1e-4 * sparse.identity(n)).toarray()
    np.testing.assert_array_equal(mine, reference)
    np.testing.assert_array_equal(grad, J.T @ residual)
    assert len(kappa) == n - 2


def test_compiled_searches_are_networkx_step_for_step(rng):
    """``graphs.astar_path`` and ``graphs.dijkstra_from`` on random directed graphs with small integer weights
    (many equal-cost ties), hidden edges and heuristics that are not consistent (vertices expanded again): the
    same path as networkx's ``astar_path``, the same distances and last steps as its ``single_source_dijkstra``."""
    from lmmcodrive.graphs import astar_path, dijkstra_from

    for _ in range(300):
        n = int(rng.integers(2, 14))
        g = nx.gnp_random_graph(n, 0.35, seed=int(rng.integers(1 << 30)), directed=True)
        weights = {e: float(rng.integers(0, 4)) if rng.random() > 0.15 else None for e in g.edges}
        h = rng.integers(0, 6, n).astype(float)
        start, heads, w = [0], [], []
        for u in g.nodes:
            for v in g[u]:
                heads.append(v)
                w.append(np.nan if weights[u, v] is None else weights[u, v])
            start.append(len(heads))
        start, heads, w = np.array(start), np.array(heads, dtype=np.int64), np.array(w)
        a, b = (int(x) for x in rng.integers(0, n, 2))
        try:
            ref = nx.astar_path(g, a, b, heuristic=lambda u, _t, h=h: h[u], weight=lambda u, v, _d, w=weights: w[u, v])
        except nx.NetworkXNoPath:
            ref = []
        assert astar_path(start, heads, w, h, a, b).tolist() == ref
        reach, paths = nx.single_source_dijkstra(g, a, weight=lambda u, v, _d, w=weights: w[u, v])
        dist, pred = dijkstra_from(start, heads, w, a)
        assert {v: float(d) for v, d in reach.items()} == {v: dist[v] for v in range(n) if np.isfinite(dist[v])}
        assert all(pred[v] == paths[v][-2] for v in reach if v != a)


def test_router_searches_are_networkxs_on_the_maps(trips):
    """The router's compiled A* gives networkx's ``astar_path`` on its graph with the same weights (from a lane
    point, from a segment's start, with congestion), and ``distances_from`` what networkx's Dijkstra gives."""
    router = trips[0]
    network = router.network
    rng = np.random.default_rng(5)
    points = sample_lane_points(network, rng, 120, min_separation=1.0, kerb_only=False)
    segments = list(router.graph.nodes)
    for k, (a, b) in enumerate(zip(points[::2], points[1::2], strict=True)):
        congestion = {int(s): float(rng.uniform(0.0, 40.0)) for s in rng.choice(segments, 8)} if k % 2 else None
        for start in (a, None):
            weight = router._weight(start, b, congestion)
            try:
                ref = nx.astar_path(
                    router.graph, a.segment, b.segment, heuristic=router._heuristic(b.segment), weight=weight
                )
            except nx.NetworkXNoPath:
                ref = None
            try:
                mine = router._shortest(a.segment, b.segment, weight)
            except nx.NetworkXNoPath:
                mine = None
            assert mine == ref
    start, goals = points[0], points[1:]
    reach, paths = nx.single_source_dijkstra(router.graph, start.segment, weight=router._weight(start, None))
    expected = []
    for g in goals:  # distances_from's rule, on networkx's answers
        path = paths.get(g.segment)
        late = (
            path is not None
            and len(path) > 1
            and router.graph[path[-2]][path[-1]]["kind"] == "change"
            and g.s < (start.s if path[-2] == start.segment else 0.0) + router.lane_change_length
        )
        if g.segment == start.segment or late or (path is None and g.segment in router.graph):
            try:
                expected.append(router.segment_path(start, g)[1])
            except RouteError:
                expected.append(np.inf)
        else:
            expected.append(reach.get(g.segment, np.inf) - start.s + g.s)
    np.testing.assert_array_equal(router.distances_from(start, goals), np.array(expected))
