"""The exact-arc kinematic bicycle: invariants and analytic Jacobians against finite differences."""

from __future__ import annotations

import numpy as np

from lmmcodrive.plan.dynamics import VehicleParams, jacobians, rollout, step

P = VehicleParams()


def test_zero_steering_drives_straight():
    x = np.array([[1.0, 2.0, 0.3, 8.0]])
    nxt = step(x, np.array([[0.0, 0.0]]), P)
    assert np.allclose(nxt[0, :2] - x[0, :2], 0.8 * np.array([np.cos(0.3), np.sin(0.3)]))
    assert nxt[0, 2] == x[0, 2] and nxt[0, 3] == 8.0


def test_speed_integrates_acceleration():
    X = rollout(np.array([0.0, 0.0, 0.0, 2.0]), np.tile([0.1, 1.5], (20, 1)), P)
    assert np.allclose(X[:, 3], 2.0 + 0.15 * np.arange(21))


def test_left_steering_turns_left_at_the_kinematic_rate():
    x = np.array([0.0, 0.0, 0.0, 5.0])
    delta = 0.2
    nxt = step(x, np.array([delta, 0.0]), P)
    assert nxt[2] > 0 and nxt[1] >= 0
    assert np.isclose(nxt[2], np.arcsin(0.1 * 5.0 * np.sin(delta) / 2.4))


def test_rollout_clips_inputs_to_bounds():
    X = rollout(np.zeros(4), np.tile([2.0, 10.0], (5, 1)), P)
    assert np.allclose(np.diff(X[:, 3]), 0.1 * 3.0)
    assert np.allclose(X, rollout(np.zeros(4), np.tile([0.6, 3.0], (5, 1)), P))


def test_jacobians_match_finite_differences(rng):
    x = np.column_stack((rng.uniform(-50, 50, (64, 2)), rng.uniform(-np.pi, np.pi, 64), rng.uniform(0, 15, 64)))
    u = np.column_stack((rng.uniform(-0.6, 0.6, 64), rng.uniform(-5, 3, 64)))
    A, B = jacobians(x, u, P)
    h = 1e-6
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        fd = (step(x + e, u, P) - step(x - e, u, P)) / (2 * h)
        assert np.allclose(A[:, :, j], fd, atol=1e-6)
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (step(x, u + e, P) - step(x, u - e, P)) / (2 * h)
        assert np.allclose(B[:, :, j], fd, atol=1e-6)
