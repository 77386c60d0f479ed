"""Compiled inner loops (numba): the LQR matrix and vector recursions, the LQR forward pass and the clipped
closed-loop rollout.

These are the per-step loops of the iLQR and ADMM solvers. Written with numpy, each step of each loop is a handful
of calls on arrays of 4 x 4 matrices, and Python's call overhead, not arithmetic, set the solvers' speed. The
functions here take the same stacked arrays (vehicles first, then time) and return the same results; the callers in
``ilqr`` and ``admm`` keep their signatures. Compiled on first use and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

_JIT = {"cache": True, "nogil": True, "fastmath": False}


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
def _step_into(x, u0, u1, dt, L, out):
    v = x[3]
    sd, cd = np.sin(u0), np.cos(u0)
    q = np.sqrt(max(L * L - (dt * v * sd) ** 2, 1e-9))
    b = L + dt * v * cd - q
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
        px, py = points[m, 0], points[m, 1]
        best, bi = np.inf, 0
        for w in range(W):
            d = (px - xy[n, w, 0]) ** 2 + (py - xy[n, w, 1]) ** 2
            if d < best:
                best, bi = d, w
        bd = np.inf
        for lo in (max(bi - 1, 0), bi):
            hi = min(lo + 1, W - 1)
            ax, ay = xy[n, lo, 0], xy[n, lo, 1]
            bx, by = xy[n, hi, 0] - ax, xy[n, hi, 1] - ay
            t = ((px - ax) * bx + (py - ay) * by) / max(bx * bx + by * by, 1e-12)
            t = min(max(t, 0.0), 1.0)
            fx, fy = ax + t * bx, ay + t * by
            d = (px - fx) ** 2 + (py - fy) ** 2
            if d < bd:  # strictly closer: the earlier piece wins ties
                bd = d
                foot[m, 0], foot[m, 1] = fx, fy
                fyaw[m] = yaw[n, lo]
                fv[m] = v[n, lo] + t * (v[n, hi] - v[n, lo])
    return foot, fyaw, fv


@nb.njit(**_JIT)
def ellipse_rows(xa, xb, d, inv, center_offset, gradients):
    """``l`` of vehicle a's circles (offsets ``d: (2,)``) against b's ellipse (inverse semi-axes ``inv: (2,)``,
    centred ``center_offset`` ahead of b) for states ``xa, xb: (M, 4)``: ``l: (M, 2)`` and, if ``gradients``, the
    gradients ``dla, dlb: (M, 2, 4)`` (else empty arrays). See ``plan.collision``."""
    M = xa.shape[0]
    value = np.empty((M, 2))
    G = M if gradients else 0
    dla = np.zeros((G, 2, 4))
    dlb = np.zeros((G, 2, 4))
    for m in range(M):
        ca, sa = np.cos(xa[m, 2]), np.sin(xa[m, 2])
        cb, sb = np.cos(xb[m, 2]), np.sin(xb[m, 2])
        mx = xb[m, 0] + center_offset * cb
        my = xb[m, 1] + center_offset * sb
        for c in range(2):
            dx = xa[m, 0] + d[c] * ca - mx
            dy = xa[m, 1] + d[c] * sa - my
            lx = cb * dx + sb * dy
            ly = -sb * dx + cb * dy
            ex, ey = lx * inv[0], ly * inv[1]
            norm = max(np.sqrt(ex * ex + ey * ey), 1e-9)
            value[m, c] = norm - 1.0
            if gradients:
                gx, gy = ex / norm * inv[0], ey / norm * inv[1]
                gdx = gx * cb - gy * sb
                gdy = gx * sb + gy * cb
                dla[m, c, 0], dla[m, c, 1] = gdx, gdy
                dla[m, c, 2] = d[c] * (-gdx * sa + gdy * ca)
                dlb[m, c, 0], dlb[m, c, 1] = -gdx, -gdy
                dm = center_offset * (gdx * sb - gdy * cb)
                dr = gx * (-sb * dx + cb * dy) + gy * (-cb * dx - sb * dy)
                dlb[m, c, 2] = dm + dr
    return value, dla, dlb


@nb.njit(**_JIT)
def add_pair_terms(Ga, Gb, rp, pairs, c, lx, lxx):
    """Add every pair side's augmented terms to its holder: ``c G' r`` to ``lx[:, 1:]`` and ``c G' G`` to
    ``lxx[:, 1:]`` (``Ga, Gb: (P, T, 4, 4)``, ``rp: (P, 2, T, 4)``, ``pairs: (P, 2)``), in place."""
    P, T = Ga.shape[0], Ga.shape[1]
    for p in range(P):
        for side in range(2):
            G = Ga[p] if side == 0 else Gb[p]
            n = pairs[p, side]
            for t in range(T):
                for i in range(4):
                    s = 0.0
                    for r in range(4):
                        s += G[t, r, i] * rp[p, side, t, r]
                    lx[n, t + 1, i] += c * s
                    for j in range(4):
                        s = 0.0
                        for r in range(4):
                            s += G[t, r, i] * G[t, r, j]
                        lxx[n, t + 1, i, j] += c * s


@nb.njit(**_JIT)
def pair_copies(Ga, Gb, rp, pairs, dX, c):
    """The pair rows' new copies ``y = c (r + G dx)``: ``(P, 2, T, 4)``."""
    P, T = Ga.shape[0], Ga.shape[1]
    y = np.empty((P, 2, T, 4))
    for p in range(P):
        for side in range(2):
            G = Ga[p] if side == 0 else Gb[p]
            n = pairs[p, side]
            for t in range(T):
                for r in range(4):
                    s = rp[p, side, t, r]
                    for i in range(4):
                        s += G[t, r, i] * dX[n, t + 1, i]
                    y[p, side, t, r] = c * s
    return y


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
