"""The exact-arc bicycle model (``plan.dynamics``), compiled: one step, its Jacobians, and the clipped closed-loop
rollout of the line searches."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT, wrap


@nb.njit(**JIT)
def arc_terms(v, delta, dt, L):
    """``sin(delta), cos(delta), q, b`` of the exact-arc model (``plan.dynamics``) at speed ``v``."""
    sd, cd = np.sin(delta), np.cos(delta)
    q = np.sqrt(max(L * L - (dt * v * sd) ** 2, 1e-9))
    return sd, cd, q, L + dt * v * cd - q


@nb.njit(inline="always", **JIT)
def step_into(x, u0, u1, dt, L, out):
    v = x[3]
    sd, _, _, b = arc_terms(v, u0, dt, L)
    out[0] = x[0] + b * np.cos(x[2])
    out[1] = x[1] + b * np.sin(x[2])
    out[2] = x[2] + np.arcsin(min(max(dt * v * sd / L, -1.0), 1.0))
    out[3] = v + dt * u1


@nb.njit(**JIT)
def feedback_rollout(X, U, K, k, alphas, dt, L, steer_max, accel_min, accel_max):
    """Clipped closed-loop rollouts ``u = clip(U + K (x - X) + alpha k)`` for every step size: ``(nA, N, T+1, 4)``
    and ``(nA, N, T, 2)``; the clip keeps inputs in their bounds and ``a >= -v / dt`` (no reversing)."""
    nA = alphas.shape[0]
    N, T = U.shape[0], U.shape[1]
    Xn = np.empty((nA, N, T + 1, 4))
    Un = np.empty((nA, N, T, 2))
    dx = np.empty(4)
    for a in range(nA):
        al = alphas[a]
        for n in range(N):
            Xn[a, n, 0] = X[n, 0]
            for t in range(T):
                for i in range(4):
                    dx[i] = Xn[a, n, t, i] - X[n, t, i]
                dx[2] = wrap(dx[2])
                u0 = U[n, t, 0] + al * k[n, t, 0]
                u1 = U[n, t, 1] + al * k[n, t, 1]
                for m in range(4):
                    u0 += K[n, t, 0, m] * dx[m]
                    u1 += K[n, t, 1, m] * dx[m]
                u0 = min(max(u0, -steer_max), steer_max)
                u1 = min(max(u1, accel_min), accel_max)
                u1 = max(u1, -max(Xn[a, n, t, 3], 0.0) / dt)
                Un[a, n, t, 0], Un[a, n, t, 1] = u0, u1
                step_into(Xn[a, n, t], u0, u1, dt, L, Xn[a, n, t + 1])
    return Xn, Un


@nb.njit(inline="always", **JIT)
def jacobian_into(x, delta, dt, L, A, B):
    """``A = df/dx`` and ``B = df/du`` of the exact-arc model (``plan.dynamics.jacobians``) at one state."""
    jacobian_at(x[3], np.cos(x[2]), np.sin(x[2]), delta, dt, L, A, B)


@nb.njit(inline="always", **JIT)
def jacobian_at(v, ct, st, delta, dt, L, A, B):
    """``jacobian_into`` at speed ``v`` with the cosine and sine of the heading given (``ellipse.headings_cs``, which
    the pair rows take too): the same numbers."""
    sd, cd, q, b = arc_terms(v, delta, dt, L)
    db_dv = dt * cd + dt * dt * v * sd * sd / q
    db_dd = -dt * v * sd + dt * dt * v * v * sd * cd / q
    A[:, :] = 0.0
    for i in range(4):
        A[i, i] = 1.0
    A[0, 2] = -b * st
    A[1, 2] = b * ct
    A[0, 3] = db_dv * ct
    A[1, 3] = db_dv * st
    A[2, 3] = dt * sd / q
    B[:, :] = 0.0
    B[0, 0] = db_dd * ct
    B[1, 0] = db_dd * st
    B[2, 0] = dt * v * cd / q
    B[3, 1] = dt


@nb.njit(**JIT)
def rollout_applied(x0, U, dt, L, steer_max, accel_min, accel_max):
    """States ``X: (N, T+1, 4)`` from ``x0: (N, 4)`` under inputs ``U: (N, T, 2)`` clipped to their bounds and
    to ``a >= -v / dt`` (``plan.dynamics.rollout_applied``), and the inputs applied ``(N, T, 2)``."""
    N, T = U.shape[0], U.shape[1]
    X = np.empty((N, T + 1, 4))
    applied = np.empty((N, T, 2))
    for n in range(N):
        X[n, 0] = x0[n]
        for t in range(T):
            u0 = min(max(U[n, t, 0], -steer_max), steer_max)
            u1 = min(max(U[n, t, 1], accel_min), accel_max)
            u1 = max(u1, -max(X[n, t, 3], 0.0) / dt)
            applied[n, t, 0], applied[n, t, 1] = u0, u1
            step_into(X[n, t], u0, u1, dt, L, X[n, t + 1])
    return X, applied
