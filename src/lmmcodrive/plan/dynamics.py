"""Exact-arc kinematic bicycle model, vectorised over vehicles, with analytic Jacobians.

State ``x = (p_x [m], p_y [m], theta [rad], v [m/s])`` at the rear axle, input ``u = (delta [rad], a [m/s^2])``.
With wheelbase ``L`` and step ``dt``::

    b        = L + dt v cos(delta) - sqrt(L^2 - dt^2 v^2 sin^2(delta))
    p_x+     = p_x + b cos(theta)
    p_y+     = p_y + b sin(theta)
    theta+   = theta + asin(dt v sin(delta) / L)
    v+       = v + dt a

With ``delta = 0`` the car moves ``dt v`` straight ahead. Every function takes arrays of any leading shape
``(..., 4)`` and ``(..., 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmmcodrive.plan.kernels import model as model_kernels


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle and integration parameters.

    Attributes:
        dt: time step [s].
        wheelbase: L [m].
        steer_max: |delta| bound [rad].
        accel_min, accel_max: bounds of a [m/s^2].
    """

    dt: float = 0.1
    wheelbase: float = 2.4
    steer_max: float = 0.6
    accel_min: float = -5.0
    accel_max: float = 3.0

    @property
    def u_lower(self) -> np.ndarray:
        return np.array([-self.steer_max, self.accel_min])

    @property
    def u_upper(self) -> np.ndarray:
        return np.array([self.steer_max, self.accel_max])


def _terms(x: np.ndarray, u: np.ndarray, p: VehicleParams):
    v, delta = x[..., 3], u[..., 0]
    sd, cd = np.sin(delta), np.cos(delta)
    q = np.sqrt(np.maximum(p.wheelbase**2 - (p.dt * v * sd) ** 2, 1e-9))
    b = p.wheelbase + p.dt * v * cd - q
    return v, sd, cd, q, b


def step(x: np.ndarray, u: np.ndarray, p: VehicleParams) -> np.ndarray:
    """One step of the model: ``x: (..., 4)``, ``u: (..., 2)`` -> ``x+: (..., 4)``."""
    v, sd, _, _q, b = _terms(x, u, p)
    theta = x[..., 2]
    out = np.empty(np.broadcast_shapes(x.shape, (*u.shape[:-1], 4)))
    out[..., 0] = x[..., 0] + b * np.cos(theta)
    out[..., 1] = x[..., 1] + b * np.sin(theta)
    out[..., 2] = theta + np.arcsin(np.clip(p.dt * v * sd / p.wheelbase, -1.0, 1.0))
    out[..., 3] = v + p.dt * u[..., 1]
    return out


def jacobians(x: np.ndarray, u: np.ndarray, p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """``A = df/dx: (..., 4, 4)`` and ``B = df/du: (..., 4, 2)`` at ``(x, u)``."""
    v, sd, cd, q, b = _terms(x, u, p)
    dt = p.dt
    ct, st = np.cos(x[..., 2]), np.sin(x[..., 2])
    db_dv = dt * cd + dt**2 * v * sd**2 / q
    db_dd = -dt * v * sd + dt**2 * v**2 * sd * cd / q
    shape = x.shape[:-1]
    A = np.zeros((*shape, 4, 4))
    A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = A[..., 3, 3] = 1.0
    A[..., 0, 2] = -b * st
    A[..., 1, 2] = b * ct
    A[..., 0, 3] = db_dv * ct
    A[..., 1, 3] = db_dv * st
    A[..., 2, 3] = dt * sd / q
    B = np.zeros((*shape, 4, 2))
    B[..., 0, 0] = db_dd * ct
    B[..., 1, 0] = db_dd * st
    B[..., 2, 0] = dt * v * cd / q
    B[..., 3, 1] = dt
    return A, B


def clip_inputs(u: np.ndarray, x: np.ndarray, p: VehicleParams) -> np.ndarray:
    """Inputs ``u: (..., 2)`` clipped to their bounds and so that the speed of ``x: (..., 4)`` stays >= 0
    (vehicles brake to a stop; they never reverse): ``a >= -v / dt``."""
    u = np.clip(u, p.u_lower, p.u_upper)
    u[..., 1] = np.maximum(u[..., 1], -np.maximum(x[..., 3], 0.0) / p.dt)
    return u


def rollout_applied(x0: np.ndarray, U: np.ndarray, p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """States ``X: (..., T+1, 4)`` from ``x0: (..., 4)`` under inputs ``U: (..., T, 2)`` clipped by
    ``clip_inputs``, and the inputs actually applied: ``clip_inputs`` and ``step`` step by step, compiled
    (``plan.kernels.model.rollout_applied``; the numpy loop is the reference in ``tests/plan/test_kernels.py``)."""
    U = np.asarray(U, dtype=float)
    lead, T = U.shape[:-2], U.shape[-2]
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (*lead, 4)).reshape(-1, 4)
    X, applied = model_kernels.rollout_applied(
        np.ascontiguousarray(x0), np.ascontiguousarray(U.reshape(-1, T, 2)), p.dt, p.wheelbase, p.steer_max,
        p.accel_min, p.accel_max,
    )  # fmt: skip
    return X.reshape(*lead, T + 1, 4), applied.reshape(*lead, T, 2)


def rollout(x0: np.ndarray, U: np.ndarray, p: VehicleParams) -> np.ndarray:
    """States ``X: (..., T+1, 4)`` of ``rollout_applied``."""
    return rollout_applied(x0, U, p)[0]
