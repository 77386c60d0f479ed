"""Geometry helpers against hand-computed values."""

from __future__ import annotations

import numpy as np

from lmmcodrive.geometry import (
    arc_length,
    heading_change_per_metre,
    polyline_curvature,
    polyline_heading,
    resample_polyline,
    wrap_to_pi,
)


def test_wrap_to_pi():
    assert np.allclose(
        wrap_to_pi(np.array([0.0, np.pi + 0.1, -np.pi - 0.1, 4 * np.pi])), [0.0, -np.pi + 0.1, np.pi - 0.1, 0.0]
    )


def test_resample_keeps_ends_and_spacing():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.5]])
    out = resample_polyline(xy, 1.0)
    assert np.allclose(out[0], xy[0]) and np.allclose(out[-1], xy[-1])
    assert arc_length(out)[-1] <= 15.5 + 1e-9
    assert np.diff(arc_length(out)).max() <= 1.0 + 1e-9


def test_circle_heading_and_curvature():
    t = np.linspace(0, np.pi, 200)
    xy = 20.0 * np.column_stack((np.cos(t), np.sin(t)))  # counter-clockwise: curvature +1/20
    yaw = polyline_heading(xy)
    s = arc_length(xy)
    assert np.allclose(polyline_curvature(yaw, s)[5:-5], 1 / 20.0, rtol=1e-3)
    assert np.allclose(heading_change_per_metre(yaw, s)[2:-2], 1 / 20.0, rtol=1e-2)


def _boxes_overlap_numpy(c1, yaw1, c2, yaw2, length, width):
    """The numpy separating-axis test that ``geometry.boxes_overlap`` compiled (the reference)."""
    d = c2 - c1
    hl, hw = 0.5 * length, 0.5 * width
    u1 = np.stack((np.cos(yaw1), np.sin(yaw1)), -1)
    v1 = np.stack((-u1[:, 1], u1[:, 0]), -1)
    u2 = np.stack((np.cos(yaw2), np.sin(yaw2)), -1)
    v2 = np.stack((-u2[:, 1], u2[:, 0]), -1)
    overlap = np.ones(len(d), dtype=bool)
    for axis in (u1, v1, u2, v2):
        r1 = hl * np.abs(np.sum(u1 * axis, -1)) + hw * np.abs(np.sum(v1 * axis, -1))
        r2 = hl * np.abs(np.sum(u2 * axis, -1)) + hw * np.abs(np.sum(v2 * axis, -1))
        overlap &= np.abs(np.sum(d * axis, -1)) <= r1 + r2
    return overlap


def test_boxes_overlap_is_the_numpy_separating_axis_test_to_the_bit():
    from lmmcodrive.geometry import boxes_overlap

    rng = np.random.default_rng(11)
    for scale in (1.0, 3.0, 6.0):  # mostly overlapping, about half, mostly apart
        c1, c2 = rng.normal(0.0, scale, (5000, 2)), rng.normal(0.0, scale, (5000, 2))
        yaw1, yaw2 = rng.uniform(-4.0, 4.0, 5000), rng.uniform(-4.0, 4.0, 5000)
        got = boxes_overlap(c1, yaw1, c2, yaw2, 4.8, 2.0)
        assert np.array_equal(got, _boxes_overlap_numpy(c1, yaw1, c2, yaw2, 4.8, 2.0))
        assert 0 < got.sum() < len(got)
    # touching exactly (side by side 2 m apart, nose to tail 4.8 m apart) counts, a hair beyond does not
    c1 = np.zeros((4, 2))
    c2 = np.array([[0.0, 2.0], [4.8, 0.0], [0.0, 2.0 + 1e-9], [4.8 + 1e-9, 0.0]])
    assert boxes_overlap(c1, np.zeros(4), c2, np.zeros(4), 4.8, 2.0).tolist() == [True, True, False, False]
    assert boxes_overlap(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0), 4.8, 2.0).shape == (0,)
