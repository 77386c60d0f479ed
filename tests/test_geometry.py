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
