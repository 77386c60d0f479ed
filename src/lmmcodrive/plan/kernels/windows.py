"""Geometry on the reference windows (``plan.reference``), compiled: the nearest point of a polyline, where a car
will be along its route, and the braking tails past the horizon."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT


@nb.njit(**JIT)
def steer_positions(s_route, speeds, s0, v0, horizon, dt, accel_max):
    """Arc lengths ``(horizon,)`` [m] along a route (``s_route``, target speeds ``speeds`` at its points) at which a
    car starting at ``s0`` with speed ``v0`` is at each step, accelerating at ``accel_max`` at most towards the
    speed profile (at least 0.5 m/s): the loop of ``plan.reference.steer_along``, with numpy's interpolation
    rule, so the positions are the same to the bit."""
    s = np.empty(horizon)
    here, v = s0, v0
    for t in range(horizon):
        s[t] = here
        limit = np.interp(here, s_route, speeds)
        v = min(max(v, 0.0) + accel_max * dt, max(limit, 0.5))
        here += v * dt
    return s


@nb.njit(inline="always", **JIT)
def nearest_piece(px, py, xy):
    """The piece ``lo`` of polyline ``xy: (W, 2)`` nearest to ``(px, py)`` among the two meeting at the nearest
    vertex, the fraction ``t`` along it and the foot ``(fx, fy)``; the earlier piece wins ties."""
    W = xy.shape[0]
    best, bi = np.inf, 0
    for w in range(W):
        d = (px - xy[w, 0]) ** 2 + (py - xy[w, 1]) ** 2
        if d < best:
            best, bi = d, w
    return _piece_at(px, py, xy, bi)


@nb.njit(inline="always", **JIT)
def _piece_at(px, py, xy, bi):
    """``nearest_piece``'s answer once its nearest vertex ``bi`` is known: the nearer of the two pieces meeting
    there (the earlier on a tie), the fraction along it and the foot."""
    W = xy.shape[0]
    bd, blo, bt, bx_, by_ = np.inf, 0, 0.0, 0.0, 0.0
    for lo in (max(bi - 1, 0), bi):
        hi = min(lo + 1, W - 1)
        ax, ay = xy[lo, 0], xy[lo, 1]
        bx, by = xy[hi, 0] - ax, xy[hi, 1] - ay
        t = ((px - ax) * bx + (py - ay) * by) / max(bx * bx + by * by, 1e-12)
        t = min(max(t, 0.0), 1.0)
        fx, fy = ax + t * bx, ay + t * by
        d = (px - fx) ** 2 + (py - fy) ** 2
        if d < bd:
            bd, blo, bt, bx_, by_ = d, lo, t, fx, fy
    return blo, bt, bx_, by_


#: Vertices per box of ``vertex_boxes``.
BOX = 8


@nb.njit(**JIT)
def vertex_boxes(xy):
    """The bounding box ``(x_min, x_max, y_min, y_max)`` of each run of ``BOX`` consecutive vertices of each
    polyline ``xy: (N, W, 2)``: ``(N, ceil(W / BOX), 4)``, for ``nearest_piece_boxed``."""
    N, W = xy.shape[0], xy.shape[1]
    n_box = (W + BOX - 1) // BOX
    out = np.empty((N, n_box, 4))
    for n in range(N):
        for b in range(n_box):
            lo = b * BOX
            x0, x1, y0, y1 = xy[n, lo, 0], xy[n, lo, 0], xy[n, lo, 1], xy[n, lo, 1]
            for w in range(lo + 1, min(lo + BOX, W)):
                x0, x1 = min(x0, xy[n, w, 0]), max(x1, xy[n, w, 0])
                y0, y1 = min(y0, xy[n, w, 1]), max(y1, xy[n, w, 1])
            out[n, b, 0], out[n, b, 1], out[n, b, 2], out[n, b, 3] = x0, x1, y0, y1
    return out


@nb.njit(inline="always", **JIT)
def nearest_piece_boxed(px, py, xy, boxes, hint):
    """``nearest_piece`` to the bit, with the vertices' ``boxes: (ceil(W / BOX), 4)`` (``vertex_boxes``) and a
    vertex ``hint`` (the answer for the point before on the same path, say): a box whose nearest point is farther
    than the hint vertex (by more than a relative 1e-9) holds no nearest vertex and is not searched; the others are
    searched in order as ``nearest_piece`` searches every vertex, so the first of equals still wins. Returns
    ``nearest_piece``'s answer and the nearest vertex, the next point's hint."""
    W = xy.shape[0]
    limit = ((px - xy[hint, 0]) ** 2 + (py - xy[hint, 1]) ** 2) * (1.0 + 1e-9)
    best, bi = np.inf, 0
    for b in range(boxes.shape[0]):
        gx = max(boxes[b, 0] - px, px - boxes[b, 1], 0.0)
        gy = max(boxes[b, 2] - py, py - boxes[b, 3], 0.0)
        if gx**2 + gy**2 > limit:  # every vertex of the box is at least this far: none is nearest
            continue
        for w in range(b * BOX, min((b + 1) * BOX, W)):
            d = (px - xy[w, 0]) ** 2 + (py - xy[w, 1]) ** 2
            if d < best:
                best, bi = d, w
    lo, t, fx, fy = _piece_at(px, py, xy, bi)
    return lo, t, fx, fy, bi


@nb.njit(**JIT)
def nearest_on_polylines(points, owner, xy, yaw, v):
    """For points ``(M, 2)`` on windows ``owner: (M,)`` of polylines ``xy: (N, W, 2)`` (with ``yaw, v: (N, W)``):
    the foot of the perpendicular on the two pieces meeting at the nearest vertex, and the piece's yaw and the
    interpolated speed there. Returns ``foot: (M, 2)``, ``yaw: (M,)``, ``v: (M,)``. Consecutive points of one
    window (a trajectory's states) start their search from the one before's vertex (``nearest_piece_boxed``)."""
    M = points.shape[0]
    W = xy.shape[1]
    foot = np.empty((M, 2))
    fyaw = np.empty(M)
    fv = np.empty(M)
    boxes = vertex_boxes(xy)
    hint = 0
    for m in range(M):
        n = owner[m]
        if m == 0 or owner[m - 1] != n:
            hint = 0
        lo, t, fx, fy, hint = nearest_piece_boxed(points[m, 0], points[m, 1], xy[n], boxes[n], hint)
        hi = min(lo + 1, W - 1)
        foot[m, 0], foot[m, 1] = fx, fy
        fyaw[m] = yaw[n, lo]
        fv[m] = v[n, lo] + t * (v[n, hi] - v[n, lo])
    return foot, fyaw, fv


@nb.njit(**JIT)
def tail_states(xT, owner, xy, yaw, taus, decel):
    """Braking tails: for terminal states ``xT: (M, 4)`` on windows ``owner: (M,)`` of polylines ``xy: (N, W, 2)``
    (piece yaws ``yaw: (N, W)``), the states ``E: (M, J, 4)`` reached ``taus: (J,)`` seconds later by braking at
    ``decel`` along the window, keeping the lateral offset and the heading error, and their Jacobians
    ``dE/dxT: (M, J, 4, 4)`` (curvature neglected: position moves along the path with distance, across it with
    the offset). Past the window's end the tail goes straight on."""
    M, nJ = xT.shape[0], taus.shape[0]
    W = xy.shape[1]
    E = np.empty((M, nJ, 4))
    Jac = np.zeros((M, nJ, 4, 4))
    for m in range(M):
        n = owner[m]
        px, py, th, v = xT[m, 0], xT[m, 1], xT[m, 2], max(xT[m, 3], 0.0)
        lo, t, fx, fy = nearest_piece(px, py, xy[n])
        psi0 = yaw[n, lo]
        c0, s0 = np.cos(psi0), np.sin(psi0)
        lat = -s0 * (px - fx) + c0 * (py - fy)
        for j in range(nJ):
            tau = taus[j]
            if v > decel * tau:
                dist, ddist, vj, dvj = v * tau - 0.5 * decel * tau * tau, tau, v - decel * tau, 1.0
            else:
                dist, ddist, vj, dvj = v * v / (2.0 * decel), v / decel, 0.0, 0.0
            piece, frac, rem = lo, t, dist
            while True:
                hi = min(piece + 1, W - 1)
                seg = np.sqrt((xy[n, hi, 0] - xy[n, piece, 0]) ** 2 + (xy[n, hi, 1] - xy[n, piece, 1]) ** 2)
                avail = (1.0 - frac) * seg
                if rem <= avail or hi == W - 1:
                    break
                rem -= avail
                piece, frac = piece + 1, 0.0
            hi = min(piece + 1, W - 1)
            vx, vy = xy[n, hi, 0] - xy[n, piece, 0], xy[n, hi, 1] - xy[n, piece, 1]
            seg = np.sqrt(vx * vx + vy * vy)
            psi = yaw[n, piece]
            cj, sj = np.cos(psi), np.sin(psi)
            ux, uy = (vx / seg, vy / seg) if seg > 1e-9 else (cj, sj)
            bx = xy[n, piece, 0] + frac * vx + rem * ux
            by = xy[n, piece, 1] + frac * vy + rem * uy
            E[m, j, 0] = bx - lat * sj
            E[m, j, 1] = by + lat * cj
            E[m, j, 2] = th + (psi - psi0)
            E[m, j, 3] = vj
            # d position / d p = t_j t_0' + n_j n_0';  d position / d v = dist'(v) t_j;  heading and speed
            Jac[m, j, 0, 0] = cj * c0 + sj * s0
            Jac[m, j, 0, 1] = cj * s0 - sj * c0
            Jac[m, j, 1, 0] = sj * c0 - cj * s0
            Jac[m, j, 1, 1] = sj * s0 + cj * c0
            Jac[m, j, 0, 3] = ddist * cj
            Jac[m, j, 1, 3] = ddist * sj
            Jac[m, j, 2, 2] = 1.0
            Jac[m, j, 3, 3] = dvj
    return E, Jac


@nb.njit(**JIT)
def window_into(xy, yaw, corridor, speeds, progress, back, half_width, min_room, out_xy, out_yaw, out_v, out_room):
    """One car's reference window (``plan.reference.window_arrays``) into ``out_xy: (W, 2)``, ``out_yaw, out_v:
    (W,)``, ``out_room: (W, 2)``: the route points ``progress - back`` on (``xy, yaw, corridor`` of a route of
    ``M`` points, clamped to its ends; beyond the end the target speed is 0), and the lateral room a car
    ``2 half_width`` wide has in the corridor (at least ``min_room`` either side)."""
    M = xy.shape[0]
    for w in range(out_yaw.shape[0]):
        k = progress - back + w
        i = min(max(k, 0), M - 1)
        out_xy[w, 0], out_xy[w, 1] = xy[i, 0], xy[i, 1]
        out_yaw[w] = yaw[i]
        out_v[w] = speeds[i] if k < M else 0.0
        out_room[w, 0] = min(corridor[i, 0] + half_width, -min_room)
        out_room[w, 1] = max(corridor[i, 1] - half_width, min_room)


@nb.njit(**JIT)
def steer_into(s_route, speeds, curvature, progress, v0, dt, wheelbase, steer_max, accel_max, out):
    """The steering reference ``out: (T,)`` [rad] of ``plan.reference.steer_along``: ``atan(wheelbase * kappa)``
    within the bound, at the positions ``steer_positions`` gives."""
    s = steer_positions(s_route, speeds, s_route[progress], v0, out.shape[0], dt, accel_max)
    kappa = np.interp(s, s_route, curvature)
    for t in range(out.shape[0]):
        out[t] = min(max(np.arctan(wheelbase * kappa[t]), -steer_max), steer_max)


@nb.njit(**JIT)
def brake_back(v, ds, a_dec, two):
    """The backward pass of ``plan.reference.speed_profile``, in place on the target speeds ``v: (M,)``: each point's
    target at most what brakes at ``a_dec`` into the next one's over ``ds: (M - 1,)`` [m]. The same arithmetic as
    the numpy loop it replaced, to the bit: numpy's scalar ``v ** 2`` is libm's ``pow``, which now and then differs
    from ``v * v`` in the last bit, and an exponent the compiler cannot see (``two``: pass 2.0) keeps it from
    folding ``pow(v, 2)`` into ``v * v``."""
    for i in range(v.shape[0] - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** two + 2.0 * a_dec * ds[i]))


@nb.njit(**JIT)
def nearest_vertex(xy, lo, hi, px, py):
    """The point ``k`` of ``xy[lo:hi]`` (rows of a polyline ``(M, 2)``) nearest to ``(px, py)`` (the first of
    equals) and its squared distance: ``numpy.argmin`` of the squared distances, to the bit."""
    best, k = np.inf, lo
    for m in range(lo, hi):
        dx, dy = xy[m, 0] - px, xy[m, 1] - py
        d = dx * dx + dy * dy
        if d < best:
            best, k = d, m
    return k, best
