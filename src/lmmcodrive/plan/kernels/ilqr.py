"""The iterative LQR of ``plan.ilqr``, compiled whole: rollout, references, cost, linearisation, Riccati pass and
line search for a batch of independent vehicles in one call.

Each step of the numpy loop (``tests/plan/test_kernels.py`` keeps it as the reference) was a few array calls on
(N, T) arrays of a handful of vehicles; their overhead, not the arithmetic, set the time of an MPC round's
singletons."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT, wrap
from lmmcodrive.plan.kernels.lqr import backward_pass_arc
from lmmcodrive.plan.kernels.model import feedback_rollout, jacobian_into, rollout_applied
from lmmcodrive.plan.kernels.windows import nearest_on_polylines


@nb.njit(**JIT)
def tracking_costs(X, U, xy, yaw, v, steer, q, r):
    """Cost per candidate and vehicle ``(nA, N)`` of ``X: (nA, N, T+1, 4)``, ``U: (nA, N, T, 2)`` on windows
    ``xy: (N, W, 2)`` (``yaw, v: (N, W)``) with steering reference ``steer: (N, T)`` (``plan.ilqr.evaluate``), and
    the references at every state: ``foot (nA, N, T+1, 2)``, ``yaw``, ``v (nA, N, T+1)``."""
    nA, N, T1 = X.shape[0], X.shape[1], X.shape[2]
    points = X[..., :2].copy().reshape(nA * N * T1, 2)
    owner = (np.arange(nA * N * T1) // T1) % N
    f, fy, fv = nearest_on_polylines(points, owner, xy, yaw, v)
    foot, fyaw, fvel = f.reshape(nA, N, T1, 2), fy.reshape(nA, N, T1), fv.reshape(nA, N, T1)
    cost = np.zeros((nA, N))
    for a in range(nA):
        for n in range(N):
            pos, speed, heading, inputs = 0.0, 0.0, 0.0, 0.0
            for t in range(T1):
                ex, ey = X[a, n, t, 0] - foot[a, n, t, 0], X[a, n, t, 1] - foot[a, n, t, 1]
                pos += q[0] * (ex * ex + ey * ey)  # q[0] == q[1]: lateral distance squared
                speed += q[3] * (X[a, n, t, 3] - fvel[a, n, t]) ** 2
                heading += q[2] * wrap(X[a, n, t, 2] - fyaw[a, n, t]) ** 2
            for t in range(T1 - 1):
                inputs += r[0] * (U[a, n, t, 0] - steer[n, t]) ** 2 + r[1] * U[a, n, t, 1] ** 2
            cost[a, n] = pos + speed + heading + inputs
    return cost, foot, fyaw, fvel


@nb.njit(**JIT)
def ilqr_solve(x0, U0, xy, yaw, v, steer, q, r, dt, L, limits, max_iter, tol, alphas, mu0):
    """iLQR (``plan.ilqr.solve``) for vehicles ``x0: (N, 4)`` from inputs ``U0: (N, T, 2)`` on windows ``xy, yaw,
    v`` with steering reference ``steer: (N, T)``, weights ``q: (4,)``, ``r: (2,)``, input bounds ``limits =
    (steer_max, accel_min, accel_max)``. Every vehicle keeps its best step size if it lowers its cost; its
    regularisation falls tenfold after a success and rises tenfold after a failure; the batch stops when every
    vehicle's relative improvement is below ``tol`` (or its regularisation reached 1e4 after a failure), or after
    ``max_iter`` iterations. Returns ``X, U, K, k, cost (N,), iterations, cost history (iterations + 1,)``."""
    N, T = U0.shape[0], U0.shape[1]
    steer_max, accel_min, accel_max = limits[0], limits[1], limits[2]
    X, U = rollout_applied(x0, U0, dt, L, steer_max, accel_min, accel_max)
    c, foot, fyaw, fvel = tracking_costs(X.reshape(1, N, T + 1, 4), U.reshape(1, N, T, 2), xy, yaw, v, steer, q, r)
    J = c[0].copy()
    foot, fyaw, fvel = foot[0].copy(), fyaw[0].copy(), fvel[0].copy()
    mu = np.full(N, mu0)
    history = np.zeros(max_iter + 1)
    history[0] = J.sum()
    K = np.zeros((N, T, 2, 4))
    k = np.zeros((N, T, 2))
    A = np.empty((N, T, 4, 4))
    B = np.empty((N, T, 4, 2))
    lx = np.zeros((N, T + 1, 4))
    lxx = np.zeros((N, T + 1, 4, 4))
    lu = np.empty((N, T, 2))
    luu = np.zeros((N, T, 2, 2))
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        for n in range(N):
            for t in range(T):
                jacobian_into(X[n, t], U[n, t, 0], dt, L, A[n, t], B[n, t])
                lu[n, t, 0] = 2.0 * r[0] * (U[n, t, 0] - steer[n, t])
                lu[n, t, 1] = 2.0 * r[1] * U[n, t, 1]
                luu[n, t, 0, 0], luu[n, t, 1, 1] = 2.0 * r[0], 2.0 * r[1]
            for t in range(T + 1):
                nx, ny = -np.sin(fyaw[n, t]), np.cos(fyaw[n, t])
                lx[n, t, 0] = 2.0 * q[0] * (X[n, t, 0] - foot[n, t, 0])
                lx[n, t, 1] = 2.0 * q[0] * (X[n, t, 1] - foot[n, t, 1])
                lx[n, t, 2] = 2.0 * q[2] * wrap(X[n, t, 2] - fyaw[n, t])
                lx[n, t, 3] = 2.0 * q[3] * (X[n, t, 3] - fvel[n, t])
                lxx[n, t, 0, 0], lxx[n, t, 0, 1] = 2.0 * q[0] * nx * nx, 2.0 * q[0] * nx * ny
                lxx[n, t, 1, 0], lxx[n, t, 1, 1] = 2.0 * q[0] * ny * nx, 2.0 * q[0] * ny * ny
                lxx[n, t, 2, 2], lxx[n, t, 3, 3] = 2.0 * q[2], 2.0 * q[3]
        K, k = backward_pass_arc(A, B, lx, lxx, lu, luu, mu)
        Xn, Un = feedback_rollout(X, U, K, k, alphas, dt, L, steer_max, accel_min, accel_max)
        Jn, footn, fyawn, fveln = tracking_costs(Xn, Un, xy, yaw, v, steer, q, r)
        done = True
        for n in range(N):
            best = 0
            for a in range(1, alphas.shape[0]):
                if Jn[a, n] < Jn[best, n]:
                    best = a
            Jb = Jn[best, n]
            if Jb < J[n]:
                X[n], U[n] = Xn[best, n], Un[best, n]
                foot[n], fyaw[n], fvel[n] = footn[best, n], fyawn[best, n], fveln[best, n]
                rel = (J[n] - Jb) / max(J[n], 1e-9)
                J[n] = Jb
                mu[n] = max(mu[n] / 10.0, 1e-6)
                done = done and rel < tol
            else:
                mu[n] = mu[n] * 10.0
                done = done and mu[n] >= 1e4  # a failed step is final only once mu is large
        history[iterations] = J.sum()
        if done:
            break
    return X, U, K, k, J, iterations, history[: iterations + 1].copy()
