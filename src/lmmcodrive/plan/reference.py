"""Tracking references for the planners: speed profiles along routes and local reference windows.

Each vehicle follows a ``Route`` (1 m polyline). The planner's reference at a predicted state is the nearest point
of the route to it, as in DESIGN §10, but searched only in a window of the route around the vehicle's progress
(``back`` points behind, ``size`` points in all). A whole-route KD-tree would snap to another part of the same
route wherever it passes nearby, e.g. the opposite lane 3.5 m away after a loop around a block. Inside the window
the nearest point is the foot of the perpendicular on the polyline, so the along-track error is zero and the
position cost measures the lateral deviation only.

Shapes: ``N`` vehicles, window of ``W`` points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmmcodrive.plan import kernels
from lmmcodrive.routing import Route


def speed_profile(route: Route, v_max: float, a_lat: float, a_dec: float, v_end: float = 0.0) -> np.ndarray:
    """Target speed ``(M,)`` [m/s] along ``route``: at most ``v_max``, lateral acceleration at most ``a_lat``
    [m/s^2] in curves, braking at ``a_dec`` [m/s^2] into slower points and into ``v_end`` at the end."""
    kappa = np.abs(route.curvature)
    v = np.minimum(v_max, np.sqrt(a_lat / np.maximum(kappa, 1e-6)))
    v[-1] = min(v[-1], v_end)
    ds = np.diff(route.s)
    for i in range(len(v) - 2, -1, -1):  # backward pass: be able to brake to the next point's target
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2.0 * a_dec * ds[i]))
    return v


@dataclass(frozen=True)
class RefWindow:
    """Reference windows of ``N`` vehicles: ``xy: (N, W, 2)`` [m], ``yaw: (N, W)`` [rad], ``v: (N, W)`` [m/s]."""

    xy: np.ndarray
    yaw: np.ndarray
    v: np.ndarray

    def take(self, index: np.ndarray) -> RefWindow:
        """The windows of the vehicles at ``index`` (an int array)."""
        return RefWindow(self.xy[index], self.yaw[index], self.v[index])


def make_window(route: Route, speeds: np.ndarray, progress: int, back: int, size: int) -> RefWindow:
    """Window of ``size`` route points starting ``back`` points behind index ``progress`` (padded at the ends:
    beyond the route's end the last point repeats with target speed 0). Returns a batch of one."""
    idx = np.clip(np.arange(progress - back, progress - back + size), 0, len(route.xy) - 1)
    v = speeds[idx].copy()
    v[np.arange(progress - back, progress - back + size) >= len(route.xy)] = 0.0
    return RefWindow(route.xy[idx][None], route.yaw[idx][None], v[None])


def stack_windows(windows: list[RefWindow]) -> RefWindow:
    """Concatenate windows of equal size into one batch."""
    return RefWindow(
        np.concatenate([w.xy for w in windows]),
        np.concatenate([w.yaw for w in windows]),
        np.concatenate([w.v for w in windows]),
    )


def nearest_on_window(points: np.ndarray, ref: RefWindow) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Foot of the perpendicular from each point onto its vehicle's window polyline.

    Args:
        points: ``(..., N, P, 2)`` positions [m] (``...`` batches candidate trajectories).
        ref: windows of the ``N`` vehicles.

    Returns:
        ``foot: (..., N, P, 2)`` [m], ``yaw: (..., N, P)`` [rad] and ``v: (..., N, P)`` [m/s] of the reference there.
    """
    lead = points.shape[:-1]
    n = ref.xy.shape[0]
    owner = np.broadcast_to(np.arange(n)[:, None], (*lead[:-2], n, lead[-1])).reshape(-1)
    flat = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
    foot, yaw, v = kernels.nearest_on_polylines(flat, owner, ref.xy, ref.yaw, ref.v)
    foot, yaw, v = foot.reshape(*lead, 2), yaw.reshape(lead), v.reshape(lead)
    return foot, yaw, v
