"""Oriented-box overlap against hand cases and against point sampling of the rectangles."""

from __future__ import annotations

import numpy as np
from matplotlib.path import Path

from lmmcodrive.geometry import box_corners, boxes_overlap

L, W = 4.8, 2.0


def one(c1, y1, c2, y2) -> bool:
    return bool(boxes_overlap(np.array([c1], float), np.array([y1]), np.array([c2], float), np.array([y2]), L, W)[0])


def test_hand_cases():
    assert one((0, 0), 0.0, (4.7, 0), 0.0)  # bumper to bumper, 0.1 m overlap
    assert not one((0, 0), 0.0, (4.9, 0), 0.0)
    assert not one((0, 0), 0.0, (0, 2.1), 0.0)  # side by side, 0.1 m apart
    assert one((0, 0), 0.0, (0, 1.9), 0.0)
    assert one((0, 0), 0.0, (3.3, 0), np.pi / 2)  # T-bone: the crossing car's side reaches x = 2.4
    assert not one((0, 0), 0.0, (3.5, 0), np.pi / 2)
    # rotated 45 degrees: separated along the diagonal although the bounding boxes overlap
    assert not one((0, 0), np.pi / 4, (3.2, -3.2), np.pi / 4)


def test_agrees_with_point_sampling(rng):
    n = 300
    c1, c2 = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    y1, y2 = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    got = boxes_overlap(c1, y1, c2, y2, L, W)
    k1, k2 = box_corners(c1, y1, L, W), box_corners(c2, y2, L, W)
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 40), np.linspace(-0.5, 0.5, 40)), -1).reshape(-1, 2)
    agree = 0
    for i in range(n):
        # points filling box 2, tested inside box 1 (slightly shrunk/grown to avoid boundary ties)
        pts = (
            c2[i]
            + grid[:, :1] * L * np.array([np.cos(y2[i]), np.sin(y2[i])])
            + grid[:, 1:] * W * np.array([-np.sin(y2[i]), np.cos(y2[i])])
        )
        hit = (
            Path(k1[i]).contains_points(pts).any()
            or Path(k2[i])
            .contains_points(
                c1[i]
                + grid[:, :1] * L * np.array([np.cos(y1[i]), np.sin(y1[i])])
                + grid[:, 1:] * W * np.array([-np.sin(y1[i]), np.cos(y1[i])])
            )
            .any()
        )
        agree += hit == got[i]
    assert agree >= n - 3  # sampling can miss a sliver overlap at a corner
    assert got.sum() > 30 and (~got).sum() > 30
