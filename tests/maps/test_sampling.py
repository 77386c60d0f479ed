"""``sample_lane_points`` against the Python loop it replaced (kept here as the reference): the same points and the
random stream left where that loop left it, so everything an episode draws after its start positions is the
same."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.errors import MapError
from lmmcodrive.maps import load_map, sample_lane_points
from lmmcodrive.maps.network import _spans
from tests.support import shared_map


def sample_lane_points_loop(network, rng, n, *, min_separation=20.0, kerb_only=True, margin=5.0, max_tries=20_000):
    spans = _spans(network, margin, None)
    pool = [
        (network.segments[i], lo, width)
        for i, (lo, width) in spans.items()
        if not network.segments[i].is_junction and (network.segments[i].is_rightmost or not kerb_only)
    ]
    usable = np.array([width for _, _, width in pool])
    points, xy = [], np.empty((n, 2))
    for _ in range(max_tries):
        if len(points) == n:
            return points
        seg, lo, width = pool[rng.choice(len(pool), p=usable / usable.sum())]
        p = seg.point_at(lo + rng.uniform(0.0, width))
        k = len(points)
        if (np.hypot(p.x - xy[:k, 0], p.y - xy[:k, 1]) >= min_separation).all():
            xy[k] = p.x, p.y
            points.append(p)
    return points


@pytest.mark.parametrize("name", ["gridtown", "Town10HD"])
def test_points_and_the_random_stream_after_are_the_loops(name):
    network = load_map(name if name == "gridtown" else str(shared_map(name)))
    cases = [(10, 20.0, True), (60, 8.0, True), (150, 4.0, False), (400, 30.0, True)]  # the last does not fit
    for seed in range(3):
        for n, separation, kerb in cases:
            a, b = np.random.default_rng(seed), np.random.default_rng(seed)
            want = sample_lane_points_loop(network, a, n, min_separation=separation, kerb_only=kerb, max_tries=3000)
            got = sample_lane_points(
                network, b, n, min_separation=separation, kerb_only=kerb, max_tries=3000, partial=True
            )
            assert got == want
            assert np.array_equal(a.random(4), b.random(4))  # the stream goes on from the same place
    with pytest.raises(MapError, match="placed only"):
        sample_lane_points(network, np.random.default_rng(0), 400, min_separation=30.0, max_tries=3000)
