"""Centralized reference planner: the group's nonlinear problem solved jointly by IPOPT through CasADi.

Same model as the ADMM planner: exact-arc bicycle dynamics, input bounds, the two-circles-versus-ellipse constraints
for both orders of every pair of the group (written as ``||e||^2 >= (1 + eps)^2``, smooth and equivalent to ``l >=
eps``), and the tracking cost of DESIGN §10 with the reference at the nearest route point. That reference depends on
the solution, so it is fixed from the current iterate, the NLP is solved, the references are recomputed from the
solution, and this repeats ``ref_updates`` times (the fixed point is the problem the ADMM outer loop converges to).
The position error is measured along the path normal, as in the ADMM's Gauss-Newton model. The lateral offset from
the reference is bounded by the window's room (``RefWindow.room``, the lane corridor less half the car) as in the
ADMM's road rows, with the references fixed per update like the cost's. The ADMM's braking-tail rows
(``planner.tail_time``) are not part of this problem; comparisons of the two solvers (tests,
``benchmarks/planning.py``) run the ADMM without them."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from lmmcodrive.geometry import wrap_to_pi
from lmmcodrive.plan import ilqr
from lmmcodrive.plan.collision import EllipseModel
from lmmcodrive.plan.dynamics import VehicleParams, rollout_applied
from lmmcodrive.plan.reference import RefWindow, nearest_on_window, room_at


@dataclass(frozen=True)
class CentralizedResult:
    """IPOPT's solution: trajectories, final IPOPT status, total IPOPT iterations, cost, wall time [s], and the part
    of it spent inside IPOPT's solves (``solve_time``; the rest builds the CasADi problems and the references)."""

    X: np.ndarray
    U: np.ndarray
    status: str
    iterations: int
    cost: np.ndarray
    wall_time: float
    solve_time: float = float("nan")


def _dynamics(ca, x, u, p: VehicleParams):
    v, delta, theta = x[3], u[0], x[2]
    q = ca.sqrt(ca.fmax(p.wheelbase**2 - (p.dt * v * ca.sin(delta)) ** 2, 1e-9))
    b = p.wheelbase + p.dt * v * ca.cos(delta) - q
    return ca.vertcat(
        x[0] + b * ca.cos(theta),
        x[1] + b * ca.sin(theta),
        theta + ca.asin(p.dt * v * ca.sin(delta) / p.wheelbase),
        v + p.dt * u[1],
    )


def _ellipse_sq(ca, xa, xb, d: float, m: EllipseModel, ob: float = 1.0):
    """``||S R(theta_b)(c_a - m_b)||^2`` for the circle of a at offset ``d`` (already oriented: ``d`` times a's
    ``RefWindow.orient``); ``ob`` orients b's ellipse centre."""
    co = m.center_offset * ob
    cx = xa[0] + d * ca.cos(xa[2]) - xb[0] - co * ca.cos(xb[2])
    cy = xa[1] + d * ca.sin(xa[2]) - xb[1] - co * ca.sin(xb[2])
    lx = (ca.cos(xb[2]) * cx + ca.sin(xb[2]) * cy) / m.semi_axes[0]
    ly = (-ca.sin(xb[2]) * cx + ca.cos(xb[2]) * cy) / m.semi_axes[1]
    return lx**2 + ly**2


def solve(
    x0: np.ndarray,
    U0: np.ndarray,
    ref: RefWindow,
    p: VehicleParams,
    w: ilqr.TrackingWeights = ilqr.TrackingWeights(),
    model: EllipseModel = EllipseModel(),
    ref_updates: int = 3,
    max_iter: int = 500,
    road: bool = True,
    reverse_margin: float = 0.0,
) -> CentralizedResult:
    """Solve jointly for all vehicles of one group, starting from ``U0`` (warm start). With ``road``, each
    vehicle's lateral offset from its reference stays within the window's room (``ref.room``), as the ADMM's
    road rows keep it; a vehicle that starts farther out keeps its initial offset as its bound."""
    import casadi as ca

    t0 = time.perf_counter()
    n, T = U0.shape[:2]
    X, U = rollout_applied(x0, U0, p)
    status, iterations = "not_run", 0
    q, r = np.asarray(w.q), np.asarray(w.r)
    steer = ref.steer_reference(T)
    solving = 0.0
    for _ in range(ref_updates):
        foot, yaw, v_ref = nearest_on_window(X[..., :2], ref)
        normal0 = np.stack((-np.sin(yaw[:, 0]), np.cos(yaw[:, 0])), -1)
        start = np.sum(normal0 * (x0[:, :2] - foot[:, 0]), -1)  # each vehicle's offset at the start
        room = room_at(foot, ref)
        opti = ca.Opti()
        Xs = [opti.variable(4, T + 1) for _ in range(n)]
        Us = [opti.variable(2, T) for _ in range(n)]
        cost = 0
        for i in range(n):
            opti.subject_to(Xs[i][:, 0] == x0[i])
            for t in range(T):
                opti.subject_to(Xs[i][:, t + 1] == _dynamics(ca, Xs[i][:, t], Us[i][:, t], p))
            opti.subject_to(opti.bounded(p.u_lower[0], Us[i][0, :], p.u_upper[0]))
            opti.subject_to(opti.bounded(p.u_lower[1], Us[i][1, :], p.u_upper[1]))
            # no reversing in the model, as in the rollouts of the other planners (a reversing car's state is
            # flipped: RefWindow.orient)
            opti.subject_to(Xs[i][3, 1:] >= 0)
            for t in range(T + 1):
                nx, ny = -np.sin(yaw[i, t]), np.cos(yaw[i, t])
                lat = nx * (Xs[i][0, t] - foot[i, t, 0]) + ny * (Xs[i][1, t] - foot[i, t, 1])
                cost += q[0] * lat**2 + q[3] * (Xs[i][3, t] - v_ref[i, t]) ** 2
                if q[2] != 0.0:  # the path's heading, unwrapped next to the iterate's
                    psi = X[i, t, 2] + wrap_to_pi(yaw[i, t] - X[i, t, 2])
                    cost += q[2] * (Xs[i][2, t] - psi) ** 2
                if road and t > 0:
                    lo, hi = min(room[i, t, 0], start[i]), max(room[i, t, 1], start[i])
                    opti.subject_to(opti.bounded(lo, lat, hi))
                if t < T:
                    cost += r[0] * (Us[i][0, t] - steer[i, t]) ** 2 + r[1] * Us[i][1, t] ** 2
            opti.set_initial(Xs[i], X[i].T)
            opti.set_initial(Us[i], U[i].T)
        o, knot = np.asarray(ref.orient, dtype=float), np.asarray(ref.knot)
        for a in range(n):
            for b in range(a + 1, n):
                # a reversing car and the cars of its knot keep l >= reverse_margin, as in the ADMM (plan.admm)
                backing = knot[a] >= 0 and knot[a] == knot[b] and min(o[a], o[b]) < 0
                bound = (1.0 + (reverse_margin if backing else model.eps)) ** 2
                for t in range(1, T + 1):
                    for d in model.circle_offsets:
                        ab = _ellipse_sq(ca, Xs[a][:, t], Xs[b][:, t], d * o[a], model, o[b])
                        ba = _ellipse_sq(ca, Xs[b][:, t], Xs[a][:, t], d * o[b], model, o[a])
                        opti.subject_to(ab >= bound)
                        opti.subject_to(ba >= bound)
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": max_iter, "sb": "yes", "tol": 1e-6})
        t_solve = time.perf_counter()
        try:
            sol = opti.solve()
            stats = sol.stats()
            X = np.stack([np.asarray(sol.value(Xs[i])).reshape(4, T + 1).T for i in range(n)])
            U = np.stack([np.asarray(sol.value(Us[i])).reshape(2, T).T for i in range(n)])
        except RuntimeError:
            stats = opti.stats()
            X = np.stack([np.asarray(opti.debug.value(Xs[i])).reshape(4, T + 1).T for i in range(n)])
            U = np.stack([np.asarray(opti.debug.value(Us[i])).reshape(2, T).T for i in range(n)])
        # IPOPT's own wall time (CasADi's nlpsol statistic); the rest is building the problem and its functions
        solving += float(stats.get("t_wall_total", time.perf_counter() - t_solve))
        status = str(stats.get("return_status", "unknown"))
        iterations += int(stats.get("iter_count", 0))
    cost = ilqr.tracking_cost(X, U, ref, w)
    return CentralizedResult(X, U, status, iterations, cost, time.perf_counter() - t0, solving)
