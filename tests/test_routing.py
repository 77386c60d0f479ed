"""Routing on the built-in town and on CARLA's Town10HD and Town01: 200 random trips each."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from lmmcodrive.errors import RouteError
from lmmcodrive.geometry import heading_change_per_metre
from lmmcodrive.maps import LanePoint, load_map, sample_lane_points
from lmmcodrive.routing import ReferencePath, Router, smooth_route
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


def test_routes_stay_on_lane_centrelines(trips):
    router, _, routes = trips
    segs = router.network.segments
    for r in routes:
        dist, idx = router._proj_tree.query(r.xy)
        half_width = np.array([0.5 * segs[int(router._proj_seg[k])].width.min() for k in idx])
        assert (dist <= half_width).all()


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
    for r, (a, b) in zip(routes, pairs, strict=True):
        if a.segment == b.segment and b.s >= a.s:
            expected = b.s - a.s
        elif a.segment != b.segment:
            expected = nx.dijkstra_path_length(router.graph, a.segment, b.segment) - a.s + b.s
        else:
            expected = (
                min(
                    router.graph[a.segment][c]["weight"] + nx.dijkstra_path_length(router.graph, c, a.segment)
                    for c in router.graph.successors(a.segment)
                )
                - a.s
                + b.s
            )
        assert router.distance(a, b) == pytest.approx(expected, abs=1e-6)
        assert r.length == pytest.approx(expected, abs=0.05 + 0.002 * expected)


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


def test_outside_component_is_a_route_error(town10hd):
    router = Router(town10hd)
    outside = next(i for i in range(len(town10hd.segments)) if i not in town10hd.component)
    inside = next(iter(town10hd.component))
    with pytest.raises(RouteError, match="outside"):
        router.route(town10hd.segments[outside].point_at(1.0), town10hd.segments[inside].point_at(1.0))
