"""The LQR recursions, compiled: the matrix recursion (gains and the factors the vector pass reuses), the vector
recursion (feed-forward terms), the linear forward pass, and the full Riccati backward pass of iLQR; and the first
three for the exact-arc model's sparse Jacobians (``*_arc``, the ADMM's: the same numbers, less work)."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT


@nb.njit(inline="always", **JIT)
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


@nb.njit(inline="always", **JIT)
def _gains_into(q00, q01, q10, q11, Qxx, Qux, K, inv_quu, qxu, V):
    """One step's end of the matrix recursion (``riccati_factor``): from the regularised ``Q_uu`` entries, ``Q_xx``
    and ``Q_ux``, the gains ``K: (2, 4)``, ``Q_uu^-1: (2, 2)``, ``Q_xu: (4, 2)`` and the next ``V`` (symmetrised),
    in place."""
    det = q00 * q11 - q01 * q10
    i00, i01, i10, i11 = q11 / det, -q01 / det, -q10 / det, q00 / det
    inv_quu[0, 0], inv_quu[0, 1] = i00, i01
    inv_quu[1, 0], inv_quu[1, 1] = i10, i11
    for j in range(4):
        K[0, j] = -(i00 * Qux[0, j] + i01 * Qux[1, j])
        K[1, j] = -(i10 * Qux[0, j] + i11 * Qux[1, j])
        qxu[j, 0] = Qux[0, j]
        qxu[j, 1] = Qux[1, j]
    for i in range(4):
        for j in range(4):
            V[i, j] = Qxx[i, j] + Qux[0, i] * K[0, j] + Qux[1, i] * K[1, j]
    for i in range(4):
        for j in range(i + 1, 4):
            s = 0.5 * (V[i, j] + V[j, i])
            V[i, j] = s
            V[j, i] = s


@nb.njit(**JIT)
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
            _gains_into(q00 + mu[n], q01, q10, q11 + mu[n], Qxx, Qux, K[n, t], inv_quu[n, t], qxu[n, t], V)
    return K, inv_quu, qxu


@nb.njit(**JIT)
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


@nb.njit(**JIT)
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


@nb.njit(inline="always", **JIT)
def _value_step_into(q00, q01, q10, q11, mu, qu0, qu1, Qx, Qxx, Qux, K, k, Vx, Vxx, nV):
    """One step's end of iLQR's backward pass (``backward_pass``): the gains ``K: (2, 4)`` and ``k: (2,)`` from
    ``Q_uu + mu I`` and the value function ``Vx``, ``Vxx`` of the step before (with the unregularised ``Q_uu``),
    in place; ``nV`` is scratch."""
    r00, r11 = q00 + mu, q11 + mu
    det = r00 * r11 - q01 * q10
    i00, i01, i10, i11 = r11 / det, -q01 / det, -q10 / det, r00 / det
    for j in range(4):
        K[0, j] = -(i00 * Qux[0, j] + i01 * Qux[1, j])
        K[1, j] = -(i10 * Qux[0, j] + i11 * Qux[1, j])
    k0 = -(i00 * qu0 + i01 * qu1)
    k1 = -(i10 * qu0 + i11 * qu1)
    k[0], k[1] = k0, k1
    # V_x = Q_x + K' (Q_uu k + Q_u) + Q_ux' k
    w0 = q00 * k0 + q01 * k1 + qu0
    w1 = q10 * k0 + q11 * k1 + qu1
    for i in range(4):
        Vx[i] = Qx[i] + K[0, i] * w0 + K[1, i] * w1 + Qux[0, i] * k0 + Qux[1, i] * k1
    # V_xx = Q_xx + K' Q_uu K + K' Q_ux + Q_ux' K, symmetrised
    for i in range(4):
        for j in range(4):
            a0 = q00 * K[0, j] + q01 * K[1, j]
            a1 = q10 * K[0, j] + q11 * K[1, j]
            s = Qxx[i, j] + K[0, i] * a0 + K[1, i] * a1
            s += K[0, i] * Qux[0, j] + K[1, i] * Qux[1, j]
            s += Qux[0, i] * K[0, j] + Qux[1, i] * K[1, j]
            nV[i, j] = s
    for i in range(4):
        for j in range(4):
            Vxx[i, j] = 0.5 * (nV[i, j] + nV[j, i])


@nb.njit(**JIT)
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
            _value_step_into(q00, q01, q10, q11, mu[n], qu0, qu1, Qx, Qxx, Qux, K[n, t], k[n, t], Vx, Vxx, nV)
    return K, k


@nb.njit(inline="always", **JIT)
def _q_terms_arc(V, At, Bt, lxx_t, luu_t, VA, VB, Qxx, Qux):
    """``_q_terms`` for the exact-arc model's Jacobians (``riccati_factor_arc``): the same sums in the same order
    without the products by ``A``'s and ``B``'s exact zeros and ones."""
    a02, a12, a03, a13, a23 = At[0, 2], At[1, 2], At[0, 3], At[1, 3], At[2, 3]
    b00, b10, b20, b31 = Bt[0, 0], Bt[1, 0], Bt[2, 0], Bt[3, 1]
    for i in range(4):
        VA[i, 0] = 0.0 + V[i, 0]
        VA[i, 1] = 0.0 + V[i, 1]
        VA[i, 2] = ((0.0 + V[i, 0] * a02) + V[i, 1] * a12) + V[i, 2]
        VA[i, 3] = (((0.0 + V[i, 0] * a03) + V[i, 1] * a13) + V[i, 2] * a23) + V[i, 3]
        VB[i, 0] = ((0.0 + V[i, 0] * b00) + V[i, 1] * b10) + V[i, 2] * b20
        VB[i, 1] = 0.0 + V[i, 3] * b31
    for j in range(4):
        Qxx[0, j] = lxx_t[0, j] + VA[0, j]
        Qxx[1, j] = lxx_t[1, j] + VA[1, j]
        Qxx[2, j] = ((lxx_t[2, j] + a02 * VA[0, j]) + a12 * VA[1, j]) + VA[2, j]
        Qxx[3, j] = (((lxx_t[3, j] + a03 * VA[0, j]) + a13 * VA[1, j]) + a23 * VA[2, j]) + VA[3, j]
        Qux[0, j] = ((0.0 + b00 * VA[0, j]) + b10 * VA[1, j]) + b20 * VA[2, j]
        Qux[1, j] = 0.0 + b31 * VA[3, j]
    q00 = ((luu_t[0, 0] + b00 * VB[0, 0]) + b10 * VB[1, 0]) + b20 * VB[2, 0]
    q01 = ((luu_t[0, 1] + b00 * VB[0, 1]) + b10 * VB[1, 1]) + b20 * VB[2, 1]
    q10 = luu_t[1, 0] + b31 * VB[3, 0]
    q11 = luu_t[1, 1] + b31 * VB[3, 1]
    return q00, q01, q10, q11


@nb.njit(**JIT)
def riccati_factor_arc(A, B, lxx, luu, mu):
    """``riccati_factor`` for the exact-arc model's Jacobians (``model.jacobian_into``: ``A`` the identity but
    for ``A[0:2, 2]`` and ``A[0:3, 3]``, ``B``'s entries ``B[0:3, 0]`` and ``B[3, 1]``): the same sums in the same
    order with the products by those exact zeros and ones left out, so the same numbers to the bit (tested) in half
    the time. Only for such ``A, B``."""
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
            q00, q01, q10, q11 = _q_terms_arc(V, A[n, t], B[n, t], lxx[n, t], luu[n, t], VA, VB, Qxx, Qux)
            _gains_into(q00 + mu[n], q01, q10, q11 + mu[n], Qxx, Qux, K[n, t], inv_quu[n, t], qxu[n, t], V)
    return K, inv_quu, qxu


@nb.njit(**JIT)
def riccati_solve_arc(A, B, inv_quu, qxu, lx, lu):
    """``riccati_solve`` for the exact-arc model's Jacobians (``riccati_factor_arc``)."""
    N, T = lu.shape[0], lu.shape[1]
    k = np.empty((N, T, 2))
    for n in range(N):
        v0, v1, v2, v3 = lx[n, T, 0], lx[n, T, 1], lx[n, T, 2], lx[n, T, 3]
        for t in range(T - 1, -1, -1):
            At, Bt = A[n, t], B[n, t]
            g0 = ((lu[n, t, 0] + Bt[0, 0] * v0) + Bt[1, 0] * v1) + Bt[2, 0] * v2
            g1 = lu[n, t, 1] + Bt[3, 1] * v3
            k0 = -(inv_quu[n, t, 0, 0] * g0 + inv_quu[n, t, 0, 1] * g1)
            k1 = -(inv_quu[n, t, 1, 0] * g0 + inv_quu[n, t, 1, 1] * g1)
            k[n, t, 0], k[n, t, 1] = k0, k1
            s0 = lx[n, t, 0] + qxu[n, t, 0, 0] * k0 + qxu[n, t, 0, 1] * k1
            s1 = lx[n, t, 1] + qxu[n, t, 1, 0] * k0 + qxu[n, t, 1, 1] * k1
            s2 = lx[n, t, 2] + qxu[n, t, 2, 0] * k0 + qxu[n, t, 2, 1] * k1
            s3 = lx[n, t, 3] + qxu[n, t, 3, 0] * k0 + qxu[n, t, 3, 1] * k1
            n0 = s0 + v0
            n1 = s1 + v1
            n2 = ((s2 + At[0, 2] * v0) + At[1, 2] * v1) + v2
            n3 = (((s3 + At[0, 3] * v0) + At[1, 3] * v1) + At[2, 3] * v2) + v3
            v0, v1, v2, v3 = n0, n1, n2, n3
    return k


@nb.njit(**JIT)
def lqr_forward_arc(A, B, K, k):
    """``lqr_forward`` for the exact-arc model's Jacobians (``riccati_factor_arc``)."""
    N, T = k.shape[0], k.shape[1]
    dX = np.zeros((N, T + 1, 4))
    dU = np.empty((N, T, 2))
    for n in range(N):
        x0 = x1 = x2 = x3 = 0.0
        for t in range(T):
            Kt = K[n, t]
            u0 = (((k[n, t, 0] + Kt[0, 0] * x0) + Kt[0, 1] * x1) + Kt[0, 2] * x2) + Kt[0, 3] * x3
            u1 = (((k[n, t, 1] + Kt[1, 0] * x0) + Kt[1, 1] * x1) + Kt[1, 2] * x2) + Kt[1, 3] * x3
            dU[n, t, 0], dU[n, t, 1] = u0, u1
            At, Bt = A[n, t], B[n, t]
            y0 = ((Bt[0, 0] * u0 + x0) + At[0, 2] * x2) + At[0, 3] * x3
            y1 = ((Bt[1, 0] * u0 + x1) + At[1, 2] * x2) + At[1, 3] * x3
            y2 = (Bt[2, 0] * u0 + x2) + At[2, 3] * x3
            y3 = Bt[3, 1] * u1 + x3
            dX[n, t + 1, 0], dX[n, t + 1, 1], dX[n, t + 1, 2], dX[n, t + 1, 3] = y0, y1, y2, y3
            x0, x1, x2, x3 = y0, y1, y2, y3
    return dX, dU


@nb.njit(**JIT)
def backward_pass_arc(A, B, lx, lxx, lu, luu, mu):
    """``backward_pass`` for the exact-arc model's Jacobians (``riccati_factor_arc``), iLQR's."""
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
            Qx[0] = lx[n, t, 0] + Vx[0]
            Qx[1] = lx[n, t, 1] + Vx[1]
            Qx[2] = ((lx[n, t, 2] + At[0, 2] * Vx[0]) + At[1, 2] * Vx[1]) + Vx[2]
            Qx[3] = (((lx[n, t, 3] + At[0, 3] * Vx[0]) + At[1, 3] * Vx[1]) + At[2, 3] * Vx[2]) + Vx[3]
            qu0 = ((lu[n, t, 0] + Bt[0, 0] * Vx[0]) + Bt[1, 0] * Vx[1]) + Bt[2, 0] * Vx[2]
            qu1 = lu[n, t, 1] + Bt[3, 1] * Vx[3]
            q00, q01, q10, q11 = _q_terms_arc(Vxx, At, Bt, lxx[n, t], luu[n, t], VA, VB, Qxx, Qux)
            _value_step_into(q00, q01, q10, q11, mu[n], qu0, qu1, Qx, Qxx, Qux, K[n, t], k[n, t], Vx, Vxx, nV)
    return K, k
