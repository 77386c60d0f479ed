"""The collision constraint's geometry against the simulator's box check, and the grouping margin derived from it."""

from __future__ import annotations

import numpy as np

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.geometry import boxes_overlap
from lmmcodrive.plan.collision import EllipseModel, pair_values
from lmmcodrive.plan.grouping import ConditionalManhattan


def random_pairs(n: int, half_range: float, seed: int = 0):
    """Vehicle a at the origin heading east, b at a random pose: states ``(2, n, 4)`` (stopped)."""
    rng = np.random.default_rng(seed)
    X = np.zeros((2, n, 4))
    X[1, :, 0] = rng.uniform(-half_range, half_range, n)
    X[1, :, 1] = rng.uniform(-half_range, half_range, n)
    X[1, :, 2] = rng.uniform(-np.pi, np.pi, n)
    return X


def overlap(X: np.ndarray) -> np.ndarray:
    v = VehicleConfig()
    c = X[..., :2] + v.center_offset * np.stack((np.cos(X[..., 2]), np.sin(X[..., 2])), -1)
    return boxes_overlap(c[0], X[0, :, 2], c[1], X[1, :, 2], v.length, v.width)


def test_the_default_margin_keeps_the_boxes_apart():
    X = random_pairs(200_000, 7.0)
    lv = pair_values(X, np.array([[0, 1]]), EllipseModel())[0].min(-1)
    hit = overlap(X)
    eps = PlannerConfig().collision_margin
    assert not (hit & (lv >= eps)).any()  # l >= eps: the 4.8 x 2.0 m boxes never touch
    assert (hit & (lv >= 0.1)).any()  # DESIGN's eps = 0.1 lets corners touch (the reason for the default)


def test_the_default_grouping_margin_links_every_pair_whose_constraint_can_be_active():
    eps = PlannerConfig().collision_margin
    X = random_pairs(100_000, 12.0, seed=1)
    lv = pair_values(X, np.array([[0, 1]]), EllipseModel(eps=eps))[0].min(-1)
    rng = np.random.default_rng(2)
    turn = rng.uniform(-np.pi, np.pi, X.shape[1])  # rotate each pair: Manhattan distance depends on the frame
    c, s = np.cos(turn), np.sin(turn)
    xy = X[1, :, :2]
    rotated = np.stack((c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]), -1)
    near = lv < eps
    grouping = ConditionalManhattan()  # both stopped: the margin alone must link them
    linked = np.abs(rotated).sum(-1) < grouping.margin
    assert near.sum() > 1000 and linked[near].all()
    assert not (np.abs(rotated).sum(-1) < 8.55)[near].all()  # the ellipse length alone is not enough


def flip(x: np.ndarray) -> np.ndarray:
    """The state a reversing car is planned in: heading + pi, speed -v (``RefWindow.orient`` = -1)."""
    out = np.array(x, dtype=float)
    out[..., 2] += np.pi
    out[..., 3] *= -1.0
    return out


def test_a_reversing_cars_flipped_state_keeps_its_footprint_in_the_constraint():
    """A car planned in its flipped state with orientation -1 has the same constraint values and gradients as in
    its own state: the circles and the ellipse stay on its real footprint."""
    from lmmcodrive.plan.collision import ellipse_rows

    X = random_pairs(5000, 9.0, seed=3)
    X[0, :, 2] = np.random.default_rng(4).uniform(-np.pi, np.pi, X.shape[1])
    a, b = X[0], X[1]
    plain = ellipse_rows(a, b), ellipse_rows(b, a)
    flipped = ellipse_rows(flip(a), b, oa=-1.0), ellipse_rows(b, flip(a), ob=-1.0)
    for p, f in zip(plain, flipped, strict=True):
        for u, w in zip(p, f, strict=True):
            np.testing.assert_allclose(w, u, atol=1e-9)
    # without the orientation, the flipped state's footprint would be mirrored: 2.4 m behind the real one
    assert np.abs(ellipse_rows(flip(a), b)[0] - plain[0][0]).max() > 0.5
    pairs = np.array([[0, 1]])
    np.testing.assert_allclose(
        pair_values(np.stack((flip(a), b)), pairs, orient=np.array([-1.0, 1.0])),
        pair_values(X, pairs),
        atol=1e-9,
    )
