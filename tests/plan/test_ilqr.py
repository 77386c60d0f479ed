"""iLQR: the Riccati pass against a direct solve of the same QP; route tracking on a curved route."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.maps.network import LanePoint
from lmmcodrive.plan import ilqr
from lmmcodrive.plan.dynamics import VehicleParams, rollout
from lmmcodrive.plan.reference import make_window, nearest_on_window, speed_profile
from lmmcodrive.routing import _make_route

P = VehicleParams()


def _random_lq(rng, T=6, n=4, m=2):
    A = np.eye(n) + 0.1 * rng.normal(size=(T, n, n))
    B = 0.1 * rng.normal(size=(T, n, m))
    lx = rng.normal(size=(T + 1, n))
    M = rng.normal(size=(T + 1, n, n))
    lxx = M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(n)
    lu = rng.normal(size=(T, m))
    R = rng.normal(size=(T, m, m))
    luu = R @ np.swapaxes(R, 1, 2) + 0.5 * np.eye(m)
    return A, B, lx, lxx, lu, luu


def test_backward_pass_equals_kkt_solution(rng):
    """With dx_0 = 0, the LQR policy's inputs equal the minimiser of the quadratic model under linear dynamics."""
    T, n, m = 6, 4, 2
    A, B, lx, lxx, lu, luu = _random_lq(rng, T, n, m)
    K, k = ilqr.backward_pass(A[None], B[None], lx[None], lxx[None], lu[None], luu[None], np.zeros(1))
    dx, du = np.zeros(n), []
    for t in range(T):
        du.append(K[0, t] @ dx + k[0, t])
        dx = A[t] @ dx + B[t] @ du[-1]
    # KKT of: min sum_t lx'x + x'lxx x/2 + lu'u + u'luu u/2 (x_0 = 0), x_{t+1} = A x_t + B u_t
    nz = T * m + T * n  # u_0..u_{T-1}, x_1..x_T
    H = np.zeros((nz, nz))
    g = np.zeros(nz)
    for t in range(T):
        H[t * m : (t + 1) * m, t * m : (t + 1) * m] = luu[t]
        g[t * m : (t + 1) * m] = lu[t]
        o = T * m + t * n
        H[o : o + n, o : o + n] = lxx[t + 1]
        g[o : o + n] = lx[t + 1]
    E = np.zeros((T * n, nz))
    for t in range(T):
        r = t * n
        E[r : r + n, T * m + t * n : T * m + (t + 1) * n] = np.eye(n)
        E[r : r + n, t * m : (t + 1) * m] = -B[t]
        if t > 0:
            E[r : r + n, T * m + (t - 1) * n : T * m + t * n] = -A[t]
    kkt = np.block([[H, E.T], [E, np.zeros((T * n, T * n))]])
    sol = np.linalg.solve(kkt, np.concatenate([-g, np.zeros(T * n)]))
    assert np.allclose(np.concatenate(du), sol[: T * m], atol=1e-8)


def _curve():
    """A 60 m straight, a 90-degree left curve of radius 15 m, and a 60 m straight, at 1 m spacing."""
    s1 = np.column_stack((np.arange(-60.0, 0.0), np.zeros(60)))
    a = np.linspace(0, np.pi / 2, 24)
    arc = np.column_stack((15 * np.sin(a), 15 - 15 * np.cos(a)))
    s2 = np.column_stack((np.full(60, 15.0), 15.0 + np.arange(1.0, 61.0)))
    xy = np.concatenate([s1, arc, s2])
    p = LanePoint(0, 0.0, -60.0, 0.0, 0.0)
    return _make_route(xy, (0,), p, p)


def test_tracking_on_a_curve_reduces_error_and_respects_bounds():
    route = _curve()
    speeds = speed_profile(route, 10.0, 3.0, 2.0)
    # start 1.5 m left of the path, slow, heading slightly off
    x = np.array([[-50.0, 1.5, 0.1, 4.0]])
    U = np.zeros((1, 15, 2))
    progress, errors = 10, []
    for _ in range(12):
        win = make_window(route, speeds, progress, 5, 45)
        res = ilqr.solve(x, U, win, P)
        assert (res.U >= P.u_lower - 1e-12).all() and (res.U <= P.u_upper + 1e-12).all()
        assert np.allclose(res.X, rollout(x[0], res.U[0], P)[None])  # an exact rollout of the inputs
        assert res.cost_history[-1] <= res.cost_history[0] + 1e-9
        x = res.X[:, 10]
        U = np.concatenate([res.U[:, 10:], np.repeat(res.U[:, -1:], 10, axis=1)], axis=1)
        foot, _, _ = nearest_on_window(x[:, None, :2], win)
        errors.append(float(np.linalg.norm(x[0, :2] - foot[0, 0])))
        progress = int(np.argmin(np.linalg.norm(route.xy - x[0, :2], axis=1)))
    assert errors[0] < 1.5 and max(errors[3:]) < 0.3  # converges onto the path and stays there through the curve
    assert progress > 90  # it got through the curve
    assert 5.0 < x[0, 3] < 10.5


def test_more_iterations_never_cost_more():
    route = _curve()
    speeds = speed_profile(route, 10.0, 3.0, 2.0)
    win = make_window(route, speeds, 50, 5, 45)
    x = np.array([[-12.0, 0.8, 0.0, 8.0]])
    costs = [ilqr.solve(x, np.zeros((1, 15, 2)), win, P, s=ilqr.ILQRSettings(max_iter=n)).cost[0] for n in (1, 3, 10)]
    assert costs[0] >= costs[1] >= costs[2]


def test_speed_profile_slows_for_curves_and_stops_at_the_end():
    route = _curve()
    v = speed_profile(route, 10.0, 3.0, 2.0)
    assert v[-1] == 0.0 and v[0] == pytest.approx(10.0)
    assert v[70] == pytest.approx(np.sqrt(3.0 * 15.0), rel=0.1)  # in the curve: sqrt(a_lat R)
    assert np.all(np.diff(v**2) / np.diff(route.s) >= -2 * 2.0 - 1e-6)  # never brakes harder than a_dec


def test_heading_weight_is_a_wrapped_heading_error_with_consistent_gradient():
    route = _curve()
    win = make_window(route, speed_profile(route, 10.0, 3.0, 2.0), 50, 5, 45)
    x = np.array([[-12.0, 0.8, 0.3, 8.0]])
    U = np.random.default_rng(2).uniform(-0.2, 0.2, (1, 15, 2))
    X = rollout(x[0], U[0], P)[None]
    X[0, 3, 2] += 2 * np.pi  # the same heading, one turn on: wrapped, it costs the same
    w0, w = ilqr.TrackingWeights(), ilqr.TrackingWeights(q=(1.0, 1.0, 0.7, 0.1))
    J0, refs = ilqr.evaluate(X, U, win, w0)
    J, _ = ilqr.evaluate(X, U, win, w)
    err = (X[0, :, 2] - refs[1][0] + np.pi) % (2 * np.pi) - np.pi
    assert np.isclose(J[0] - J0[0], 0.7 * np.sum(err**2)) and np.abs(err).max() < 1.0
    lx, lxx, _, _ = ilqr.quadratise(X, U, refs, w)
    h = 1e-6
    for t in (0, 3, 15):  # d cost / d theta_t at fixed references
        Xp = X.copy()
        Xp[0, t, 2] += h
        fd = (0.7 * ((Xp[0, t, 2] - refs[1][0, t] + np.pi) % (2 * np.pi) - np.pi) ** 2 - 0.7 * err[t] ** 2) / h
        assert np.isclose(lx[0, t, 2], fd, atol=1e-4) and lxx[0, t, 2, 2] == 2 * 0.7
    res = ilqr.solve(x, np.zeros((1, 15, 2)), win, P, w)
    assert res.cost_history[-1] <= res.cost_history[0]
