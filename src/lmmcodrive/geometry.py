"""Planar geometry on arrays: angles, polylines, headings and curvature.

Conventions: right-handed world frame, x east and y north [m]; yaw counter-clockwise from +x [rad].
Every function is pure and vectorised; shapes are stated in the docstrings.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.jit import JIT


def wrap_to_pi(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles [rad] into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def arc_length(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length [m] of a polyline ``xy: (K, 2)``; returns ``s: (K,)`` with ``s[0] = 0``."""
    if len(xy) == 0:
        return np.zeros(0)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate(([0.0], np.cumsum(step)))


def drop_duplicate_points(xy: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Remove consecutive points closer than ``tol`` [m]; ``xy: (K, 2) -> (K', 2)``."""
    if len(xy) < 2:
        return xy
    keep = np.concatenate(([True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > tol))
    return xy[keep]


def resample_polyline(xy: np.ndarray, spacing: float) -> np.ndarray:
    """Resample ``xy: (K, 2)`` at (nearly) uniform arc-length ``spacing`` [m], keeping both end points.

    The number of intervals is ``ceil(length / spacing)``, so the actual spacing is ``<= spacing``.
    """
    xy = drop_duplicate_points(np.asarray(xy, dtype=float))
    s = arc_length(xy)
    if len(xy) < 2 or s[-1] == 0.0:
        return xy.copy()
    n = max(1, int(np.ceil(s[-1] / spacing - 1e-9)))
    s_new = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack((np.interp(s_new, s, xy[:, 0]), np.interp(s_new, s, xy[:, 1])))


def polyline_heading(xy: np.ndarray) -> np.ndarray:
    """Heading [rad] of a polyline ``xy: (K, 2)`` at each vertex (central differences), ``(K,)``, unwrapped."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.gradient(xy, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def polyline_curvature(yaw: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Signed curvature [1/m] from unwrapped heading ``yaw: (K,)`` over arc length ``s: (K,)``; left is positive."""
    if len(yaw) < 3:
        return np.zeros(len(yaw))
    return np.gradient(yaw, s)


def heading_change_per_metre(yaw: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Absolute heading change per metre between consecutive vertices, ``(K-1,)`` [rad/m]."""
    ds = np.maximum(np.diff(s), 1e-9)
    return np.abs(wrap_to_pi(np.diff(yaw))) / ds


def box_corners(center: np.ndarray, yaw: np.ndarray, length: float, width: float) -> np.ndarray:
    """Corners ``(..., 4, 2)`` [m] of oriented rectangles with centres ``(..., 2)`` and headings ``(...,)``."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    dx = np.array([0.5, 0.5, -0.5, -0.5]) * length
    dy = np.array([0.5, -0.5, -0.5, 0.5]) * width
    return np.stack((center[..., :1] + c * dx - s * dy, center[..., 1:] + s * dx + c * dy), axis=-1)


def boxes_overlap(
    c1: np.ndarray, yaw1: np.ndarray, c2: np.ndarray, yaw2: np.ndarray, length: float, width: float
) -> np.ndarray:
    """Whether pairs of equal oriented rectangles overlap (separating-axis test), vectorised.

    Args:
        c1, c2: centres ``(P, 2)`` [m]; yaw1, yaw2: headings ``(P,)`` [rad]; length, width: rectangle size [m].

    Returns:
        ``(P,)`` bool; touching counts as overlapping.
    """
    d = np.asarray(c2, dtype=float) - np.asarray(c1, dtype=float)
    yaw1, yaw2 = np.asarray(yaw1, dtype=float), np.asarray(yaw2, dtype=float)
    # numpy's sine and cosine (the compiled test's libm ones may differ in the last bit), the test compiled: its
    # forty numpy calls cost 0.1-0.7 ms a call, and the back-off's sweeps make thousands a round in a jam
    return _separating_axes(
        d.reshape(-1, 2), np.cos(yaw1).reshape(-1), np.sin(yaw1).reshape(-1), np.cos(yaw2).reshape(-1),
        np.sin(yaw2).reshape(-1), 0.5 * length, 0.5 * width,
    )  # fmt: skip


@nb.njit(**JIT)
def _separating_axes(d, cos1, sin1, cos2, sin2, hl, hw):
    """``boxes_overlap``'s test, pair by pair: the numpy version's arithmetic in its order (each projection a sum of
    two products, ``np.sum`` over an axis of two)."""
    n = d.shape[0]
    out = np.ones(n, dtype=np.bool_)
    for p in range(n):
        u1x, u1y, u2x, u2y = cos1[p], sin1[p], cos2[p], sin2[p]
        v1x, v1y, v2x, v2y = -u1y, u1x, -u2y, u2x
        for k in range(4):
            if k == 0:
                ax, ay = u1x, u1y
            elif k == 1:
                ax, ay = v1x, v1y
            elif k == 2:
                ax, ay = u2x, u2y
            else:
                ax, ay = v2x, v2y
            r1 = hl * abs(u1x * ax + u1y * ay) + hw * abs(v1x * ax + v1y * ay)
            r2 = hl * abs(u2x * ax + u2y * ay) + hw * abs(v2x * ax + v2y * ay)
            if not abs(d[p, 0] * ax + d[p, 1] * ay) <= r1 + r2:
                out[p] = False
                break
    return out
