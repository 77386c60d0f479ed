"""The collision rows (``plan.collision``), compiled: a car's two circles against another's ellipse, their
gradients, and the collision penalty of pairs of trajectories."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT


@nb.njit(**JIT)
def clear_distance(d, inv, center_offset, level):
    """Rear-axle distance beyond which both orders of a pair have ``l >= level``: ``l >= |c_a - m_b| / a - 1``
    (``a`` the semi-major axis) and ``|c_a - m_b| >= |p_a - p_b| - max|d| - |center_offset|``. Negative when
    ``level <= -1`` (``l >= -1`` always)."""
    return (1.0 + level) / min(inv[0], inv[1]) + max(abs(d[0]), abs(d[1])) + abs(center_offset)


@nb.njit(**JIT)
def ellipse_into(xa, xb, d, inv, center_offset, oa, ob, gradients, value, dla, dlb):
    """``l`` of a's two circles against b's ellipse for single states ``xa, xb: (4,)`` into ``value: (2,)`` and,
    if ``gradients``, the gradients into ``dla, dlb: (2, 4)`` (only position and heading entries are written).
    ``oa, ob`` (+1 or -1) orient each car's footprint along its state's heading: -1 for a car whose state is
    flipped while it reverses (``RefWindow.orient``), so its circles and ellipse centre lie behind the state."""
    ellipse_at(
        xa[0], xa[1], np.cos(xa[2]), np.sin(xa[2]), xb[0], xb[1], np.cos(xb[2]), np.sin(xb[2]), d, inv,
        center_offset, oa, ob, gradients, value, dla, dlb,
    )  # fmt: skip


@nb.njit(**JIT)
def headings_cs(X):
    """The cosine and sine of the heading of every state of ``X: (..., 4)``: arrays of ``X``'s shape less its last
    axis, for ``ellipse_at`` (a state meets many others: its heading's trigonometry is taken once)."""
    heading = X[..., 2]
    return np.cos(heading), np.sin(heading)


@nb.njit(inline="always", **JIT)
def ellipse_at(ax, ay, ca, sa, bx, by, cb, sb, d, inv, center_offset, oa, ob, gradients, value, dla, dlb):
    """``ellipse_into`` of the rear axles ``(ax, ay)``, ``(bx, by)`` with the cosine and sine of each heading given
    (``headings_cs``): the same numbers. Scalars, not rows of the state arrays: in the pair loops a view of a row
    costs more than the row's arithmetic (its reference count is taken and given back)."""
    center_offset = center_offset * ob
    mx = bx + center_offset * cb
    my = by + center_offset * sb
    for c in range(2):
        dc = d[c] * oa
        dx = ax + dc * ca - mx
        dy = ay + dc * sa - my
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


@nb.njit(**JIT)
def ellipse_rows(xa, xb, d, inv, center_offset, oa, ob, gradients):
    """``l`` of vehicle a's circles (offsets ``d: (2,)``) against b's ellipse (inverse semi-axes ``inv: (2,)``,
    centred ``center_offset`` ahead of b) for states ``xa, xb: (M, 4)`` with footprint orientations ``oa, ob:
    (M,)`` (``ellipse_into``): ``l: (M, 2)`` and, if ``gradients``, the gradients ``dla, dlb: (M, 2, 4)`` (else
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
            ellipse_into(xa[m], xb[m], d, inv, center_offset, oa[m], ob[m], True, value[m], dla[m], dlb[m])
        else:
            ellipse_into(xa[m], xb[m], d, inv, center_offset, oa[m], ob[m], False, value[m], scratch_a, scratch_b)
    return value, dla, dlb


@nb.njit(inline="always", **JIT)
def _penalty_of(Xa, Ea, Xb, Eb, csa, csb, oa, ob, d, inv, co, offset, reach2, v1, v2, scratch_a, scratch_b):
    """``sum min(l - offset, 0)^2`` of one pair over steps 1..T and the tail states (``pair_penalty``); ``csa =
    (cos, sin, cos, sin)`` of a's headings at its states ``(T+1,)`` and tail states ``(J,)`` (``headings_cs``),
    ``csb`` b's."""
    T, nJ = Xa.shape[0] - 1, Ea.shape[0]
    cxa, sxa, cea, sea = csa
    cxb, sxb, ceb, seb = csb
    s = 0.0
    for rr in range(T + nJ):
        if rr < T:
            ax, ay, bx, by = Xa[rr + 1, 0], Xa[rr + 1, 1], Xb[rr + 1, 0], Xb[rr + 1, 1]
        else:
            ax, ay, bx, by = Ea[rr - T, 0], Ea[rr - T, 1], Eb[rr - T, 0], Eb[rr - T, 1]
        dx, dy = ax - bx, ay - by
        if dx * dx + dy * dy > reach2:
            continue
        if rr < T:
            ca, sa, cb, sb = cxa[rr + 1], sxa[rr + 1], cxb[rr + 1], sxb[rr + 1]
        else:
            ca, sa, cb, sb = cea[rr - T], sea[rr - T], ceb[rr - T], seb[rr - T]
        ellipse_at(ax, ay, ca, sa, bx, by, cb, sb, d, inv, co, oa, ob, False, v1, scratch_a, scratch_b)
        ellipse_at(bx, by, cb, sb, ax, ay, ca, sa, d, inv, co, ob, oa, False, v2, scratch_a, scratch_b)
        for c in range(2):
            s += min(v1[c] - offset, 0.0) ** 2 + min(v2[c] - offset, 0.0) ** 2
    return s


@nb.njit(**JIT)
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
    reach = clear_distance(d, inv, co, offset)
    reach2 = reach * reach if reach > 0.0 else 0.0
    reach_o = clear_distance(d, inv, co, obstacle_offset)
    reach2_o = reach_o * reach_o if reach_o > 0.0 else 0.0
    cx, sx = headings_cs(X)
    ce, se = headings_cs(E)
    cox, sox = headings_cs(OX)
    coe, soe = headings_cs(OE)
    for al in range(nA):
        for p in range(P):
            a, b = pairs[p, 0], pairs[p, 1]
            out[al, p] = _penalty_of(
                X[al, a], E[al, a], X[al, b], E[al, b], (cx[al, a], sx[al, a], ce[al, a], se[al, a]),
                (cx[al, b], sx[al, b], ce[al, b], se[al, b]), orient[a], orient[b], d, inv, co, offset, reach2, v1,
                v2, scratch_a, scratch_b,
            )  # fmt: skip
        for o in range(n_obs):
            a, m = opairs[o, 0], opairs[o, 1]
            out_o[al, o] = _penalty_of(
                X[al, a], E[al, a], OX[m], OE[m], (cx[al, a], sx[al, a], ce[al, a], se[al, a]),
                (cox[m], sox[m], coe[m], soe[m]), orient[a], oorient[m], d, inv, co, obstacle_offset, reach2_o, v1,
                v2, scratch_a, scratch_b,
            )  # fmt: skip
    return out, out_o


@nb.njit(**JIT)
def closest_approach(xy, a, b):
    """The least squared distance ``(P,)`` between any point of path ``a[p]`` and any point of path ``b[p]`` of
    ``xy: (N, S, 2)`` (every step against every step: where two plans come nearest, whenever)."""
    out = np.empty(a.shape[0])
    S = xy.shape[1]
    for p in range(a.shape[0]):
        best = np.inf
        for s in range(S):
            for t in range(S):
                dx = xy[a[p], s, 0] - xy[b[p], t, 0]
                dy = xy[a[p], s, 1] - xy[b[p], t, 1]
                best = min(best, dx * dx + dy * dy)
        out[p] = best
    return out


@nb.njit(**JIT)
def nearest_at_a_step(X, E, a, b):
    """The least distance ``(P,)`` between the rear axles of cars ``a[p]`` and ``b[p]`` at a common step of their
    trajectories ``X: (N, T+1, 4)`` and then of their braking tails ``E: (N, J, 4)`` (``plan.admm.coupled_pairs``;
    numpy's norm, to the bit)."""
    out = np.empty(a.shape[0])
    for p in range(a.shape[0]):
        best = np.inf
        for t in range(X.shape[1]):
            dx, dy = X[a[p], t, 0] - X[b[p], t, 0], X[a[p], t, 1] - X[b[p], t, 1]
            best = min(best, np.sqrt(dx * dx + dy * dy))
        for t in range(E.shape[1]):
            dx, dy = E[a[p], t, 0] - E[b[p], t, 0], E[a[p], t, 1] - E[b[p], t, 1]
            best = min(best, np.sqrt(dx * dx + dy * dy))
        out[p] = best
    return out


@nb.njit(**JIT)
def close_at_a_step(centre, a, b, reach2):
    """The (pair, step) indices, pair by pair and steps upwards within a pair (``np.nonzero`` of a ``(P, T)``
    mask), at which the points ``centre: (N, T, 2)`` of cars ``a[p]`` and ``b[p]`` are at most ``sqrt(reach2)``
    apart (the squared distance as ``np.einsum`` sums it: ``dx * dx + dy * dy``). ``plan.cooperative.touching_pairs``'s
    prefilter: its gathered ``(P, T, 2)`` differences cost more than the box tests in a fleet of a hundred."""
    P, T = a.shape[0], centre.shape[1]
    pp = np.empty(P * T, dtype=np.int64)
    tt = np.empty(P * T, dtype=np.int64)
    k = 0
    for p in range(P):
        for t in range(T):
            dx = centre[a[p], t, 0] - centre[b[p], t, 0]
            dy = centre[a[p], t, 1] - centre[b[p], t, 1]
            if dx * dx + dy * dy <= reach2:
                pp[k], tt[k] = p, t
                k += 1
    return pp[:k].copy(), tt[:k].copy()


@nb.njit(**JIT)
def near_at_steps(centre, a, b, apart, reach):
    """The (step, pair) indices, step by step and pairs upwards within a step (``np.nonzero`` of an ``(S, P)``
    mask), at which the points ``centre: (S, N, 2)`` of cars ``a[p]`` and ``b[p]`` are at most ``reach`` apart,
    and the least distance of any pair at any step (inf if none); pairs with ``apart[p]`` (at different levels)
    count as infinitely far. Distances as ``np.linalg.norm`` takes them (the root of two squares summed):
    ``World``'s collision test, whose ``(S, P)`` arrays were most of its time at a hundred cars."""
    S, P = centre.shape[0], a.shape[0]
    ss = np.empty(S * P, dtype=np.int64)
    pp = np.empty(S * P, dtype=np.int64)
    least = np.inf
    k = 0
    for s in range(S):
        for p in range(P):
            if apart[p]:
                continue
            dx = centre[s, a[p], 0] - centre[s, b[p], 0]
            dy = centre[s, a[p], 1] - centre[s, b[p], 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d < least:
                least = d
            if d <= reach:
                ss[k], pp[k] = s, p
                k += 1
    return ss[:k].copy(), pp[:k].copy(), least
