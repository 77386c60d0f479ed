"""The two-circles-versus-ellipse collision constraint (DESIGN §10), vectorised, with analytic gradients.

For an ordered pair (a, b): two circles on vehicle a, centred ``d in circle_offsets`` [m] along its heading from its
state position (the rear axle), must stay outside an ellipse around vehicle b, aligned with theta_b, with
semi-axes ``(3 + 1.275, 1.1 + 1.275)`` [m]::

    l = || S R(theta_b) (c_a - m_b) || - 1  >=  eps,     S = diag(1 / 4.275, 1 / 2.375)

``R(theta)`` rotates world vectors into b's frame. The ellipse is centred on b's footprint centre
``m_b = p_b + center_offset * (cos theta_b, sin theta_b)`` (the footprint the circles of a cover too), not on b's
rear axle; with a semi-major axis of 3 m centred on the axle, b's front would stick out of its own ellipse.
Both orders (a, b) and (b, a) are constrained for every coupled pair.

A car that reverses is planned in its flipped state (heading + pi, speed -v; ``RefWindow.orient`` = -1), in which
the model drives it forwards; its offsets ``d`` and ``center_offset`` then change sign, so that the circles and
the ellipse stay on its real footprint (the ellipse itself is symmetric under a half turn).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmmcodrive.plan import kernels


@dataclass(frozen=True)
class EllipseModel:
    """Constraint geometry [m]: circle centres on the vehicle, ellipse semi-axes, ellipse centre offset, margin."""

    circle_offsets: tuple[float, float] = (2.68, -0.28)
    semi_axes: tuple[float, float] = (3.0 + 1.275, 1.1 + 1.275)
    center_offset: float = 1.2
    eps: float = 0.2  # DESIGN: 0.1, which lets the corners of 4.8 x 2.0 m boxes touch (docs/architecture.md)


def stand_off(model: EllipseModel = EllipseModel()) -> float:
    """How far behind a car's rear axle [m] another car's rear axle stands, in line with it and facing the same
    way, when the closer order of the pair is at ``l = eps``: the follower's front circle against the leader's
    ellipse, or the leader's rear circle against the follower's ellipse (6.61 m with the defaults)."""
    reach = (1.0 + model.eps) * model.semi_axes[0]
    front, rear = max(model.circle_offsets), min(model.circle_offsets)
    return max(front - model.center_offset + reach, model.center_offset - rear + reach)


def _flat(xa: np.ndarray, xb: np.ndarray):
    shape = np.broadcast_shapes(xa.shape, xb.shape)
    a = np.ascontiguousarray(np.broadcast_to(xa, shape), dtype=float).reshape(-1, 4)
    b = np.ascontiguousarray(np.broadcast_to(xb, shape), dtype=float).reshape(-1, 4)
    return a, b, shape[:-1]


def _orient(o, lead: tuple[int, ...]) -> np.ndarray:
    """Footprint orientations broadcast to the states' leading shape, flat (``None``: +1, no car reverses)."""
    if o is None:
        return np.ones(int(np.prod(lead, dtype=int)))
    return np.ascontiguousarray(np.broadcast_to(np.asarray(o, dtype=float), lead), dtype=float).reshape(-1)


def ellipse_value(xa: np.ndarray, xb: np.ndarray, model: EllipseModel = EllipseModel(), oa=None, ob=None) -> np.ndarray:
    """``l`` for every circle of a against b's ellipse: ``xa, xb: (..., 4)`` -> ``(..., 2)`` (one per circle).
    ``oa, ob``: footprint orientations broadcastable to ``...`` (+1 by default; -1 for a car reversing with its
    state flipped, ``RefWindow.orient``)."""
    a, b, lead = _flat(xa, xb)
    d, inv = np.asarray(model.circle_offsets, float), 1.0 / np.asarray(model.semi_axes, float)
    value = kernels.ellipse_rows(a, b, d, inv, model.center_offset, _orient(oa, lead), _orient(ob, lead), False)[0]
    return value.reshape(*lead, 2)


def ellipse_rows(xa: np.ndarray, xb: np.ndarray, model: EllipseModel = EllipseModel(), oa=None, ob=None):
    """Values and gradients of ``l`` (compiled, ``plan.kernels.ellipse_rows``); ``oa, ob`` as in ``ellipse_value``.

    Returns:
        ``l: (..., 2)``; ``dla: (..., 2, 4)`` and ``dlb: (..., 2, 4)``, the gradients with respect to the states
        of a and b (only position and heading entries are non-zero).
    """
    a, b, lead = _flat(xa, xb)
    d, inv = np.asarray(model.circle_offsets, float), 1.0 / np.asarray(model.semi_axes, float)
    value, dla, dlb = kernels.ellipse_rows(
        a, b, d, inv, model.center_offset, _orient(oa, lead), _orient(ob, lead), True
    )
    return value.reshape(*lead, 2), dla.reshape(*lead, 2, 4), dlb.reshape(*lead, 2, 4)


def pair_values(
    X: np.ndarray, pairs: np.ndarray, model: EllipseModel = EllipseModel(), orient: np.ndarray | None = None
) -> np.ndarray:
    """``l`` for both orders and both circles: ``X: (N, T+1, 4)``, ``pairs: (P, 2)`` -> ``(P, T+1, 4)``;
    ``orient: (N,)`` the footprint orientations (+1 by default)."""
    a, b = X[pairs[:, 0]], X[pairs[:, 1]]
    o = np.ones(len(X)) if orient is None else np.asarray(orient, dtype=float)
    oa, ob = o[pairs[:, 0], None], o[pairs[:, 1], None]
    return np.concatenate([ellipse_value(a, b, model, oa, ob), ellipse_value(b, a, model, ob, oa)], axis=-1)
