"""Drivable reference paths: where a route turns tighter than the car can steer, fit it inside the lane corridor.

CARLA's towns have turns whose lane centrelines are tighter than the vehicle model's full-lock curvature
``tan(steer_max) / wheelbase`` (0.285 1/m for DESIGN's car; Town02's right turns reach 0.32 1/m, Town04's 0.32).
No car can follow such a reference, and tracking it drives the car off the lane. As in Apollo's reference-line
smoother and Autoware's path optimiser, the path is moved sideways within the lane instead: around every stretch
whose curvature exceeds ``target``, the lateral offsets ``d`` of the points along their normals solve

    min  sum_i kappa_i(d)^2 + lam * sum_i d_i^2     s.t.  corridor_i[0] + c <= d_i <= corridor_i[1] - c

a minimum-curvature path inside the corridor (the lane, or both lanes of a lane change) shrunk by ``c`` (half the
car's width plus a clearance). ``kappa_i`` is the discrete curvature of the offset polyline, linearised around the
current offsets (a few Gauss-Newton steps, each a box-constrained QP solved by OSQP, as Apollo's smoother does). The
offsets are zero at both ends of each stretch, so the rest of the route is unchanged; a route that the car can
already follow is returned as it is. Spreading a turn over more of the corridor lowers its peak curvature (the
heading change is fixed by the road); how far depends on the lane width, which is why this lives on the corridor and
needs no per-map setting."""

from __future__ import annotations

import logging

import numpy as np
from scipy import sparse

from lmmcodrive.config import RoutingConfig, VehicleConfig
from lmmcodrive.routing import Route, Router, _make_route, smooth_route

log = logging.getLogger(__name__)
_TOO_TIGHT: list[float] = []  # the first route left tighter than full lock in this process: its peak [1/m]

#: Metres added on each side of a stretch whose curvature is too high; the path is re-fitted over this span.
_SPAN = 25.0
_GAUSS_NEWTON_STEPS = 4
_OFFSET_WEIGHT = 1e-4


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _curvature_rows(p: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Discrete curvature ``(K-2,)`` [1/m] at the inner vertices of ``p: (K, 2)`` and its Jacobian with respect to
    offsets along ``normal: (K, 2)``, banded: ``(K-2, 3)``, row ``r``'s entries at columns ``r, r+1, r+2``
    (``kappa = cross(a, b) / h^3``, ``h`` the mean of the two piece lengths held fixed in the linearisation)."""
    a, b = p[1:-1] - p[:-2], p[2:] - p[1:-1]
    h = 0.5 * (np.linalg.norm(a, axis=1) + np.linalg.norm(b, axis=1))
    scale = 1.0 / np.maximum(h, 1e-6) ** 3
    kappa = _cross(a, b) * scale
    band = np.column_stack(
        (
            _cross(-normal[:-2], b),
            _cross(normal[1:-1], b) - _cross(a, normal[1:-1]),
            _cross(a, normal[2:]),
        )
    )
    return kappa, band * scale[:, None]


def _band_pattern(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``indptr, indices`` of the upper triangle of an ``n x n`` matrix with two superdiagonals, in CSC order
    (column ``j`` holds rows ``j-2, j-1, j``): the pattern of ``J'J`` for a banded ``J`` (``_curvature_rows``)."""
    indptr = np.concatenate(([0, 1], np.arange(3, 3 * n - 2, 3)))
    indices = np.concatenate(([0, 0, 1], (np.arange(n - 2)[:, None] + np.arange(3)).ravel()))
    return indptr, indices


def _normal_equations(band: np.ndarray, residual: np.ndarray, n: int, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """``J'J + weight I`` (its upper triangle's values in ``_band_pattern``'s order) and ``J' residual`` for the
    banded ``J: (n-2, 3)`` of ``_curvature_rows``. Each entry sums its products over the rows of ``J`` in
    ascending order and adds ``weight`` last, as scipy's sparse products do, so the values are theirs to the bit."""
    k = len(band)
    v0, v1, v2 = band[:, 0], band[:, 1], band[:, 2]
    diag = np.zeros(n)  # column i meets rows i-2 (through v2), i-1 (v1), i (v0)
    diag[2:] += v2 * v2
    diag[1 : k + 1] += v1 * v1
    diag[:k] += v0 * v0
    diag += weight
    sup1 = np.zeros(n - 1)  # (i, i+1): rows i-1, then i
    sup1[1:] += v1 * v2
    sup1[:k] += v0 * v1
    sup2 = v0 * v2  # (i, i+2): row i
    values = np.empty(3 * n - 3)
    values[0], values[1], values[2] = diag[0], sup1[0], diag[1]
    values[3::3], values[4::3], values[5::3] = sup2, sup1[1:], diag[2:]
    grad = np.zeros(n)
    grad[2:] += v2 * residual
    grad[1 : k + 1] += v1 * residual
    grad[:k] += v0 * residual
    return values, grad


def _stretches(too_tight: np.ndarray, s: np.ndarray, span: float) -> list[tuple[int, int]]:
    """Index ranges ``[lo, hi)`` covering every flagged point with ``span`` metres on either side, merged."""
    out: list[tuple[int, int]] = []
    for i in np.flatnonzero(too_tight):
        lo = int(np.searchsorted(s, s[i] - span))
        hi = int(np.searchsorted(s, s[i] + span, side="right"))
        if out and lo <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


def _fit_stretch(xy: np.ndarray, normal: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Offsets ``(K,)`` [m] along ``normal`` of the minimum-curvature path through ``xy: (K, 2)`` within
    ``[lo, hi]`` (end offsets zero). Each Gauss-Newton step sets up its QP afresh (a warm start from the last
    step's solution would change the offsets in their last digits, and with them whole episodes); the matrices are
    built from the Jacobian's band (``_normal_equations``, scipy's sparse products to the bit) and one OSQP
    object is set up again at each step."""
    import osqp  # 26 ms with the jinja2 it loads, paid only on a map with a turn tighter than the car steers

    n = len(xy)
    d = np.zeros(n)
    lo, hi = lo.copy(), hi.copy()
    lo[[0, 1, -2, -1]] = hi[[0, 1, -2, -1]] = 0.0  # heading and position kept where the stretch meets the route
    indptr, indices = _band_pattern(n)
    eye = sparse.identity(n, format="csc")
    solver = osqp.OSQP()
    for _ in range(_GAUSS_NEWTON_STEPS):
        kappa, band = _curvature_rows(xy + d[:, None] * normal, normal)
        # 0.5 x'Px + q'x is |kappa + J (x - d)|^2 / 2 up to a constant, plus the offsets' weight
        residual = kappa - (band[:, 0] * d[:-2] + band[:, 1] * d[1:-1] + band[:, 2] * d[2:])
        values, q = _normal_equations(band, residual, n, _OFFSET_WEIGHT)
        P = sparse.csc_matrix((values, indices, indptr), shape=(n, n))
        P.eliminate_zeros()  # as the sparse product leaves out a sum that is exactly zero
        solver.setup(P, q, eye, lo, hi, verbose=False, eps_abs=1e-7, eps_rel=1e-7, polishing=True, max_iter=20000)
        result = solver.solve(raise_error=False)
        if result.x is None or not np.isfinite(result.x).all():
            log.warning("corridor fit: OSQP returned no solution (%s); keeping the last offsets", result.info.status)
            break
        d = np.clip(result.x, lo, hi)
    return d


def fit_stretches(route: Route, target: float, clearance: float) -> list[tuple[slice, tuple[np.ndarray, ...]]]:
    """The stretches of ``route`` that ``fit_to_corridor`` re-fits: each as its points' slice and the inputs of its
    fit (points, normals, lower and upper offset bounds [m]); empty where the route is nowhere tighter than
    ``target``."""
    if len(route.xy) < 7 or np.abs(route.curvature).max() <= target:
        return []
    normal = route.normals()
    lo = np.minimum(route.corridor[:, 0] + clearance, 0.0)
    hi = np.maximum(route.corridor[:, 1] - clearance, 0.0)
    return [
        (slice(a, b), (route.xy[a:b], normal[a:b], lo[a:b], hi[a:b]))
        for a, b in _stretches(np.abs(route.curvature) > target, route.s, _SPAN)
        if b - a >= 7
    ]


def fit_to_corridor(route: Route, target: float, clearance: float) -> Route:
    """``route`` with every stretch whose |curvature| exceeds ``target`` [1/m] re-fitted inside its corridor.

    Args:
        route: a (smoothed) route with its corridor.
        target: the curvature to stay under [1/m], below the car's full-lock curvature to leave the tracking
            controller some steering.
        clearance: the path keeps this far [m] from the corridor edges (half the car's width plus a margin);
            where the corridor is narrower, the path stays where it is.
    """
    stretches = fit_stretches(route, target, clearance)
    if not stretches:
        return route
    offset = np.zeros(len(route.xy))
    for where, inputs in stretches:
        offset[where] = _fit_stretch(*inputs)
    xy = route.xy + offset[:, None] * route.normals()
    return _make_route(xy, route.segments, route.start, route.goal, route.corridor - offset[:, None])


def drivable_route(route: Route, routing: RoutingConfig, vehicle: VehicleConfig) -> Route:
    """A routed path as the planner tracks it: smoothed (``smooth_route``), then re-fitted where it is too tight
    for ``vehicle`` (``fit_to_corridor`` with ``routing.curvature_ratio`` of the full-lock curvature)."""
    smoothed = smooth_route(route, routing.smooth_window, routing.smooth_order)
    kappa_max = float(np.tan(vehicle.steer_max) / vehicle.wheelbase)
    clearance = 0.5 * vehicle.width + routing.edge_clearance
    fitted = fit_to_corridor(smoothed, routing.curvature_ratio * kappa_max, clearance)
    peak = float(np.abs(fitted.curvature).max())
    if peak > kappa_max:
        # said once per process at warning level: on a town with lanes this narrow it is true of most turns, and a
        # run routes hundreds of them (the towns benchmark printed 390 such lines for its narrow town)
        first = not _TOO_TIGHT
        if first:
            _TOO_TIGHT.append(peak)
        (log.warning if first else log.debug)(
            "a route stays tighter than full lock (%.3f > %.3f 1/m) after the corridor fit: its lane is too narrow%s",
            peak,
            kappa_max,
            " (said once; later routes like it are logged at debug level)" if first else "",
        )
    return fitted


def make_router(network, routing: RoutingConfig) -> Router:
    """The router of ``network`` with the routing section's spacing and lane-change settings."""
    return Router(
        network,
        spacing=routing.spacing,
        lane_change_length=routing.lane_change_length,
        lane_change_cost=routing.lane_change_cost,
    )
