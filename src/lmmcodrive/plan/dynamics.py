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
    ``clip_inputs``, and the inputs actually applied.

    The same arithmetic as ``clip_inputs`` and ``step`` step by step (the results are bit-identical), with the
    box clip and the steering's sine and cosine taken for all steps at once: only the speed floor ``a >= -v/dt``
    depends on the state."""
    applied = np.clip(U, p.u_lower, p.u_upper)
    X = np.empty((*U.shape[:-2], U.shape[-2] + 1, 4))
    X[..., 0, :] = x0
    L, dt = p.wheelbase, p.dt
    sin_d, cos_d = np.sin(applied[..., 0]), np.cos(applied[..., 0])
    for t in range(U.shape[-2]):
        x, nxt = X[..., t, :], X[..., t + 1, :]
        v, theta = x[..., 3], x[..., 2]
        a = np.maximum(applied[..., t, 1], -np.maximum(v, 0.0) / dt)
        applied[..., t, 1] = a
        sd = sin_d[..., t]
        q = np.sqrt(np.maximum(L**2 - (dt * v * sd) ** 2, 1e-9))
        b = L + dt * v * cos_d[..., t] - q
        nxt[..., 0] = x[..., 0] + b * np.cos(theta)
        nxt[..., 1] = x[..., 1] + b * np.sin(theta)
        nxt[..., 2] = theta + np.arcsin(np.clip(dt * v * sd / L, -1.0, 1.0))
        nxt[..., 3] = v + dt * a
    return X, applied


def rollout(x0: np.ndarray, U: np.ndarray, p: VehicleParams) -> np.ndarray:
    """States ``X: (..., T+1, 4)`` of ``rollout_applied``."""
    return rollout_applied(x0, U, p)[0]
