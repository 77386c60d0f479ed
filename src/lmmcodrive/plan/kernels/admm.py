"""The consensus ADMM's outer iteration (``plan.admm``), compiled: the linearisation (dynamics, cost model, input,
road, speed, pair and obstacle rows), the dual iterations, and the line search's scoring of candidates."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT, wrap
from lmmcodrive.plan.kernels.ellipse import clear_distance, ellipse_at, headings_cs, pair_penalty
from lmmcodrive.plan.kernels.lqr import lqr_forward_arc, riccati_factor_arc, riccati_solve_arc
from lmmcodrive.plan.kernels.model import feedback_rollout, jacobian_at
from lmmcodrive.plan.kernels.windows import nearest_on_polylines, nearest_piece_boxed, tail_states, vertex_boxes

#: State rows per vehicle and step: road left, road right, speed (``linearize``).
NR = 3


@nb.njit(inline="always", **JIT)
def _pair_rows(Xa, Ea, JEa, Xb, Eb, JEb, csa, csb, oa, ob, eps, both, d, inv, co, act, reach, Ga, Gb, kp, scratch,
               rows, acting_a, acting_b):  # fmt: skip
    """The ``R = T + J`` row blocks of one pair (``linearize``): car a's states ``Xa: (T+1, 4)``, tail ``Ea: (J,
    4)`` with Jacobians ``JEa: (J, 4, 4)``, the same of b; ``csa = (cos, sin, cos, sin)`` of a's headings at its
    states and tail states (``ellipse.headings_cs``), ``csb`` b's; into ``Ga, Gb: (R, 4, 4)``, ``kp: (R, 4)``.
    With ``both`` false, b is a fixed trajectory (an obstacle: ``linearize``'s ``OX``) and only a's rows are
    written (``Gb`` and ``acting_b`` are not touched). ``acting_a, acting_b: (R,)`` are set where a row block
    gets a nonzero entry (``_acting`` of the written arrays, without reading them again)."""
    T, nJ = Xa.shape[0] - 1, Ea.shape[0]
    cxa, sxa, cea, sea = csa
    cxb, sxb, ceb, seb = csb
    v1, v2, da1, db1, da2, db2 = scratch
    ga, gb, prev, closing = rows
    closing[:] = True
    for rr in range(T + nJ):
        if rr < T:
            ax, ay, bx, by = Xa[rr + 1, 0], Xa[rr + 1, 1], Xb[rr + 1, 0], Xb[rr + 1, 1]
        else:
            ax, ay, bx, by = Ea[rr - T, 0], Ea[rr - T, 1], Eb[rr - T, 0], Eb[rr - T, 1]
        if rr < T - 1 and (ax - bx) ** 2 + (ay - by) ** 2 > reach * reach:
            continue
        if rr < T:
            ca, sa, cb, sb = cxa[rr + 1], sxa[rr + 1], cxb[rr + 1], sxb[rr + 1]
        else:
            ca, sa, cb, sb = cea[rr - T], sea[rr - T], ceb[rr - T], seb[rr - T]
        ellipse_at(ax, ay, ca, sa, bx, by, cb, sb, d, inv, co, oa, ob, True, v1, da1, db1)  # a's circles, b's ellipse
        ellipse_at(bx, by, cb, sb, ax, ay, ca, sa, d, inv, co, ob, oa, True, v2, da2, db2)  # b's circles, a's ellipse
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
                if Ga[rr, row, i] != 0.0:
                    acting_a[rr] = True
                if both and Gb[rr, row, i] != 0.0:
                    acting_b[rr] = True


@nb.njit(**JIT)
def _linearize(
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
    each car's footprint orientation (+1, or -1 while it reverses: ``ellipse_into``) and ``knot: (N,)`` the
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
    ``ko: (O, R, 4)``. Returns those 15 arrays, and which of the pair and obstacle row blocks have a nonzero entry
    (``_acting``'s ``(P, 2, R)`` and ``(O, R)``, found as the rows are written)."""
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
    boxes = vertex_boxes(wxy)
    cx, sx = headings_cs(X)
    for n in range(N):
        hint = 0
        for t in range(T):
            jacobian_at(X[n, t, 3], cx[n, t], sx[n, t], U[n, t, 0], dt, L, A[n, t], B[n, t])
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
            lx[n, t, 2] = 2.0 * q[2] * wrap(X[n, t, 2] - yaw[n, t])
            lx[n, t, 3] = 2.0 * q[3] * (X[n, t, 3] - vref[n, t])
            lxx[n, t, 0, 0], lxx[n, t, 0, 1] = 2.0 * q[0] * nx * nx, 2.0 * q[0] * nx * ny
            lxx[n, t, 1, 0], lxx[n, t, 1, 1] = 2.0 * q[0] * ny * nx, 2.0 * q[0] * ny * ny
            lxx[n, t, 2, 2], lxx[n, t, 3, 3] = 2.0 * q[2], 2.0 * q[3]
            if t == 0:
                continue
            lateral = nx * ex + ny * ey
            lo, frac, _, _, hint = nearest_piece_boxed(foot[n, t, 0], foot[n, t, 1], wxy[n], boxes[n], hint)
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
    reach = clear_distance(d, inv, co, act)
    act_p = np.zeros((P, 2, R), dtype=np.bool_)
    act_o = np.zeros((n_obs, R), dtype=np.bool_)
    ce, se = headings_cs(E)
    for p in range(P):
        a, b = pairs[p, 0], pairs[p, 1]
        backing = knot[a] >= 0 and knot[a] == knot[b] and (orient[a] < 0.0 or orient[b] < 0.0)
        eps = relaxed if backing else eps_all
        _pair_rows(
            X[a], E[a], JE[a], X[b], E[b], JE[b], (cx[a], sx[a], ce[a], se[a]), (cx[b], sx[b], ce[b], se[b]),
            orient[a], orient[b], eps, True, d, inv, co, act, reach, Ga[p], Gb[p], kp[p], scratch, rows, act_p[p, 0],
            act_p[p, 1],
        )  # fmt: skip
    cox, sox = headings_cs(OX)
    coe, soe = headings_cs(OE)
    for o in range(n_obs):
        a, m = opairs[o, 0], opairs[o, 1]
        _pair_rows(
            X[a], E[a], JE[a], OX[m], OE[m], JE[a], (cx[a], sx[a], ce[a], se[a]), (cox[m], sox[m], coe[m], soe[m]),
            orient[a], oorient[m], eps_all, False, d, inv, co, act, reach, Go[o], Go[o], ko[o], scratch, rows,
            act_o[o], act_o[o],
        )  # fmt: skip
    return (A, B, lx, lxx, lu, luu, ku, ou, Gr, kr, Ga, Gb, kp, Go, ko), act_p, act_o


@nb.njit(**JIT)
def linearize(
    X, U, foot, yaw, vref, wxy, room, steer, orient, knot, pairs, E, JE, OX, OE, oorient, opairs, dt, L, limits, q, r,
    road, ellipse,
):  # fmt: skip
    """Every array of one outer iteration's linearisation (``admm.Linearization``), in one pass: ``_linearize``'s
    (its docstring has the arguments), without the acting row blocks ``outer_iteration`` takes from it."""
    lin, _, _ = _linearize(
        X, U, foot, yaw, vref, wxy, room, steer, orient, knot, pairs, E, JE, OX, OE, oorient, opairs, dt, L, limits,
        q, r, road, ellipse,
    )  # fmt: skip
    return lin


@nb.njit(**JIT)
def _acting(Ga, Gb, Go):
    """Which row blocks have a nonzero Jacobian entry: ``(P, 2, R)`` of the pair rows (side 0: ``Ga``, 1: ``Gb``)
    and ``(O, R)`` of the obstacle rows."""
    P, R = Ga.shape[0], Ga.shape[1]
    act_p = np.zeros((P, 2, R), dtype=np.bool_)
    act_o = np.zeros((Go.shape[0], R), dtype=np.bool_)
    for p in range(P):
        for rr in range(R):
            for row in range(4):
                for i in range(4):
                    if Ga[p, rr, row, i] != 0.0:
                        act_p[p, 0, rr] = True
                    if Gb[p, rr, row, i] != 0.0:
                        act_p[p, 1, rr] = True
    for o in range(Go.shape[0]):
        for rr in range(R):
            for row in range(4):
                for i in range(4):
                    if Go[o, rr, row, i] != 0.0:
                        act_o[o, rr] = True
    return act_p, act_o


@nb.njit(**JIT)
def admm_inner(lin, pairs, opairs, dual, sigma, rho, mu, iters):
    """``_admm_inner`` with the acting row blocks found from ``lin`` (``_acting``); see there."""
    act_p, act_o = _acting(lin[10], lin[11], lin[13])
    return _admm_inner(lin, act_p, act_o, pairs, opairs, dual, sigma, rho, mu, iters)


@nb.njit(**JIT)
def _admm_inner(lin, act_p, act_o, pairs, opairs, dual, sigma, rho, mu, iters):
    """``iters`` ADMM iterations (steps 2-5 of ``plan.admm``) of every vehicle, batched; the copies and multipliers
    ``dual = (yu, zu, su, yr, zr, sr, yp, zp, pp, sp, yo, zo, so)`` are updated in place. Obstacle rows
    (``opairs``, car first) are the car's own, like its input and road rows (``c = 1 / sigma``, no partner). The
    augmented Hessians do not change between iterations, so the Riccati matrix recursion runs once. Returns the
    last primal step ``dX, dU``, its feedback ``K, k`` and, per iteration, the consensus residual ``max |y_a -
    y_b|`` over pair rows and the dual residual ``sigma max |z - z_prev|``.

    A row block whose constraint rows are all zero this outer iteration (a pair step where the two cars are far
    apart: most of a large group's; ``act_p: (P, 2, R)``, ``act_o: (O, R)`` say which are not, as ``_acting``
    finds them) adds nothing through its Jacobian, so its products are skipped; its multipliers and copies are
    updated as before."""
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
                if not act_p[p, side, rr]:
                    continue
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
            if not act_o[o, rr]:
                continue
            st = min(rr + 1, T)
            for i in range(4):
                for j in range(4):
                    s = 0.0
                    for row in range(4):
                        s += Go[o, rr, row, i] * Go[o, rr, row, j]
                    lxx_a[n, st, i, j] += c * s
    K, inv_quu, qxu = riccati_factor_arc(A, B, lxx_a, luu_a, np.full(N, mu))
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
                    if not act_p[p, side, rr]:
                        for i in range(4):
                            lx_a[n, st, i] += 0.0  # what the zero rows add (a zero's sign, to the bit)
                        continue
                    for i in range(4):
                        s = 0.0
                        for row in range(4):
                            s += G[rr, row, i] * rp[p, side, rr, row]
                        lx_a[n, st, i] += cp * s
        for o in range(n_obs):
            n = opairs[o, 0]
            for rr in range(R):
                st = min(rr + 1, T)
                if not act_o[o, rr]:
                    for i in range(4):
                        lx_a[n, st, i] += 0.0
                    continue
                for i in range(4):
                    s = 0.0
                    for row in range(4):
                        s += Go[o, rr, row, i] * ro[o, rr, row]
                    lx_a[n, st, i] += c * s
        k = riccati_solve_arc(A, B, inv_quu, qxu, lx_a, lu_a)
        dX, dU = lqr_forward_arc(A, B, K, k)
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
                    acting = act_p[p, side, rr]
                    for row in range(4):
                        s = rp[p, side, rr, row]
                        if acting:
                            for i in range(4):
                                s += G[rr, row, i] * dX[n, st, i]
                        else:
                            s += 0.0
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
                    if act_o[o, rr]:
                        for i in range(4):
                            s += Go[o, rr, row, i] * dX[n, st, i]
                    else:
                        s += 0.0
                    yo[o, rr, row] = c * s
                    z = max(0.0, yo[o, rr, row] + so[o, rr, row] / sigma)
                    dz = max(dz, abs(z - zo[o, rr, row]))
                    zo[o, rr, row] = z
        cons[it] = gap
        dres[it] = sigma * dz
    return dX, dU, K, k, cons, dres


@nb.njit(**JIT)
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
                heading += q[2] * wrap(X[al, n, t, 2] - fyaw[al, n, t]) ** 2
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


@nb.njit(**JIT)
def _neg_part(k, z, half):
    """``(0.5 if half else 1) * np.minimum(k, 0.0) * (z == 0.0)`` of one row, numpy's way to the bit (NaN kept,
    the sign of a zero as numpy leaves it)."""
    m = k if (k <= 0.0 or k != k) else 0.0  # np.minimum(k, 0.0): k where k <= 0 or NaN
    if half:
        m = 0.5 * m
    return m * (1.0 if z == 0.0 else 0.0)


@nb.njit(**JIT)
def reset_multipliers(lin, dual, slack):
    """Start an outer iteration (``admm.DualState.reset_multipliers``), in place: ``p = 0``; ``s = 0``, or with
    ``slack`` each row's slack ``min(k, 0)`` where its copy ``z`` is zero (halved between the two holders of a pair
    row) and ``y = z``. Written as loops over the rows: the array expressions made a temporary per pair and side,
    a tenth of an outer iteration for 16 cars."""
    ku, kr, kp, ko = lin[6], lin[9], lin[12], lin[14]
    yu, zu, su, yr, zr, sr, yp, zp, pp, sp, yo, zo, so = dual
    pp[:] = 0.0
    if not slack:
        su[:] = 0.0
        sr[:] = 0.0
        sp[:] = 0.0
        so[:] = 0.0
        return
    N, T = ku.shape[0], ku.shape[1]
    for n in range(N):
        for t in range(T):
            for i in range(ku.shape[2]):
                su[n, t, i] = _neg_part(ku[n, t, i], zu[n, t, i], False)
                yu[n, t, i] = zu[n, t, i]
            for i in range(kr.shape[2]):
                sr[n, t, i] = _neg_part(kr[n, t, i], zr[n, t, i], False)
                yr[n, t, i] = zr[n, t, i]
    for p in range(kp.shape[0]):
        for side in range(2):
            for rr in range(kp.shape[1]):
                for row in range(kp.shape[2]):
                    sp[p, side, rr, row] = _neg_part(kp[p, rr, row], zp[p, side, rr, row], True)
                    yp[p, side, rr, row] = zp[p, side, rr, row]
    for o in range(ko.shape[0]):
        for rr in range(ko.shape[1]):
            for row in range(ko.shape[2]):
                so[o, rr, row] = _neg_part(ko[o, rr, row], zo[o, rr, row], False)
                yo[o, rr, row] = zo[o, rr, row]


@nb.njit(inline="always", **JIT)
def outer_iteration(X, U, refs, tails, window, pairs, obstacles, dual, model, weights, settings, groups):
    """One ADMM outer iteration of every vehicle (``plan.admm.solve``), in one call: linearise around ``(X, U)``
    (``linearize``), reset the multipliers (``reset_multipliers``), run the dual iterations (``admm_inner``; ``dual``
    is updated in place), roll the feedback out for every step size (``model.feedback_rollout``) and score the
    candidates (``score_candidates``).

    ``refs = (foot, yaw, v_ref)`` and ``tails = (E, dE/dx_T)`` of ``X``; ``window = (xy, yaw, v, room, steer,
    orient, knot)`` the reference windows; ``obstacles = (OX, OE, orient, pairs)``; ``model = (dt, L, limits)``
    with ``limits`` as in ``linearize``; ``weights = (q, r)``; ``settings = (road, ellipse, sigma, rho, mu, iters,
    slack, alphas, taus, decel, offset, obstacle_offset)``; ``groups = (labels, group_pairs, pair_labels,
    n_groups)``. Returns the candidates ``Xn, Un``, the residuals of each dual iteration ``cons, dres`` and
    ``score_candidates``'s arrays."""
    foot, fyaw, fv = refs
    E, JE = tails
    wxy, wyaw, wv, room, steer, orient, knot = window
    OX, OE, oorient, opairs = obstacles
    dt, L, limits = model
    q, r = weights
    road, ellipse, sigma, rho, mu, iters, slack, alphas, taus, decel, offset, obstacle_offset = settings
    labels, group_pairs, pair_labels, n_groups = groups
    lin, act_p, act_o = _linearize(
        X, U, foot, fyaw, fv, wxy, room, steer, orient, knot, pairs, E, JE, OX, OE, oorient, opairs, dt, L, limits,
        q, r, road, ellipse,
    )  # fmt: skip
    reset_multipliers(lin, dual, slack)
    _, _, K, k, cons, dres = _admm_inner(lin, act_p, act_o, pairs, opairs, dual, sigma, rho, mu, iters)
    Xn, Un = feedback_rollout(X, U, K, k, alphas, dt, L, limits[0], limits[1], limits[2])
    scored = score_candidates(
        Xn, Un, wxy, wyaw, wv, steer, q, r, taus, decel, labels, group_pairs, pair_labels, n_groups, orient, ellipse,
        offset, OX, OE, opairs, oorient, obstacle_offset,
    )  # fmt: skip
    return Xn, Un, cons, dres, scored


@nb.njit(**JIT)
def _before(pa, ca, pb, cb):
    """Whether candidate a (penalty ``pa`` rounded, cost ``ca``) ranks before b: smaller penalty, then smaller
    cost; NaN ranks last (``numpy.lexsort``'s order)."""
    if pa != pb:
        return pa < pb or (pb != pb and pa == pa)
    return ca < cb or (cb != cb and ca == ca)


@nb.njit(inline="always", **JIT)
def outer_loop(X, U, refs, tails, window, pairs, obstacles, dual, model, weights, settings, groups, state, rule):
    """Outer iterations (``outer_iteration``) with the line search's choice and the stopping rule of
    ``plan.admm.solve``, until every group has stopped or one of the working set's groups stops (the caller then
    retires it). ``state = (J, penalty, active, converged, outer)`` per group is updated in place; ``rule =
    (min_outer, max_outer, tol, penalty_per_vehicle)``; ``size`` per group is ``groups``' label count. Each group
    takes the step size of smallest collision penalty (rounded to 1e-12), then smallest cost. Returns ``X, U,
    refs, tails`` of the chosen candidates, the residuals of every dual iteration, and the outer iterations run."""
    Jg, penalty_g, active, converged, outer = state
    min_outer, max_outer, tol, per_vehicle = rule
    labels, n_groups = groups[0], groups[3]
    N = X.shape[0]
    size = np.zeros(n_groups)
    for n in range(N):
        size[labels[n]] += 1.0
    cons_all = np.zeros(0)
    dres_all = np.zeros(0)
    runs = 0
    while True:
        Xn, Un, cons, dres, scored = outer_iteration(
            X, U, refs, tails, window, pairs, obstacles, dual, model, weights, settings, groups
        )
        runs += 1
        cons_all = np.concatenate((cons_all, cons))
        dres_all = np.concatenate((dres_all, dres))
        cost_g, pen_g, foot, fyaw, fv, E, JE = (
            scored[1],
            scored[2],
            scored[3],
            scored[4],
            scored[5],
            scored[6],
            scored[7],
        )
        nA = pen_g.shape[0]
        rounded = np.empty_like(pen_g)
        np.round(pen_g, 12, rounded)
        order = np.zeros(n_groups, dtype=np.int64)
        for g in range(n_groups):
            for a in range(1, nA):
                b = order[g]
                if _before(rounded[a, g], cost_g[a, g], rounded[b, g], cost_g[b, g]):
                    order[g] = a
        X = np.empty_like(X)
        U = np.empty_like(U)
        foot_n, fyaw_n, fv_n = np.empty_like(refs[0]), np.empty_like(refs[1]), np.empty_like(refs[2])
        E_n, JE_n = np.empty_like(tails[0]), np.empty_like(tails[1])
        for n in range(N):
            a = order[labels[n]]
            X[n], U[n] = Xn[a, n], Un[a, n]
            foot_n[n], fyaw_n[n], fv_n[n] = foot[a, n], fyaw[a, n], fv[a, n]
            E_n[n], JE_n[n] = E[a, n], JE[a, n]
        refs = (foot_n, fyaw_n, fv_n)
        tails = (E_n, JE_n)
        for g in range(n_groups):
            J_new, pen_new = cost_g[order[g], g], pen_g[order[g], g]
            rel = abs(Jg[g] - J_new) / max(abs(Jg[g]), 1e-9)
            if active[g]:
                outer[g] += 1
                ok = outer[g] >= min_outer and rel < tol and pen_new < per_vehicle * size[g]
                converged[g] = converged[g] or ok
                Jg[g], penalty_g[g] = J_new, pen_new
                if ok or outer[g] >= max_outer:
                    active[g] = False
        stopped = False
        for n in range(N):
            if not active[labels[n]]:
                stopped = True
                break
        if stopped:
            return X, U, refs, tails, cons_all, dres_all, runs


@nb.njit(**JIT)
def _rows_of(a, keep):
    """``a[keep]`` along the first axis (a C-contiguous copy)."""
    return a[keep].copy()


@nb.njit(**JIT)
def _kept_pairs(pairs, keep, remap, both):
    """The rows of ``pairs: (P, 2)`` whose first vehicle is kept, in their order, that vehicle renumbered by
    ``remap`` and, with ``both``, the second too (a pair of two vehicles; else the second is an obstacle's index).
    The dual state's pair and obstacle rows are taken in the same order."""
    out = pairs[keep[pairs[:, 0]]].copy()
    out[:, 0] = remap[out[:, 0]]
    if both:
        out[:, 1] = remap[out[:, 1]]
    return out


@nb.njit(**JIT)
def solve_groups(X, U, window, pairs, labels, group_pairs, n_groups, obstacles, model, weights, settings, rule):
    """``plan.admm.solve`` from the rolled-out start ``X, U`` of the working set, its coupled ``pairs``, component
    ``labels`` (0..n_groups-1) and ``group_pairs`` (every pair of one component), in one call: the dual state at
    zero, the start's scoring (``score_candidates``), then ``outer_loop`` until every component has stopped,
    retiring each that stops from the working set (its rows, pairs, obstacle pairs, dual rows and windows), so
    the others' iterations cost what they would alone. ``window, obstacles, model, weights, settings`` as in
    ``outer_iteration`` (C-contiguous arrays), ``rule`` as in ``outer_loop``.

    Returns the plans ``X, U`` of every vehicle, the residuals of every dual iteration, the outer iterations run
    and, per component, the tracking cost, the collision penalty, whether it converged and its outer
    iterations."""
    OX, OE, oorient, opairs = obstacles
    q, r = weights
    ellipse, taus, decel, offset, obstacle_offset = settings[1], settings[8], settings[9], settings[10], settings[11]
    wxy, wyaw, wv, room, steer, orient, knot = window
    N, T = U.shape[0], U.shape[1]
    R, P, n_obs = T + taus.shape[0], pairs.shape[0], opairs.shape[0]
    dual = (
        np.zeros((N, T, 4)), np.zeros((N, T, 4)), np.zeros((N, T, 4)),
        np.zeros((N, T, NR)), np.zeros((N, T, NR)), np.zeros((N, T, NR)),
        np.zeros((P, 2, R, 4)), np.zeros((P, 2, R, 4)), np.zeros((P, 2, R, 4)), np.zeros((P, 2, R, 4)),
        np.zeros((n_obs, R, 4)), np.zeros((n_obs, R, 4)), np.zeros((n_obs, R, 4)),
    )  # fmt: skip
    scored = score_candidates(
        X.reshape((1, N, T + 1, 4)), U.reshape((1, N, T, 2)), wxy, wyaw, wv, steer, q, r, taus, decel, labels,
        group_pairs, labels[group_pairs[:, 0]], n_groups, orient, ellipse, offset, OX, OE, opairs, oorient,
        obstacle_offset,
    )  # fmt: skip
    Jg, penalty_g = scored[1][0].copy(), scored[2][0].copy()
    refs = (scored[3][0].copy(), scored[4][0].copy(), scored[5][0].copy())
    tails = (scored[6][0].copy(), scored[7][0].copy())
    active = np.ones(n_groups, dtype=np.bool_)
    converged = np.zeros(n_groups, dtype=np.bool_)
    outer = np.zeros(n_groups, dtype=np.int64)
    state = (Jg, penalty_g, active, converged, outer)
    X_out, U_out = X.copy(), U.copy()
    work = np.arange(N)
    cons_all = np.zeros(0)
    dres_all = np.zeros(0)
    runs = 0
    while active.any():
        groups = (labels, group_pairs, labels[group_pairs[:, 0]], n_groups)
        X, U, refs, tails, cons, dres, ran = outer_loop(
            X, U, refs, tails, window, pairs, obstacles, dual, model, weights, settings, groups, state, rule
        )
        runs += ran
        cons_all = np.concatenate((cons_all, cons))
        dres_all = np.concatenate((dres_all, dres))
        keep = active[labels]
        if keep.all():
            continue
        for i in np.flatnonzero(~keep):  # retire the components that stopped
            X_out[work[i]], U_out[work[i]] = X[i], U[i]
        if not keep.any():  # all stopped: nothing left to carry on with
            break
        remap = np.cumsum(keep.astype(np.int64)) - 1
        pair_keep, obstacle_keep = keep[pairs[:, 0]], keep[opairs[:, 0]]
        dual = (
            _rows_of(dual[0], keep), _rows_of(dual[1], keep), _rows_of(dual[2], keep),
            _rows_of(dual[3], keep), _rows_of(dual[4], keep), _rows_of(dual[5], keep),
            _rows_of(dual[6], pair_keep), _rows_of(dual[7], pair_keep), _rows_of(dual[8], pair_keep),
            _rows_of(dual[9], pair_keep),
            _rows_of(dual[10], obstacle_keep), _rows_of(dual[11], obstacle_keep), _rows_of(dual[12], obstacle_keep),
        )  # fmt: skip
        opairs = _kept_pairs(opairs, keep, remap, False)
        obstacles = (OX, OE, oorient, opairs)
        pairs = _kept_pairs(pairs, keep, remap, True)
        group_pairs = _kept_pairs(group_pairs, keep, remap, True)
        X, U, labels, work = _rows_of(X, keep), _rows_of(U, keep), _rows_of(labels, keep), _rows_of(work, keep)
        refs = (_rows_of(refs[0], keep), _rows_of(refs[1], keep), _rows_of(refs[2], keep))
        tails = (_rows_of(tails[0], keep), _rows_of(tails[1], keep))
        wxy, wyaw, wv = _rows_of(wxy, keep), _rows_of(wyaw, keep), _rows_of(wv, keep)
        room, steer = _rows_of(room, keep), _rows_of(steer, keep)
        orient, knot = _rows_of(orient, keep), _rows_of(knot, keep)
        window = (wxy, wyaw, wv, room, steer, orient, knot)
    return X_out, U_out, cons_all, dres_all, runs, Jg, penalty_g, converged, outer
