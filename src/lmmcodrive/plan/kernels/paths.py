"""Where the cars' path pieces meet (``plan.coupling.classify``), compiled: a fixed-radius neighbour search on a
uniform grid of cells, in one pass over the points.

``coupling.classify`` asked a k-d tree for every pair of path points within ``path_gap`` of each other and for the
path points near each car's rear axle, then folded the answers into ``(N, N)`` tables with ``numpy.minimum.at``:
about 0.7 ms a round at 10 CAVs, a seventh of a whole 10-CAV episode, most of it the calls' overhead. Both questions
are answered here at once: the points are bucketed into square cells no smaller than the search radius (so a point's
neighbours lie in its own cell and the eight around it), and the tables are filled as the pairs are found. A pair
counts at distance ``<=`` its radius, as the k-d tree's ``query_pairs`` and ``query_ball_point`` count it."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT, wrap


@nb.njit(**JIT)
def _cells(points, pos, radius):
    """Bucket ``points: (K, 2)`` into square cells of side at least ``radius`` over the box of ``points`` and
    ``pos``; the side grows with the box so that there are at most about ``4 K`` cells. Returns each point's cell,
    the cells' start offsets into ``order`` (points sorted by cell), the grid's origin, side and size."""
    K = points.shape[0]
    x0, x1 = points[0, 0], points[0, 0]
    y0, y1 = points[0, 1], points[0, 1]
    for k in range(K):
        if not (np.isfinite(points[k, 0]) and np.isfinite(points[k, 1])):
            raise ValueError("a path point is not finite")  # its cell would lie outside the grid
        x0, x1 = min(x0, points[k, 0]), max(x1, points[k, 0])
        y0, y1 = min(y0, points[k, 1]), max(y1, points[k, 1])
    for j in range(pos.shape[0]):
        if not (np.isfinite(pos[j, 0]) and np.isfinite(pos[j, 1])):
            raise ValueError("a car's position is not finite")
        x0, x1 = min(x0, pos[j, 0]), max(x1, pos[j, 0])
        y0, y1 = min(y0, pos[j, 1]), max(y1, pos[j, 1])
    side = max(radius, np.sqrt((x1 - x0) * (y1 - y0) / (4.0 * K)), 1e-9)
    nx, ny = int((x1 - x0) / side) + 1, int((y1 - y0) / side) + 1
    cell = np.empty(K, dtype=np.int64)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for k in range(K):
        cell[k] = int((points[k, 0] - x0) / side) * ny + int((points[k, 1] - y0) / side)
        start[cell[k] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    order = np.empty(K, dtype=np.int64)
    fill = start[:-1].copy()
    for k in range(K):
        order[fill[cell[k]]] = k
        fill[cell[k]] += 1
    return cell, start, order, x0, y0, side, nx, ny


@nb.njit(**JIT)
def _around(cx, cy, nx, ny):
    """The column and row ranges ``[x_lo, x_hi), [y_lo, y_hi)`` of cell ``(cx, cy)`` and its eight neighbours,
    kept inside the ``nx x ny`` grid."""
    return max(cx - 1, 0), min(cx + 2, nx), max(cy - 1, 0), min(cy + 2, ny)


@nb.njit(**JIT)
def path_contacts(points, owner, ahead, yaw, pos, heading, n, gap, lateral, max_heading, block_lateral):
    """The tables of ``coupling.classify`` from the path pieces (``coupling._path_pieces``: ``points: (K, 2)``,
    their ``owner`` in ``0..n-1``, arc position ``ahead`` [m] and reference heading ``yaw``) and the cars' rear axles
    ``pos: (n, 2)`` with headings ``heading: (n,)``:

    - ``conflict[i, j]``: the smallest ``ahead`` of i's points within ``gap`` of a point of j's (inf: none);
    - ``behind[i, j]``: the smallest ``ahead > 0`` of i's points within ``lateral`` of j's rear axle whose heading is
      within ``max_heading`` of j's (j on i's path ahead of it, heading along it; inf: not);
    - ``blocking[i, j]``: the ``ahead > 0`` of i's point nearest to j's rear axle among those within
      ``block_lateral`` of it whose heading is within ``max_heading`` of j's (j in i's way ahead, heading along its
      path, though off it by up to ``block_lateral``; inf: not)."""
    conflict = np.full((n, n), np.inf)
    behind = np.full((n, n), np.inf)
    blocking = np.full((n, n), np.inf)
    K = points.shape[0]
    if K == 0:
        return conflict, behind, blocking
    cell, start, order, x0, y0, side, nx, ny = _cells(points, pos, max(gap, lateral, block_lateral))
    g2, l2, b2 = gap * gap, lateral * lateral, block_lateral * block_lateral
    nearest = np.full((n, n), np.inf)
    for k in range(K):
        x_lo, x_hi, y_lo, y_hi = _around(cell[k] // ny, cell[k] % ny, nx, ny)
        a = owner[k]
        for ix in range(x_lo, x_hi):
            for iy in range(y_lo, y_hi):
                c = ix * ny + iy
                for q in range(start[c], start[c + 1]):
                    m = order[q]
                    b = owner[m]
                    if m <= k or b == a:
                        continue
                    dx, dy = points[m, 0] - points[k, 0], points[m, 1] - points[k, 1]
                    if dx * dx + dy * dy <= g2:
                        conflict[a, b] = min(conflict[a, b], ahead[k])
                        conflict[b, a] = min(conflict[b, a], ahead[m])
    for j in range(n):
        x_lo, x_hi, y_lo, y_hi = _around(int((pos[j, 0] - x0) / side), int((pos[j, 1] - y0) / side), nx, ny)
        for ix in range(x_lo, x_hi):
            for iy in range(y_lo, y_hi):
                c = ix * ny + iy
                for q in range(start[c], start[c + 1]):
                    m = order[q]
                    i = owner[m]
                    if i == j or not ahead[m] > 0.0:
                        continue
                    dx, dy = points[m, 0] - pos[j, 0], points[m, 1] - pos[j, 1]
                    d2 = dx * dx + dy * dy
                    if (d2 > b2 and d2 > l2) or not abs(wrap(heading[j] - yaw[m])) < max_heading:
                        continue
                    if d2 <= l2:
                        behind[i, j] = min(behind[i, j], ahead[m])
                    if d2 <= b2 and (d2 < nearest[i, j] or (d2 == nearest[i, j] and ahead[m] < blocking[i, j])):
                        nearest[i, j], blocking[i, j] = d2, ahead[m]
    return conflict, behind, blocking


@nb.njit(**JIT)
def path_pieces(xy, yaw, x0, axis, heading, horizon, accel, tail_time, tail_decel, front, rear):
    """Each car's path piece (``coupling._path_pieces``) from its reference window ``xy: (N, W, 2)``, ``yaw: (N,
    W)``, its state ``x0: (N, 4)`` and its footprint's axis ``axis: (N, 2)`` and heading ``heading: (N,)``: the
    rear, centre and front of its footprint axis now, then its window's points from ``rear`` behind its rear axle
    (the window's point nearest to it) to its reach ahead (``horizon`` [s] at ``accel`` from its speed plus
    ``front``, plus a braking tail of ``tail_time`` [s] at ``tail_decel``). Returns the points ``(K, 2)``, their
    owner, arc position ahead of the rear axle [m] (0 for the footprint's), heading, and where each window ends
    ``(N,)``: the arithmetic of the numpy version, in its order."""
    n, w = yaw.shape
    s_rel = np.empty((n, w))
    reach = np.empty(n)
    count = 3 * n
    for a in range(n):
        s_rel[a, 0] = 0.0
        for k in range(1, w):
            dx, dy = xy[a, k, 0] - xy[a, k - 1, 0], xy[a, k, 1] - xy[a, k - 1, 1]
            s_rel[a, k] = s_rel[a, k - 1] + np.sqrt(dx * dx + dy * dy)
        near, best = 0, np.inf
        for k in range(w):
            dx, dy = xy[a, k, 0] - x0[a, 0], xy[a, k, 1] - x0[a, 1]
            if dx * dx + dy * dy < best:
                near, best = k, dx * dx + dy * dy
        s_near = s_rel[a, near]
        for k in range(w):
            s_rel[a, k] -= s_near
        v = abs(x0[a, 3])
        reach[a] = v * horizon + 0.5 * accel * horizon * horizon + front
        if tail_time > 0:
            v_end = v + accel * horizon
            reach[a] += min(v_end * tail_time, v_end**2 / (2.0 * tail_decel))
        for k in range(w):
            if s_rel[a, k] >= -rear and s_rel[a, k] <= reach[a]:
                count += 1
    points = np.empty((count, 2))
    owner = np.empty(count, dtype=np.int64)
    ahead = np.zeros(count)
    headings = np.empty(count)
    offsets = (-rear, 0.5 * (front - rear), front)
    for a in range(n):
        for m in range(3):
            q = 3 * a + m
            points[q, 0] = x0[a, 0] + offsets[m] * axis[a, 0]
            points[q, 1] = x0[a, 1] + offsets[m] * axis[a, 1]
            owner[q], headings[q] = a, heading[a]
    q = 3 * n
    for a in range(n):
        for k in range(w):
            if s_rel[a, k] >= -rear and s_rel[a, k] <= reach[a]:
                points[q, 0], points[q, 1] = xy[a, k, 0], xy[a, k, 1]
                owner[q], ahead[q], headings[q] = a, s_rel[a, k], yaw[a, k]
                q += 1
    return points, owner, ahead, headings, s_rel[:, w - 1].copy()
