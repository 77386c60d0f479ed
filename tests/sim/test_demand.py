"""Demand: request points, waves, origin/destination rules, seeding."""

from __future__ import annotations

import numpy as np

from lmmcodrive.config import DemandConfig
from lmmcodrive.routing import Router
from lmmcodrive.sim.demand import generate_requests, point_distances, request_points


def test_request_points_are_kerbside_in_component_and_fixed(town):
    cfg = DemandConfig()
    a, b = request_points(town, cfg), request_points(town, cfg)
    assert len(a) == 40 and a == b
    assert all(p.segment in town.component and town.segments[p.segment].is_rightmost for p in a)
    assert all(not town.segments[p.segment].is_junction for p in a)


def test_waves_and_trip_rules(town):
    cfg = DemandConfig()
    router = Router(town)
    pts = request_points(town, cfg)
    dist = point_distances(router, pts)
    reqs = generate_requests(pts, dist, np.random.default_rng(3), cfg)
    times = np.array([r.time for r in reqs])
    assert (times == 0).sum() == cfg.initial_requests
    later = times[times > 0]
    assert np.all(np.isclose(later % cfg.wave_interval, 0)) and later.max() <= cfg.duration
    per_wave = np.bincount((later / cfg.wave_interval).astype(int))
    assert per_wave.max() <= cfg.wave_max
    for r in reqs:
        assert r.origin != r.destination and r.trip_distance >= cfg.min_trip
        assert r.trip_distance == router.distance(r.origin, r.destination)
    again = generate_requests(pts, dist, np.random.default_rng(3), cfg)
    other = generate_requests(pts, dist, np.random.default_rng(4), cfg)
    assert again == reqs and other != reqs


def test_distances_from_matches_pairwise(town):
    router = Router(town)
    pts = request_points(town, DemandConfig())[:8]
    d = point_distances(router, pts)
    for i, a in enumerate(pts):
        for j, b in enumerate(pts):
            assert d[i, j] == router.distance(a, b) if i != j else d[i, j] == 0.0
