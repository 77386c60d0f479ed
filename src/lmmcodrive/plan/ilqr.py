"""Batched iterative LQR for route tracking, one independent problem per vehicle.

Problem per vehicle (DESIGN §10 cost, no coupling)::

    min_U  sum_{t<T} [ e_t' Q e_t + u_t' R u_t ] + e_T' Q e_T,     e_t = x_t - x_ref,t
    s.t.   x_{t+1} = f(x_t, u_t),  u in [u_lower, u_upper]

with ``Q = diag(1, 1, 0, 0.1)``, ``R = diag(10, 0.1)``; ``x_ref,t`` is the nearest point of the vehicle's reference
window to ``x_t`` (position, the path's heading and the target speed). Because that point is the foot of the
perpendicular, the position error is lateral (so the two position weights must be equal); the Gauss-Newton model
uses the matching Hessian ``n n'`` (n = path normal) for the position block, so moving along the path is not
penalised in the quadratic model. The heading error is wrapped to [-pi, pi); DESIGN weights it 0.

Each iteration: linearise (``jacobians``), Riccati backward pass with Levenberg-Marquardt regularisation ``mu`` on
``Q_uu``, then a clipped nonlinear rollout ``u = clip(u_bar + K (x - x_bar) + alpha k)`` for every alpha in
``alphas``; each vehicle keeps its best alpha if it lowers its cost. Arrays: ``X: (N, T+1, 4)``, ``U: (N, T, 2)``,
``K: (N, T, 2, 4)``, ``k: (N, T, 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmmcodrive.geometry import wrap_to_pi
from lmmcodrive.plan import kernels
from lmmcodrive.plan.dynamics import VehicleParams
from lmmcodrive.plan.kernels import ilqr as ilqr_kernels
from lmmcodrive.plan.reference import RefWindow, nearest_on_window


@dataclass(frozen=True)
class TrackingWeights:
    """Cost weights: ``q = (p_x, p_y, theta, v)`` on the state error, ``r = (delta, a)`` on the input."""

    q: tuple[float, float, float, float] = (1.0, 1.0, 0.0, 0.1)
    r: tuple[float, float] = (10.0, 0.1)


@dataclass(frozen=True)
class ILQRSettings:
    """Solver settings: iteration cap, relative cost tolerance, line-search steps, initial regularisation."""

    max_iter: int = 10
    tol: float = 1e-3
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1)
    mu0: float = 1e-3


@dataclass(frozen=True)
class ILQRResult:
    """Solution of a batch: trajectories, last feedback gains, per-vehicle cost, iterations, cost history."""

    X: np.ndarray
    U: np.ndarray
    K: np.ndarray
    k: np.ndarray
    cost: np.ndarray
    iterations: int
    cost_history: np.ndarray


def evaluate(X: np.ndarray, U: np.ndarray, ref: RefWindow, w: TrackingWeights):
    """Cost per vehicle ``(..., N)`` of ``X: (..., N, T+1, 4)``, ``U: (..., N, T, 2)``, and the references used
    (``foot: (..., N, T+1, 2)``, ``yaw``, ``v_ref: (..., N, T+1)``)."""
    foot, yaw, v_ref = nearest_on_window(X[..., :2], ref)
    q, r = np.asarray(w.q), np.asarray(w.r)
    pos = q[0] * np.sum((X[..., :2] - foot) ** 2, axis=-1)  # q[0] == q[1]: lateral distance squared
    speed = q[3] * (X[..., 3] - v_ref) ** 2
    heading = q[2] * wrap_to_pi(X[..., 2] - yaw) ** 2
    inputs = np.sum(r * (U - input_reference(ref, U.shape[-2])) ** 2, axis=-1)
    return pos.sum(-1) + speed.sum(-1) + heading.sum(-1) + inputs.sum(-1), (foot, yaw, v_ref)


def tracking_cost(X: np.ndarray, U: np.ndarray, ref: RefWindow, w: TrackingWeights) -> np.ndarray:
    """Cost per vehicle ``(..., N)`` of trajectories ``X: (..., N, T+1, 4)``, ``U: (..., N, T, 2)``."""
    return evaluate(X, U, ref, w)[0]


def input_reference(ref: RefWindow, horizon: int) -> np.ndarray:
    """``u_ref: (N, T, 2)``: the window's steering reference (``RefWindow.steer``) and zero acceleration."""
    out = np.zeros((ref.yaw.shape[0], horizon, 2))
    out[..., 0] = ref.steer_reference(horizon)
    return out


def quadratise(X: np.ndarray, U: np.ndarray, refs, w: TrackingWeights, u_ref: np.ndarray | float = 0.0):
    """Gradient and Hessian of the stage costs at the references ``refs = (foot, yaw, v_ref)`` from ``evaluate``
    and the input reference ``u_ref: (N, T, 2)``: ``lx: (N, T+1, 4)``, ``lxx: (N, T+1, 4, 4)``, ``lu: (N, T, 2)``,
    ``luu: (N, T, 2, 2)``."""
    foot, yaw, v_ref = refs
    q, r = np.asarray(w.q), np.asarray(w.r)
    n = np.stack((-np.sin(yaw), np.cos(yaw)), axis=-1)  # path normal at the reference
    lx = np.zeros(X.shape)
    lx[..., :2] = 2.0 * q[0] * (X[..., :2] - foot)
    lx[..., 2] = 2.0 * q[2] * wrap_to_pi(X[..., 2] - yaw)
    lx[..., 3] = 2.0 * q[3] * (X[..., 3] - v_ref)
    lxx = np.zeros((*X.shape, 4))
    lxx[..., :2, :2] = 2.0 * q[0] * n[..., :, None] * n[..., None, :]
    lxx[..., 2, 2] = 2.0 * q[2]
    lxx[..., 3, 3] = 2.0 * q[3]
    lu = 2.0 * r * (U - u_ref)
    luu = np.zeros((*U.shape, 2))
    luu[..., 0, 0], luu[..., 1, 1] = 2.0 * r[0], 2.0 * r[1]
    return lx, lxx, lu, luu


def backward_pass(A, B, lx, lxx, lu, luu, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Riccati recursion; returns ``K: (N, T, 2, 4)`` and ``k: (N, T, 2)``. ``mu: (N,)`` regularises ``Q_uu``
    (compiled, ``plan.kernels.backward_pass``)."""
    c = np.ascontiguousarray
    return kernels.backward_pass(c(A), c(B), c(lx), c(lxx), c(lu), c(luu), np.asarray(mu, dtype=float))


@dataclass(frozen=True)
class RiccatiFactor:
    """The matrix part of an LQR backward pass (depends on the Hessians only): feedback gains ``K: (N, T, 2, 4)``,
    ``Q_uu^-1: (N, T, 2, 2)``, ``Q_xu: (N, T, 4, 2)`` and the model ``A: (N, T, 4, 4)``, ``B: (N, T, 4, 2)``."""

    K: np.ndarray
    inv_quu: np.ndarray
    qxu: np.ndarray
    A: np.ndarray
    B: np.ndarray


def riccati_factor(A, B, lxx, luu, mu: float = 0.0) -> RiccatiFactor:
    """Matrix recursion of the LQR pass for Hessians ``lxx: (N, T+1, 4, 4)``, ``luu: (N, T, 2, 2)`` (compiled,
    ``plan.kernels``); ``mu`` regularises ``Q_uu`` before it is inverted."""
    A, B = np.ascontiguousarray(A), np.ascontiguousarray(B)
    mu_n = np.full(A.shape[0], float(mu))
    K, inv_quu, qxu = kernels.riccati_factor(A, B, np.ascontiguousarray(lxx), np.ascontiguousarray(luu), mu_n)
    return RiccatiFactor(K, inv_quu, qxu, A, B)


def riccati_solve(factor: RiccatiFactor, lx: np.ndarray, lu: np.ndarray) -> np.ndarray:
    """Vector recursion: feed-forward terms ``k: (N, T, 2)`` for gradients ``lx: (N, T+1, 4)``, ``lu: (N, T, 2)``.
    Together with ``factor.K`` this is exactly ``backward_pass`` (with ``V_x = q_x + Q_xu k``)."""
    return kernels.riccati_solve(
        factor.A, factor.B, factor.inv_quu, factor.qxu, np.ascontiguousarray(lx), np.ascontiguousarray(lu)
    )


def feedback_rollout(X, U, K, k, alphas: np.ndarray, p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Clipped closed-loop rollouts for every step size: ``(nA, N, T+1, 4)`` and ``(nA, N, T, 2)`` (compiled)."""
    return kernels.feedback_rollout(
        np.ascontiguousarray(X, dtype=float),
        np.ascontiguousarray(U, dtype=float),
        np.ascontiguousarray(K),
        np.ascontiguousarray(k),
        np.asarray(alphas, dtype=float),
        p.dt,
        p.wheelbase,
        p.steer_max,
        p.accel_min,
        p.accel_max,
    )


def solve(
    x0: np.ndarray,
    U0: np.ndarray,
    ref: RefWindow,
    p: VehicleParams,
    w: TrackingWeights = TrackingWeights(),
    s: ILQRSettings = ILQRSettings(),
) -> ILQRResult:
    """iLQR for ``N`` independent vehicles from states ``x0: (N, 4)`` and initial inputs ``U0: (N, T, 2)``: the loop
    of the module docstring, compiled whole (``plan.kernels.ilqr.ilqr_solve``; this module's numpy pieces, looped
    the same way, are its reference in ``tests/plan/test_kernels.py``)."""
    c = np.ascontiguousarray
    X, U, K, k, J, iterations, history = ilqr_kernels.ilqr_solve(
        c(x0, dtype=float),
        c(U0, dtype=float),
        c(ref.xy, dtype=float),
        c(ref.yaw, dtype=float),
        c(ref.v, dtype=float),
        ref.steer_reference(np.shape(U0)[1]),
        np.asarray(w.q, dtype=float),
        np.asarray(w.r, dtype=float),
        p.dt,
        p.wheelbase,
        np.array([p.steer_max, p.accel_min, p.accel_max]),
        int(s.max_iter),
        float(s.tol),
        np.asarray(s.alphas, dtype=float),
        float(s.mu0),
    )
    return ILQRResult(X, U, K, k, J, int(iterations), history)
