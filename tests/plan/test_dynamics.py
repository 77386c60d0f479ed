"""The exact-arc kinematic bicycle: invariants and analytic Jacobians against finite differences."""

from __future__ import annotations

import numpy as np

from lmmcodrive.plan.dynamics import VehicleParams, clip_inputs, jacobians, rollout, rollout_applied, step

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


def test_rollout_is_clip_then_step_at_every_step():
    """The vectorised rollout is exactly ``clip_inputs`` then ``step``, one step at a time: inputs beyond their
    bounds, hard braking that would reverse, and a batch of several leading dimensions."""
    rng = np.random.default_rng(3)
    x0 = np.concatenate([rng.normal(0, 50, (2, 5, 2)), rng.uniform(-3, 3, (2, 5, 1)), rng.uniform(0, 6, (2, 5, 1))], -1)
    U = rng.normal(0, 1, (2, 5, 15, 2)) * [0.8, 8.0]
    U[0, :, :, 1] = -8.0  # full braking: these cars stop within the horizon
    X, applied = rollout_applied(x0, U, P)
    x = x0
    for t in range(U.shape[-2]):
        u = clip_inputs(U[..., t, :], x, P)
        assert np.array_equal(applied[..., t, :], u)
        x = step(x, u, P)
        assert np.array_equal(X[..., t + 1, :], x)
    assert (X[..., 3] >= 0).all()
    assert (applied[..., 1] > np.clip(U[..., 1], P.accel_min, P.accel_max)).any()  # the speed floor acted
