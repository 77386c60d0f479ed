"""Compiled inner loops (numba): the LQR matrix and vector recursions, the LQR forward pass, the clipped
closed-loop rollout, and the ADMM outer iteration (linearisation, the dual iterations, the collision penalty and
the braking tails).

These are the per-step loops of the iLQR and ADMM solvers. Written with numpy, each step of each loop is a handful
of calls on arrays of 4 x 4 matrices, and Python's call overhead, not arithmetic, set the solvers' speed. The
functions here take the same stacked arrays (vehicles first, then time) and return the same results as the numpy
versions kept in ``tests/plan/test_kernels.py`` (and, for the dual iterations, ``plan.admm_agents``). Compiled on
first use and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

_JIT = {"cache": True, "nogil": True, "fastmath": False}
#: State rows per vehicle and step: road left, road right, speed (``linearize``).
NR = 3


@nb.njit(**_JIT)
def _q_terms(V, At, Bt, lxx_t, luu_t, VA, VB, Qxx, Qux):
    """One step of the matrix recursion: ``Q_xx = l_xx + A' V A`` and ``Q_ux = B' V A`` into ``Qxx``, ``Qux`` (with
    ``VA``, ``VB`` as scratch); returns the entries of ``Q_uu = l_uu + B' V B``."""
    for i in range(4):
        for j in range(4):
            s = 0.0
            for m in range(4):
                s += V[i, m] * At[m, j]
            VA[i, j] = s
        for j in range(2):
            s = 0.0
            for m in range(4):
                s += V[i, m] * Bt[m, j]
            VB[i, j] = s
    for i in range(4):
        for j in range(4):
            s = lxx_t[i, j]
            for m in range(4):
                s += At[m, i] * VA[m, j]
            Qxx[i, j] = s
    for i in range(2):
        for j in range(4):
            s = 0.0
            for m in range(4):
                s += Bt[m, i] * VA[m, j]
            Qux[i, j] = s
    q00, q01, q10, q11 = luu_t[0, 0], luu_t[0, 1], luu_t[1, 0], luu_t[1, 1]
    for m in range(4):
        q00 += Bt[m, 0] * VB[m, 0]
        q01 += Bt[m, 0] * VB[m, 1]
        q10 += Bt[m, 1] * VB[m, 0]
        q11 += Bt[m, 1] * VB[m, 1]
    return q00, q01, q10, q11


@nb.njit(**_JIT)
def riccati_factor(A, B, lxx, luu, mu):
    """Matrix recursion for ``A: (N, T, 4, 4)``, ``B: (N, T, 4, 2)``, ``lxx: (N, T+1, 4, 4)``, ``luu: (N, T, 2, 2)``,
    ``mu: (N,)`` added to ``Q_uu`` before inverting. Returns ``K: (N, T, 2, 4)``, ``Q_uu^-1: (N, T, 2, 2)``,
    ``Q_xu: (N, T, 4, 2)``."""
    N, T = luu.shape[0], luu.shape[1]
    K = np.empty((N, T, 2, 4))
    inv_quu = np.empty((N, T, 2, 2))
    qxu = np.empty((N, T, 4, 2))
    V = np.empty((4, 4))
    VA = np.empty((4, 4))
    VB = np.empty((4, 2))
    Qxx = np.empty((4, 4))
    Qux = np.empty((2, 4))
    for n in range(N):
        V[:, :] = lxx[n, T]
        for t in range(T - 1, -1, -1):
            At, Bt = A[n, t], B[n, t]
            q00, q01, q10, q11 = _q_terms(V, At, Bt, lxx[n, t], luu[n, t], VA, VB, Qxx, Qux)
            q00 += mu[n]
            q11 += mu[n]
            det = q00 * q11 - q01 * q10
            i00, i01, i10, i11 = q11 / det, -q01 / det, -q10 / det, q00 / det
            inv_quu[n, t, 0, 0], inv_quu[n, t, 0, 1] = i00, i01
            inv_quu[n, t, 1, 0], inv_quu[n, t, 1, 1] = i10, i11
            for j in range(4):
                K[n, t, 0, j] = -(i00 * Qux[0, j] + i01 * Qux[1, j])
                K[n, t, 1, j] = -(i10 * Qux[0, j] + i11 * Qux[1, j])
                qxu[n, t, j, 0] = Qux[0, j]
                qxu[n, t, j, 1] = Qux[1, j]
            for i in range(4):
                for j in range(4):
                    V[i, j] = Qxx[i, j] + Qux[0, i] * K[n, t, 0, j] + Qux[1, i] * K[n, t, 1, j]
            for i in range(4):
                for j in range(i + 1, 4):
                    s = 0.5 * (V[i, j] + V[j, i])
                    V[i, j] = s
                    V[j, i] = s
    return K, inv_quu, qxu


@nb.njit(**_JIT)
def riccati_solve(A, B, inv_quu, qxu, lx, lu):
    """Vector recursion: feed-forward terms ``k: (N, T, 2)`` for gradients ``lx: (N, T+1, 4)``, ``lu: (N, T, 2)``."""
    N, T = lu.shape[0], lu.shape[1]
    k = np.empty((N, T, 2))
    Vx = np.empty(4)
    Vn = np.empty(4)
    for n in range(N):
        Vx[:] = lx[n, T]
        for t in range(T - 1, -1, -1):
            At, Bt = A[n, t], B[n, t]
            g0 = lu[n, t, 0]
            g1 = lu[n, t, 1]
            for m in range(4):
                g0 += Bt[m, 0] * Vx[m]
                g1 += Bt[m, 1] * Vx[m]
            k0 = -(inv_quu[n, t, 0, 0] * g0 + inv_quu[n, t, 0, 1] * g1)
            k1 = -(inv_quu[n, t, 1, 0] * g0 + inv_quu[n, t, 1, 1] * g1)
            k[n, t, 0], k[n, t, 1] = k0, k1
            for i in range(4):
                s = lx[n, t, i] + qxu[n, t, i, 0] * k0 + qxu[n, t, i, 1] * k1
                for m in range(4):
                    s += At[m, i] * Vx[m]
                Vn[i] = s
            Vx[:] = Vn
    return k


@nb.njit(**_JIT)
def lqr_forward(A, B, K, k):
    """The linear closed loop from ``dx_0 = 0``: ``du_t = K_t dx_t + k_t``, ``dx_{t+1} = A_t dx_t + B_t du_t``.
    Returns ``dX: (N, T+1, 4)``, ``dU: (N, T, 2)``."""
    N, T = k.shape[0], k.shape[1]
    dX = np.zeros((N, T + 1, 4))
    dU = np.empty((N, T, 2))
    for n in range(N):
        for t in range(T):
            for i in range(2):
                s = k[n, t, i]
                for m in range(4):
                    s += K[n, t, i, m] * dX[n, t, m]
                dU[n, t, i] = s
            for i in range(4):
                s = B[n, t, i, 0] * dU[n, t, 0] + B[n, t, i, 1] * dU[n, t, 1]
                for m in range(4):
                    s += A[n, t, i, m] * dX[n, t, m]
                dX[n, t + 1, i] = s
    return dX, dU


@nb.njit(**_JIT)
def _arc_terms(v, delta, dt, L):
    """``sin(delta), cos(delta), q, b`` of the exact-arc model (``plan.dynamics``) at speed ``v``."""
    sd, cd = np.sin(delta), np.cos(delta)
    q = np.sqrt(max(L * L - (dt * v * sd) ** 2, 1e-9))
    return sd, cd, q, L + dt * v * cd - q


@nb.njit(**_JIT)
def _step_into(x, u0, u1, dt, L, out):
    v = x[3]
    sd, _, _, b = _arc_terms(v, u0, dt, L)
    out[0] = x[0] + b * np.cos(x[2])
    out[1] = x[1] + b * np.sin(x[2])
    out[2] = x[2] + np.arcsin(min(max(dt * v * sd / L, -1.0), 1.0))
    out[3] = v + dt * u1


@nb.njit(**_JIT)
def feedback_rollout(X, U, K, k, alphas, dt, L, steer_max, accel_min, accel_max):
    """Clipped closed-loop rollouts ``u = clip(U + K (x - X) + alpha k)`` for every step size: ``(nA, N, T+1, 4)``
    and ``(nA, N, T, 2)``; the clip keeps inputs in their bounds and ``a >= -v / dt`` (no reversing)."""
    nA = alphas.shape[0]
    N, T = U.shape[0], U.shape[1]
    Xn = np.empty((nA, N, T + 1, 4))
    Un = np.empty((nA, N, T, 2))
    dx = np.empty(4)
    for a in range(nA):
        al = alphas[a]
        for n in range(N):
            Xn[a, n, 0] = X[n, 0]
            for t in range(T):
                for i in range(4):
                    dx[i] = Xn[a, n, t, i] - X[n, t, i]
                dx[2] = (dx[2] + np.pi) % (2.0 * np.pi) - np.pi
                u0 = U[n, t, 0] + al * k[n, t, 0]
                u1 = U[n, t, 1] + al * k[n, t, 1]
                for m in range(4):
                    u0 += K[n, t, 0, m] * dx[m]
                    u1 += K[n, t, 1, m] * dx[m]
                u0 = min(max(u0, -steer_max), steer_max)
                u1 = min(max(u1, accel_min), accel_max)
                u1 = max(u1, -max(Xn[a, n, t, 3], 0.0) / dt)
                Un[a, n, t, 0], Un[a, n, t, 1] = u0, u1
                _step_into(Xn[a, n, t], u0, u1, dt, L, Xn[a, n, t + 1])
    return Xn, Un


@nb.njit(**_JIT)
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


@nb.njit(**_JIT)
def _nearest_piece(px, py, xy):
    """The piece ``lo`` of polyline ``xy: (W, 2)`` nearest to ``(px, py)`` among the two meeting at the nearest
    vertex, the fraction ``t`` along it and the foot ``(fx, fy)``; the earlier piece wins ties."""
    W = xy.shape[0]
    best, bi = np.inf, 0
    for w in range(W):
        d = (px - xy[w, 0]) ** 2 + (py - xy[w, 1]) ** 2
        if d < best:
            best, bi = d, w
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


@nb.njit(**_JIT)
def nearest_on_polylines(points, owner, xy, yaw, v):
    """For points ``(M, 2)`` on windows ``owner: (M,)`` of polylines ``xy: (N, W, 2)`` (with ``yaw, v: (N, W)``):
    the foot of the perpendicular on the two pieces meeting at the nearest vertex, and the piece's yaw and the
    interpolated speed there. Returns ``foot: (M, 2)``, ``yaw: (M,)``, ``v: (M,)``."""
    M = points.shape[0]
    W = xy.shape[1]
    foot = np.empty((M, 2))
    fyaw = np.empty(M)
    fv = np.empty(M)
    for m in range(M):
        n = owner[m]
        lo, t, fx, fy = _nearest_piece(points[m, 0], points[m, 1], xy[n])
        hi = min(lo + 1, W - 1)
        foot[m, 0], foot[m, 1] = fx, fy
        fyaw[m] = yaw[n, lo]
        fv[m] = v[n, lo] + t * (v[n, hi] - v[n, lo])
    return foot, fyaw, fv


@nb.njit(**_JIT)
def _wrap(angle):
    """``angle`` wrapped into [-pi, pi) (``geometry.wrap_to_pi``)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


@nb.njit(**_JIT)
def _clear_distance(d, inv, center_offset, level):
    """Rear-axle distance beyond which both orders of a pair have ``l >= level``: ``l >= |c_a - m_b| / a - 1``
    (``a`` the semi-major axis) and ``|c_a - m_b| >= |p_a - p_b| - max|d| - |center_offset|``. Negative when
    ``level <= -1`` (``l >= -1`` always)."""
    return (1.0 + level) / min(inv[0], inv[1]) + max(abs(d[0]), abs(d[1])) + abs(center_offset)


@nb.njit(**_JIT)
def _ellipse_into(xa, xb, d, inv, center_offset, oa, ob, gradients, value, dla, dlb):
    """``l`` of a's two circles against b's ellipse for single states ``xa, xb: (4,)`` into ``value: (2,)`` and,
    if ``gradients``, the gradients into ``dla, dlb: (2, 4)`` (only position and heading entries are written).
    ``oa, ob`` (+1 or -1) orient each car's footprint along its state's heading: -1 for a car whose state is
    flipped while it reverses (``RefWindow.orient``), so its circles and ellipse centre lie behind the state."""
    ca, sa = np.cos(xa[2]), np.sin(xa[2])
    cb, sb = np.cos(xb[2]), np.sin(xb[2])
    center_offset = center_offset * ob
    mx = xb[0] + center_offset * cb
    my = xb[1] + center_offset * sb
    for c in range(2):
        dc = d[c] * oa
        dx = xa[0] + dc * ca - mx
        dy = xa[1] + dc * sa - my
        lx = cb * dx + sb * dy
        ly = -sb * dx + cb * dy
        ex, ey = lx * inv[0], ly * inv[1]
        norm = max(np.sqrt(ex * ex + ey * ey), 1e-9)
        value[c] = norm - 1.0
        if gradients:
            gx, gy = ex / norm * inv[0], ey / norm * inv[1]
            gdx = gx * cb - gy * sb
            gdy = gx * sb + gy * cb
            dla[c, 0], dla[c, 1] = gdx, gdy
            dla[c, 2] = dc * (-gdx * sa + gdy * ca)
            dlb[c, 0], dlb[c, 1] = -gdx, -gdy
            dm = center_offset * (gdx * sb - gdy * cb)
            dr = gx * (-sb * dx + cb * dy) + gy * (-cb * dx - sb * dy)
            dlb[c, 2] = dm + dr


@nb.njit(**_JIT)
def ellipse_rows(xa, xb, d, inv, center_offset, oa, ob, gradients):
    """``l`` of vehicle a's circles (offsets ``d: (2,)``) against b's ellipse (inverse semi-axes ``inv: (2,)``,
    centred ``center_offset`` ahead of b) for states ``xa, xb: (M, 4)`` with footprint orientations ``oa, ob:
    (M,)`` (``_ellipse_into``): ``l: (M, 2)`` and, if ``gradients``, the gradients ``dla, dlb: (M, 2, 4)`` (else
    empty arrays). See ``plan.collision``."""
    M = xa.shape[0]
    value = np.empty((M, 2))
    G = M if gradients else 0
    dla = np.zeros((G, 2, 4))
    dlb = np.zeros((G, 2, 4))
    scratch_a = np.zeros((2, 4))
    scratch_b = np.zeros((2, 4))
    for m in range(M):
        if gradients:
            _ellipse_into(xa[m], xb[m], d, inv, center_offset, oa[m], ob[m], True, value[m], dla[m], dlb[m])
        else:
            _ellipse_into(xa[m], xb[m], d, inv, center_offset, oa[m], ob[m], False, value[m], scratch_a, scratch_b)
    return value, dla, dlb


@nb.njit(**_JIT)
def backward_pass(A, B, lx, lxx, lu, luu, mu):
    """The full Riccati recursion of iLQR (``ilqr.backward_pass``): ``K: (N, T, 2, 4)``, ``k: (N, T, 2)``;
    ``mu: (N,)`` regularises ``Q_uu`` for the gains, the value function uses the unregularised ``Q_uu``."""
    N, T = lu.shape[0], lu.shape[1]
    K = np.empty((N, T, 2, 4))
    k = np.empty((N, T, 2))
    Vx = np.empty(4)
    Vxx = np.empty((4, 4))
    VA = np.empty((4, 4))
    VB = np.empty((4, 2))
    Qx = np.empty(4)
    Qxx = np.empty((4, 4))
    Qux = np.empty((2, 4))
    nV = np.empty((4, 4))
    for n in range(N):
        Vx[:] = lx[n, T]
        Vxx[:, :] = lxx[n, T]
        for t in range(T - 1, -1, -1):
            At, Bt = A[n, t], B[n, t]
            for i in range(4):
                s = lx[n, t, i]
                for m in range(4):
                    s += At[m, i] * Vx[m]
                Qx[i] = s
            qu0, qu1 = lu[n, t, 0], lu[n, t, 1]
            for m in range(4):
                qu0 += Bt[m, 0] * Vx[m]
                qu1 += Bt[m, 1] * Vx[m]
            q00, q01, q10, q11 = _q_terms(Vxx, At, Bt, lxx[n, t], luu[n, t], VA, VB, Qxx, Qux)
            r00, r11 = q00 + mu[n], q11 + mu[n]
            det = r00 * r11 - q01 * q10
            i00, i01, i10, i11 = r11 / det, -q01 / det, -q10 / det, r00 / det
            for j in range(4):
                K[n, t, 0, j] = -(i00 * Qux[0, j] + i01 * Qux[1, j])
                K[n, t, 1, j] = -(i10 * Qux[0, j] + i11 * Qux[1, j])
            k0 = -(i00 * qu0 + i01 * qu1)
            k1 = -(i10 * qu0 + i11 * qu1)
            k[n, t, 0], k[n, t, 1] = k0, k1
            # V_x = Q_x + K' (Q_uu k + Q_u) + Q_ux' k
            w0 = q00 * k0 + q01 * k1 + qu0
            w1 = q10 * k0 + q11 * k1 + qu1
            for i in range(4):
                Vx[i] = Qx[i] + K[n, t, 0, i] * w0 + K[n, t, 1, i] * w1 + Qux[0, i] * k0 + Qux[1, i] * k1
            # V_xx = Q_xx + K' Q_uu K + K' Q_ux + Q_ux' K, symmetrised
            for i in range(4):
                for j in range(4):
                    a0 = q00 * K[n, t, 0, j] + q01 * K[n, t, 1, j]
                    a1 = q10 * K[n, t, 0, j] + q11 * K[n, t, 1, j]
                    s = Qxx[i, j] + K[n, t, 0, i] * a0 + K[n, t, 1, i] * a1
                    s += K[n, t, 0, i] * Qux[0, j] + K[n, t, 1, i] * Qux[1, j]
                    s += Qux[0, i] * K[n, t, 0, j] + Qux[1, i] * K[n, t, 1, j]
                    nV[i, j] = s
            for i in range(4):
                for j in range(4):
                    Vxx[i, j] = 0.5 * (nV[i, j] + nV[j, i])
    return K, k


@nb.njit(**_JIT)
def _jacobian_into(x, delta, dt, L, A, B):
    """``A = df/dx`` and ``B = df/du`` of the exact-arc model (``plan.dynamics.jacobians``) at one state."""
    v = x[3]
    sd, cd, q, b = _arc_terms(v, delta, dt, L)
    ct, st = np.cos(x[2]), np.sin(x[2])
    db_dv = dt * cd + dt * dt * v * sd * sd / q
    db_dd = -dt * v * sd + dt * dt * v * v * sd * cd / q
    A[:, :] = 0.0
    for i in range(4):
        A[i, i] = 1.0
    A[0, 2] = -b * st
    A[1, 2] = b * ct
    A[0, 3] = db_dv * ct
    A[1, 3] = db_dv * st
    A[2, 3] = dt * sd / q
    B[:, :] = 0.0
    B[0, 0] = db_dd * ct
    B[1, 0] = db_dd * st
    B[2, 0] = dt * v * cd / q
    B[3, 1] = dt


@nb.njit(**_JIT)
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
        lo, t, fx, fy = _nearest_piece(px, py, xy[n])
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


@nb.njit(**_JIT)
def _pair_rows(Xa, Ea, JEa, Xb, Eb, JEb, oa, ob, eps, both, d, inv, co, act, reach, Ga, Gb, kp, scratch, rows):
    """The ``R = T + J`` row blocks of one pair (``linearize``): car a's states ``Xa: (T+1, 4)``, tail ``Ea: (J,
    4)`` with Jacobians ``JEa: (J, 4, 4)``, the same of b; into ``Ga, Gb: (R, 4, 4)``, ``kp: (R, 4)``. With
    ``both`` false, b is a fixed trajectory (an obstacle: ``linearize``'s ``OX``) and only a's rows are written
    (``Gb`` is not touched)."""
    T, nJ = Xa.shape[0] - 1, Ea.shape[0]
    v1, v2, da1, db1, da2, db2 = scratch
    ga, gb, prev, closing = rows
    closing[:] = True
    for rr in range(T + nJ):
        if rr < T:
            xa, xb = Xa[rr + 1], Xb[rr + 1]
        else:
            xa, xb = Ea[rr - T], Eb[rr - T]
        if rr < T - 1 and (xa[0] - xb[0]) ** 2 + (xa[1] - xb[1]) ** 2 > reach * reach:
            continue
        _ellipse_into(xa, xb, d, inv, co, oa, ob, True, v1, da1, db1)  # a's circles, b's ellipse
        _ellipse_into(xb, xa, d, inv, co, ob, oa, True, v2, da2, db2)  # b's circles, a's ellipse
        for c in range(2):
            for i in range(4):
                ga[c, i], gb[c, i] = -da1[c, i], -db1[c, i]
                ga[2 + c, i], gb[2 + c, i] = -db2[c, i], -da2[c, i]
        for row in range(4):
            val = v1[row] if row < 2 else v2[row - 2]
            if rr >= T:  # a tail row counts while l still falls along the tail (the approach, not beyond)
                closing[row] = closing[row] and val < prev[row]
            prev[row] = val
            if val >= act or not closing[row]:
                continue
            kp[rr, row] = eps - val
            for i in range(4):
                if rr < T:
                    Ga[rr, row, i] = ga[row, i]
                    if both:
                        Gb[rr, row, i] = gb[row, i]
                else:  # a tail row: through the tail's Jacobian onto the terminal state
                    sa, sb = 0.0, 0.0
                    for m in range(4):
                        sa += ga[row, m] * JEa[rr - T, m, i]
                        if both:
                            sb += gb[row, m] * JEb[rr - T, m, i]
                    Ga[rr, row, i] = sa
                    if both:
                        Gb[rr, row, i] = sb


@nb.njit(**_JIT)
def linearize(
    X,
    U,
    foot,
    yaw,
    vref,
    wxy,
    room,
    steer,
    orient,
    knot,
    pairs,
    E,
    JE,
    OX,
    OE,
    oorient,
    opairs,
    dt,
    L,
    limits,
    q,
    r,
    road,
    ellipse,
):
    """Every array of one outer iteration's linearisation (``admm.Linearization``), in one pass.

    ``X: (N, T+1, 4)``, ``U: (N, T, 2)``; ``foot, yaw, vref`` the references at every state (``ilqr.evaluate``);
    ``pairs: (P, 2)``; ``E: (N, J, 4)``, ``JE: (N, J, 4, 4)`` the braking tails (J may be 0);
    ``limits = (steer_max, accel_min, accel_max, steer_margin, accel_margin)``; ``q: (4,)``, ``r: (2,)`` the
    tracking weights; ``wxy: (N, W, 2)`` the reference windows and ``room: (N, W, 2)`` their lateral room (right,
    left) [m], interpolated at each state's foot; ``steer: (N, T)`` the steering reference [rad]; ``orient: (N,)``
    each car's footprint orientation (+1, or -1 while it reverses: ``_ellipse_into``) and ``knot: (N,)`` the
    back-off it takes part in (-1: none; ``RefWindow.knot``): a pair of a reversing car and a car of the same
    back-off keeps ``l >= ellipse[7]``, every other pair ``l >= ellipse[5]``;
    ``road = (activation, speed_activation)``;
    ``ellipse = (d0, d1, 1/a, 1/b, center_offset, eps, activation, reverse_margin)``. Pair rows ``R = T + J`` per
    pair: steps 1..T, then the tail states (rows on state T through ``JE``). A tail row is active only while its
    ``l`` falls from step T on: beyond its minimum a tail has passed through the other car's, and the linearisation
    there points the wrong way (from a rollout in which two cars pass through each other it would ask for more
    speed). Obstacle rows: ``opairs: (O, 2)`` (car, obstacle) against fixed trajectories ``OX: (M, T+1, 4)`` with
    tail states ``OE: (M, J, 4)`` and footprint orientations ``oorient: (M,)`` (a car that plans against another's
    plan it cannot change, ``plan.coupling``), the same ``R`` rows wrt the car only: ``Go: (O, R, 4, 4)``,
    ``ko: (O, R, 4)``."""
    N, T = U.shape[0], U.shape[1]
    P, nJ = pairs.shape[0], E.shape[1]
    R = T + nJ
    A = np.empty((N, T, 4, 4))
    B = np.empty((N, T, 4, 2))
    lx = np.zeros((N, T + 1, 4))
    lxx = np.zeros((N, T + 1, 4, 4))
    lu = np.empty((N, T, 2))
    luu = np.zeros((N, T, 2, 2))
    ku = np.empty((N, T, 4))
    ou = np.empty((N, T, 4))
    Gr = np.zeros((N, T, NR, 4))
    kr = np.zeros((N, T, NR))
    steer_max, accel_min, accel_max, m_steer, m_accel = limits
    road_act, speed_act = road
    W = wxy.shape[1]
    for n in range(N):
        for t in range(T):
            _jacobian_into(X[n, t], U[n, t, 0], dt, L, A[n, t], B[n, t])
            d_, a_ = U[n, t, 0], U[n, t, 1]
            lu[n, t, 0], lu[n, t, 1] = 2.0 * r[0] * (d_ - steer[n, t]), 2.0 * r[1] * a_
            luu[n, t, 0, 0], luu[n, t, 1, 1] = 2.0 * r[0], 2.0 * r[1]
            vals = (d_ - steer_max, -d_ - steer_max, a_ - accel_max, accel_min - a_)
            for i in range(4):
                margin = m_steer if i < 2 else m_accel
                on = 1.0 if vals[i] > -margin else 0.0
                ou[n, t, i] = on
                ku[n, t, i] = vals[i] * on
        for t in range(T + 1):
            nx, ny = -np.sin(yaw[n, t]), np.cos(yaw[n, t])
            ex, ey = X[n, t, 0] - foot[n, t, 0], X[n, t, 1] - foot[n, t, 1]
            lx[n, t, 0], lx[n, t, 1] = 2.0 * q[0] * ex, 2.0 * q[0] * ey
            lx[n, t, 2] = 2.0 * q[2] * _wrap(X[n, t, 2] - yaw[n, t])
            lx[n, t, 3] = 2.0 * q[3] * (X[n, t, 3] - vref[n, t])
            lxx[n, t, 0, 0], lxx[n, t, 0, 1] = 2.0 * q[0] * nx * nx, 2.0 * q[0] * nx * ny
            lxx[n, t, 1, 0], lxx[n, t, 1, 1] = 2.0 * q[0] * ny * nx, 2.0 * q[0] * ny * ny
            lxx[n, t, 2, 2], lxx[n, t, 3, 3] = 2.0 * q[2], 2.0 * q[3]
            if t == 0:
                continue
            lateral = nx * ex + ny * ey
            lo, frac, _, _ = _nearest_piece(foot[n, t, 0], foot[n, t, 1], wxy[n])
            hi = min(lo + 1, W - 1)
            right = room[n, lo, 0] + frac * (room[n, hi, 0] - room[n, lo, 0])
            left = room[n, lo, 1] + frac * (room[n, hi, 1] - room[n, lo, 1])
            if lateral > left - road_act or lateral < right + road_act:
                Gr[n, t - 1, 0, 0], Gr[n, t - 1, 0, 1] = nx, ny
                Gr[n, t - 1, 1, 0], Gr[n, t - 1, 1, 1] = -nx, -ny
                kr[n, t - 1, 0], kr[n, t - 1, 1] = lateral - left, right - lateral
            if X[n, t, 3] < speed_act and U[n, t - 1, 1] < 0.0:  # stopping: keep v >= 0 in the linear model
                Gr[n, t - 1, 2, 3] = -1.0
                kr[n, t - 1, 2] = -X[n, t, 3]
    Ga = np.zeros((P, R, 4, 4))
    Gb = np.zeros((P, R, 4, 4))
    kp = np.zeros((P, R, 4))
    n_obs = opairs.shape[0]
    Go = np.zeros((n_obs, R, 4, 4))
    ko = np.zeros((n_obs, R, 4))
    d = np.array([ellipse[0], ellipse[1]])
    inv = np.array([ellipse[2], ellipse[3]])
    co, eps_all, act, relaxed = ellipse[4], ellipse[5], ellipse[6], ellipse[7]
    scratch = (np.empty(2), np.empty(2), np.zeros((2, 4)), np.zeros((2, 4)), np.zeros((2, 4)), np.zeros((2, 4)))
    rows = (np.zeros((4, 4)), np.zeros((4, 4)), np.empty(4), np.empty(4, dtype=np.bool_))
    # States farther apart than ``reach`` have l >= act in both orders: no row, and before step T (where the tails'
    # ``closing`` test starts) nothing to compute.
    reach = _clear_distance(d, inv, co, act)
    for p in range(P):
        a, b = pairs[p, 0], pairs[p, 1]
        backing = knot[a] >= 0 and knot[a] == knot[b] and (orient[a] < 0.0 or orient[b] < 0.0)
        eps = relaxed if backing else eps_all
        _pair_rows(
            X[a], E[a], JE[a], X[b], E[b], JE[b], orient[a], orient[b], eps, True, d, inv, co, act, reach,
            Ga[p], Gb[p], kp[p], scratch, rows,
        )  # fmt: skip
    for o in range(n_obs):
        a, m = opairs[o, 0], opairs[o, 1]
        _pair_rows(
            X[a], E[a], JE[a], OX[m], OE[m], JE[a], orient[a], oorient[m], eps_all, False, d, inv, co, act, reach,
            Go[o], Go[o], ko[o], scratch, rows,
        )  # fmt: skip
    return A, B, lx, lxx, lu, luu, ku, ou, Gr, kr, Ga, Gb, kp, Go, ko


@nb.njit(**_JIT)
def admm_inner(lin, pairs, opairs, dual, sigma, rho, mu, iters):
    """``iters`` ADMM iterations (steps 2-5 of ``plan.admm``) of every vehicle, batched; the copies and multipliers
    ``dual = (yu, zu, su, yr, zr, sr, yp, zp, pp, sp, yo, zo, so)`` are updated in place. Obstacle rows
    (``opairs``, car first) are the car's own, like its input and road rows (``c = 1 / sigma``, no partner). The
    augmented Hessians do not change between iterations, so the Riccati matrix recursion runs once. Returns the
    last primal step ``dX, dU``, its feedback ``K, k`` and, per iteration, the consensus residual ``max |y_a -
    y_b|`` over pair rows and the dual residual ``sigma max |z - z_prev|``."""
    A, B, lx, lxx, lu, luu, ku, ou, Gr, kr, Ga, Gb, kp, Go, ko = lin
    yu, zu, su, yr, zr, sr, yp, zp, pp, sp, yo, zo, so = dual
    N, T = lu.shape[0], lu.shape[1]
    P, R = Ga.shape[0], Ga.shape[1]
    n_obs = Go.shape[0]
    c = 1.0 / sigma
    cp = 1.0 / (sigma + 2.0 * rho)
    lxx_a = lxx.copy()
    luu_a = luu.copy()
    for n in range(N):
        for t in range(T):
            luu_a[n, t, 0, 0] += c * (ou[n, t, 0] + ou[n, t, 1])
            luu_a[n, t, 1, 1] += c * (ou[n, t, 2] + ou[n, t, 3])
            for i in range(4):
                for j in range(4):
                    s = 0.0
                    for row in range(NR):
                        s += Gr[n, t, row, i] * Gr[n, t, row, j]
                    lxx_a[n, t + 1, i, j] += c * s
    for p in range(P):
        for side in range(2):
            G = Ga[p] if side == 0 else Gb[p]
            n = pairs[p, side]
            for rr in range(R):
                st = min(rr + 1, T)
                for i in range(4):
                    for j in range(4):
                        s = 0.0
                        for row in range(4):
                            s += G[rr, row, i] * G[rr, row, j]
                        lxx_a[n, st, i, j] += cp * s
    for o in range(n_obs):
        n = opairs[o, 0]
        for rr in range(R):
            st = min(rr + 1, T)
            for i in range(4):
                for j in range(4):
                    s = 0.0
                    for row in range(4):
                        s += Go[o, rr, row, i] * Go[o, rr, row, j]
                    lxx_a[n, st, i, j] += c * s
    K, inv_quu, qxu = riccati_factor(A, B, lxx_a, luu_a, np.full(N, mu))
    lx_a = np.empty_like(lx)
    lu_a = np.empty_like(lu)
    ru = np.empty_like(ku)
    rr_ = np.empty_like(kr)
    rp = np.empty((P, 2, R, 4))
    ro = np.empty((n_obs, R, 4))
    cons = np.zeros(iters)
    dres = np.zeros(iters)
    k = np.zeros((N, T, 2))
    dX = np.zeros((N, T + 1, 4))
    dU = np.zeros((N, T, 2))
    for it in range(iters):
        # 2-3. multipliers and r (pair rows: the partner's copy is the other side)
        for p in range(P):
            for rr in range(R):
                for row in range(4):
                    y0, y1 = yp[p, 0, rr, row], yp[p, 1, rr, row]
                    pp[p, 0, rr, row] += rho * (y0 - y1)
                    pp[p, 1, rr, row] += rho * (y1 - y0)
                    for side in range(2):
                        sp[p, side, rr, row] += sigma * (yp[p, side, rr, row] - zp[p, side, rr, row])
                        rp[p, side, rr, row] = (
                            sigma * zp[p, side, rr, row]
                            + rho * (y0 + y1)
                            - pp[p, side, rr, row]
                            - sp[p, side, rr, row]
                            + 0.5 * kp[p, rr, row]
                        )
        for n in range(N):
            for t in range(T):
                for i in range(4):
                    su[n, t, i] += sigma * (yu[n, t, i] - zu[n, t, i])
                    ru[n, t, i] = sigma * zu[n, t, i] - su[n, t, i] + ku[n, t, i]
                for i in range(NR):
                    sr[n, t, i] += sigma * (yr[n, t, i] - zr[n, t, i])
                    rr_[n, t, i] = sigma * zr[n, t, i] - sr[n, t, i] + kr[n, t, i]
        for o in range(n_obs):
            for rr in range(R):
                for row in range(4):
                    so[o, rr, row] += sigma * (yo[o, rr, row] - zo[o, rr, row])
                    ro[o, rr, row] = sigma * zo[o, rr, row] - so[o, rr, row] + ko[o, rr, row]
        # 4. primal step: own rows and the pair rows each vehicle holds, then one LQR vector pass
        lx_a[:] = lx
        for n in range(N):
            for t in range(T):
                o = ou[n, t]
                lu_a[n, t, 0] = lu[n, t, 0] + c * (o[0] * ru[n, t, 0] - o[1] * ru[n, t, 1])
                lu_a[n, t, 1] = lu[n, t, 1] + c * (o[2] * ru[n, t, 2] - o[3] * ru[n, t, 3])
                for i in range(4):
                    s = 0.0
                    for row in range(NR):
                        s += Gr[n, t, row, i] * rr_[n, t, row]
                    lx_a[n, t + 1, i] += c * s
        for p in range(P):
            for side in range(2):
                G = Ga[p] if side == 0 else Gb[p]
                n = pairs[p, side]
                for rr in range(R):
                    st = min(rr + 1, T)
                    for i in range(4):
                        s = 0.0
                        for row in range(4):
                            s += G[rr, row, i] * rp[p, side, rr, row]
                        lx_a[n, st, i] += cp * s
        for o in range(n_obs):
            n = opairs[o, 0]
            for rr in range(R):
                st = min(rr + 1, T)
                for i in range(4):
                    s = 0.0
                    for row in range(4):
                        s += Go[o, rr, row, i] * ro[o, rr, row]
                    lx_a[n, st, i] += c * s
        k = riccati_solve(A, B, inv_quu, qxu, lx_a, lu_a)
        dX, dU = lqr_forward(A, B, K, k)
        # 5. copies and their projections
        dz = 0.0
        for n in range(N):
            for t in range(T):
                g = (dU[n, t, 0], -dU[n, t, 0], dU[n, t, 1], -dU[n, t, 1])
                for i in range(4):
                    yu[n, t, i] = c * (ru[n, t, i] + ou[n, t, i] * g[i])
                    z = max(0.0, yu[n, t, i] + su[n, t, i] / sigma)
                    dz = max(dz, abs(z - zu[n, t, i]))
                    zu[n, t, i] = z
                for row in range(NR):
                    s = rr_[n, t, row]
                    for i in range(4):
                        s += Gr[n, t, row, i] * dX[n, t + 1, i]
                    yr[n, t, row] = c * s
                    z = max(0.0, yr[n, t, row] + sr[n, t, row] / sigma)
                    dz = max(dz, abs(z - zr[n, t, row]))
                    zr[n, t, row] = z
        gap = 0.0
        for p in range(P):
            for side in range(2):
                G = Ga[p] if side == 0 else Gb[p]
                n = pairs[p, side]
                for rr in range(R):
                    st = min(rr + 1, T)
                    for row in range(4):
                        s = rp[p, side, rr, row]
                        for i in range(4):
                            s += G[rr, row, i] * dX[n, st, i]
                        yp[p, side, rr, row] = cp * s
                        z = max(0.0, yp[p, side, rr, row] + sp[p, side, rr, row] / sigma)
                        dz = max(dz, abs(z - zp[p, side, rr, row]))
                        zp[p, side, rr, row] = z
            for rr in range(R):
                for row in range(4):
                    gap = max(gap, abs(yp[p, 0, rr, row] - yp[p, 1, rr, row]))
        for o in range(n_obs):
            n = opairs[o, 0]
            for rr in range(R):
                st = min(rr + 1, T)
                for row in range(4):
                    s = ro[o, rr, row]
                    for i in range(4):
                        s += Go[o, rr, row, i] * dX[n, st, i]
                    yo[o, rr, row] = c * s
                    z = max(0.0, yo[o, rr, row] + so[o, rr, row] / sigma)
                    dz = max(dz, abs(z - zo[o, rr, row]))
                    zo[o, rr, row] = z
        cons[it] = gap
        dres[it] = sigma * dz
    return dX, dU, K, k, cons, dres


@nb.njit(**_JIT)
def _penalty_of(Xa, Ea, Xb, Eb, oa, ob, d, inv, co, offset, reach2, v1, v2, scratch_a, scratch_b):
    """``sum min(l - offset, 0)^2`` of one pair over steps 1..T and the tail states (``pair_penalty``)."""
    T, nJ = Xa.shape[0] - 1, Ea.shape[0]
    s = 0.0
    for rr in range(T + nJ):
        if rr < T:
            xa, xb = Xa[rr + 1], Xb[rr + 1]
        else:
            xa, xb = Ea[rr - T], Eb[rr - T]
        dx, dy = xa[0] - xb[0], xa[1] - xb[1]
        if dx * dx + dy * dy > reach2:
            continue
        _ellipse_into(xa, xb, d, inv, co, oa, ob, False, v1, scratch_a, scratch_b)
        _ellipse_into(xb, xa, d, inv, co, ob, oa, False, v2, scratch_a, scratch_b)
        for c in range(2):
            s += min(v1[c] - offset, 0.0) ** 2 + min(v2[c] - offset, 0.0) ** 2
    return s


@nb.njit(**_JIT)
def pair_penalty(X, E, pairs, orient, ellipse, offset, OX, OE, opairs, oorient, obstacle_offset):
    """``sum min(l - offset, 0)^2`` per candidate and pair ``(nA, P)`` over steps 1..T and the tail states, for
    ``X: (nA, N, T+1, 4)``, ``E: (nA, N, J, 4)``; ``orient, ellipse`` as in ``linearize``; and per candidate and
    obstacle pair ``(nA, O)`` against the fixed trajectories ``OX, OE`` (``linearize``), counting ``l`` below
    ``obstacle_offset`` there."""
    nA = X.shape[0]
    P, n_obs = pairs.shape[0], opairs.shape[0]
    d = np.array([ellipse[0], ellipse[1]])
    inv = np.array([ellipse[2], ellipse[3]])
    co = ellipse[4]
    out = np.zeros((nA, P))
    out_o = np.zeros((nA, n_obs))
    v1, v2 = np.empty(2), np.empty(2)
    scratch_a, scratch_b = np.zeros((2, 4)), np.zeros((2, 4))
    # States farther apart than ``reach`` have l >= offset in both orders and add nothing (exact; most pairs of a
    # large group).
    reach = _clear_distance(d, inv, co, offset)
    reach2 = reach * reach if reach > 0.0 else 0.0
    reach_o = _clear_distance(d, inv, co, obstacle_offset)
    reach2_o = reach_o * reach_o if reach_o > 0.0 else 0.0
    for al in range(nA):
        for p in range(P):
            a, b = pairs[p, 0], pairs[p, 1]
            out[al, p] = _penalty_of(
                X[al, a], E[al, a], X[al, b], E[al, b], orient[a], orient[b], d, inv, co, offset, reach2, v1, v2,
                scratch_a, scratch_b,
            )  # fmt: skip
        for o in range(n_obs):
            a, m = opairs[o, 0], opairs[o, 1]
            out_o[al, o] = _penalty_of(
                X[al, a], E[al, a], OX[m], OE[m], orient[a], oorient[m], d, inv, co, obstacle_offset, reach2_o, v1, v2,
                scratch_a, scratch_b,
            )  # fmt: skip
    return out, out_o


@nb.njit(**_JIT)
def score_candidates(
    X,
    U,
    xy,
    yaw,
    v,
    steer,
    q,
    r,
    taus,
    decel,
    labels,
    pairs,
    pair_labels,
    n_groups,
    orient,
    ellipse,
    offset,
    OX,
    OE,
    opairs,
    oorient,
    obstacle_offset,
):
    """The line search's evaluation of candidate trajectories ``X: (nA, N, T+1, 4)``, ``U: (nA, N, T, 2)`` in one
    pass: the references at every state (``nearest_on_polylines``), the tracking cost (``ilqr.evaluate``, steering
    reference ``steer: (N, T)``), the
    braking tails (``tail_states``) and the collision penalty of ``pairs`` (``pair_penalty``), summed per group
    (``labels: (N,)``, ``pair_labels: (P,)``; footprint orientations ``orient: (N,)`` as in ``linearize``), with
    the penalty of the obstacle pairs ``opairs`` (against ``OX, OE``, ``linearize``; ``l`` below
    ``obstacle_offset`` counts) in the group of their car.
    Returns the cost ``(nA, N)``, its group sums ``(nA, G)``, the
    penalty's group sums ``(nA, G)``, the references ``foot (nA, N, T+1, 2)``, ``yaw``, ``v (nA, N, T+1)`` and the
    tails ``E (nA, N, J, 4)``, ``dE/dx_T (nA, N, J, 4, 4)``, which the next linearisation reuses."""
    nA, N, T1 = X.shape[0], X.shape[1], X.shape[2]
    nJ = taus.shape[0]
    cost = np.zeros((nA, N))
    cost_g = np.zeros((nA, n_groups))
    pen_g = np.zeros((nA, n_groups))
    E = np.empty((nA, N, nJ, 4))
    JE = np.empty((nA, N, nJ, 4, 4))
    owner = np.arange(N)
    points = X[..., :2].copy().reshape(nA * N * T1, 2)
    point_owner = (np.arange(nA * N * T1) // T1) % N
    f, fy, fvv = nearest_on_polylines(points, point_owner, xy, yaw, v)
    foot, fyaw, fv = f.reshape(nA, N, T1, 2), fy.reshape(nA, N, T1), fvv.reshape(nA, N, T1)
    for al in range(nA):
        for n in range(N):
            pos, speed, heading, inputs = 0.0, 0.0, 0.0, 0.0
            for t in range(T1):
                ex, ey = X[al, n, t, 0] - foot[al, n, t, 0], X[al, n, t, 1] - foot[al, n, t, 1]
                pos += q[0] * (ex**2 + ey**2)  # q[0] == q[1]: lateral distance squared
                speed += q[3] * (X[al, n, t, 3] - fv[al, n, t]) ** 2
                heading += q[2] * _wrap(X[al, n, t, 2] - fyaw[al, n, t]) ** 2
            for t in range(T1 - 1):
                inputs += r[0] * (U[al, n, t, 0] - steer[n, t]) ** 2 + r[1] * U[al, n, t, 1] ** 2
            cost[al, n] = pos + speed + heading + inputs
            cost_g[al, labels[n]] += cost[al, n]
        if nJ > 0:
            E[al], JE[al] = tail_states(X[al, :, T1 - 1].copy(), owner, xy, yaw, taus, decel)
    pen, pen_o = pair_penalty(X, E, pairs, orient, ellipse, offset, OX, OE, opairs, oorient, obstacle_offset)
    for al in range(nA):
        for p in range(pairs.shape[0]):
            pen_g[al, pair_labels[p]] += pen[al, p]
        for o in range(opairs.shape[0]):
            pen_g[al, labels[opairs[o, 0]]] += pen_o[al, o]
    return cost, cost_g, pen_g, foot, fyaw, fv, E, JE
