"""The compiled kernels against the numpy implementations they replaced (kept here as the reference)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lmmcodrive.plan import admm, ilqr
from lmmcodrive.plan.collision import EllipseModel, ellipse_rows, pair_values
from lmmcodrive.plan.dynamics import VehicleParams, clip_inputs, jacobians, rollout, rollout_applied, step
from lmmcodrive.plan.reference import RefWindow, nearest_on_window, room_at

P = VehicleParams()


def _inv2(M):
    a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
    det = a * d - b * c
    out = np.empty_like(M)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = d / det, -b / det, -c / det, a / det
    return out


# --- numpy reference implementations (the code before plan.kernels) ---


def backward_pass_numpy(A, B, lx, lxx, lu, luu, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Riccati recursion; returns ``K: (N, T, 2, 4)`` and ``k: (N, T, 2)``. ``mu: (N,)`` regularises ``Q_uu``."""
    N, T = lu.shape[:2]
    K = np.empty((N, T, 2, 4))
    k = np.empty((N, T, 2))
    Vx, Vxx = lx[:, T], lxx[:, T]
    eye = np.eye(2) * mu[:, None, None]
    for t in range(T - 1, -1, -1):
        At, Bt = A[:, t], B[:, t]
        Qx = lx[:, t] + np.einsum("nji,nj->ni", At, Vx)
        Qu = lu[:, t] + np.einsum("nji,nj->ni", Bt, Vx)
        VA = Vxx @ At
        Qxx = lxx[:, t] + np.swapaxes(At, 1, 2) @ VA
        Qux = np.swapaxes(Bt, 1, 2) @ VA
        Quu = luu[:, t] + np.swapaxes(Bt, 1, 2) @ Vxx @ Bt
        inv = _inv2(Quu + eye)
        K[:, t] = -inv @ Qux
        k[:, t] = -np.einsum("nij,nj->ni", inv, Qu)
        KT = np.swapaxes(K[:, t], 1, 2)
        Vx = Qx + np.einsum("nij,nj->ni", KT, np.einsum("nij,nj->ni", Quu, k[:, t]) + Qu)
        Vx += np.einsum("nji,nj->ni", Qux, k[:, t])
        Vxx = Qxx + KT @ Quu @ K[:, t] + KT @ Qux + np.swapaxes(Qux, 1, 2) @ K[:, t]
        Vxx = 0.5 * (Vxx + np.swapaxes(Vxx, 1, 2))
    return K, k


def riccati_factor_numpy(A, B, lxx, luu, mu: float = 0.0):
    """Matrix recursion of the LQR pass for Hessians ``lxx: (N, T+1, 4, 4)``, ``luu: (N, T, 2, 2)``."""
    N, T = luu.shape[:2]
    F = np.concatenate([A, B], axis=-1)  # (N, T, 4, 6)
    FT = np.swapaxes(F, -1, -2)
    K = np.empty((N, T, 2, 4))
    inv_quu = np.empty((N, T, 2, 2))
    qxu = np.empty((N, T, 4, 2))
    Vxx = lxx[:, T]
    reg = mu * np.eye(2)
    for t in range(T - 1, -1, -1):
        Q = FT[:, t] @ Vxx @ F[:, t]
        Q[:, :4, :4] += lxx[:, t]
        Q[:, 4:, 4:] += luu[:, t]
        inv = _inv2(Q[:, 4:, 4:] + reg)
        K[:, t] = -inv @ Q[:, 4:, :4]
        inv_quu[:, t], qxu[:, t] = inv, Q[:, :4, 4:]
        Vxx = Q[:, :4, :4] + qxu[:, t] @ K[:, t]
        Vxx = 0.5 * (Vxx + np.swapaxes(Vxx, 1, 2))
    return K, inv_quu, qxu, FT


def riccati_solve_numpy(factor, lx: np.ndarray, lu: np.ndarray) -> np.ndarray:
    """Vector recursion: feed-forward terms ``k: (N, T, 2)`` for gradients ``lx: (N, T+1, 4)``, ``lu: (N, T, 2)``.
    Together with ``factor.K`` this is exactly ``backward_pass`` (with ``V_x = q_x + Q_xu k``)."""
    T = lu.shape[1]
    k = np.empty(lu.shape)
    Vx = lx[:, T, :, None]
    for t in range(T - 1, -1, -1):
        q = factor[3][:, t] @ Vx
        kt = -factor[1][:, t] @ (q[:, 4:] + lu[:, t, :, None])
        k[:, t] = kt[..., 0]
        Vx = q[:, :4] + lx[:, t, :, None] + factor[2][:, t] @ kt
    return k


def feedback_rollout_numpy(X, U, K, k, alphas: np.ndarray, p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Clipped closed-loop rollouts for every step size: ``(nA, N, T+1, 4)`` and ``(nA, N, T, 2)``."""
    nA = len(alphas)
    T = U.shape[1]
    Xn = np.empty((nA, *X.shape))
    Un = np.empty((nA, *U.shape))
    Xn[:, :, 0] = X[:, 0]
    a = alphas[:, None, None]
    for t in range(T):
        dx = Xn[:, :, t] - X[:, t]
        dx[..., 2] = (dx[..., 2] + np.pi) % (2 * np.pi) - np.pi
        u = U[:, t] + np.einsum("nij,anj->ani", K[:, t], dx) + a * k[:, t]
        Un[:, :, t] = clip_inputs(u, Xn[:, :, t], p)
        Xn[:, :, t + 1] = step(Xn[:, :, t], Un[:, :, t], p)
    return Xn, Un


def ellipse_rows_numpy(xa: np.ndarray, xb: np.ndarray, model):
    """Values and gradients of ``l``.

    Returns:
        ``l: (..., 2)``; ``dla: (..., 2, 4)`` and ``dlb: (..., 2, 4)``, the gradients with respect to the states
        of a and b (only position and heading entries are non-zero).
    """
    ta, tb = xa[..., 2], xb[..., 2]
    ca, sa, cb, sb = np.cos(ta), np.sin(ta), np.cos(tb), np.sin(tb)
    d = np.asarray(model.circle_offsets)
    inv = 1.0 / np.asarray(model.semi_axes)
    mb = xb[..., :2] + model.center_offset * np.stack((cb, sb), -1)
    circles = xa[..., None, :2] + d[:, None] * np.stack((ca, sa), -1)[..., None, :]  # (..., 2, 2)
    delta = circles - mb[..., None, :]
    # rotate into b's frame: R = [[cb, sb], [-sb, cb]]
    local = np.stack(
        (
            cb[..., None] * delta[..., 0] + sb[..., None] * delta[..., 1],
            -sb[..., None] * delta[..., 0] + cb[..., None] * delta[..., 1],
        ),
        -1,
    )
    e = local * inv
    norm = np.maximum(np.linalg.norm(e, axis=-1), 1e-9)
    value = norm - 1.0
    g = e / norm[..., None] * inv  # d l / d local
    # d local / d delta = R ; so d l / d delta = g @ R
    gd = np.stack(
        (g[..., 0] * cb[..., None] - g[..., 1] * sb[..., None], g[..., 0] * sb[..., None] + g[..., 1] * cb[..., None]),
        -1,
    )
    shape = (*value.shape, 4)
    dla = np.zeros(shape)
    dlb = np.zeros(shape)
    dla[..., :2] = gd
    dla[..., 2] = d * (gd[..., 0] * -sa[..., None] + gd[..., 1] * ca[..., None])
    dlb[..., :2] = -gd
    # through m_b (centre offset) and through the rotation R(theta_b)
    dm = model.center_offset * (-gd[..., 0] * -sb[..., None] - gd[..., 1] * cb[..., None])
    dR_local = np.stack(
        (
            -sb[..., None] * delta[..., 0] + cb[..., None] * delta[..., 1],
            -cb[..., None] * delta[..., 0] - sb[..., None] * delta[..., 1],
        ),
        -1,
    )
    dlb[..., 2] = dm + np.sum(g * dR_local, axis=-1)
    return value, dla, dlb


def nearest_numpy(points, ref):
    W = ref.xy.shape[1]
    d2 = np.sum((points[..., :, None, :] - ref.xy[:, None, :, :]) ** 2, axis=-1)  # (..., N, P, W)
    i = np.argmin(d2, axis=-1)
    lead = np.broadcast_to(np.arange(ref.xy.shape[0])[:, None], i.shape)
    best = None
    for lo in (np.maximum(i - 1, 0), i):  # the two polyline pieces that meet at the nearest vertex
        hi = np.minimum(lo + 1, W - 1)
        a, b = ref.xy[lead, lo], ref.xy[lead, hi]
        ab = b - a
        t = np.clip(np.sum((points - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
        foot = a + t[..., None] * ab
        dist = np.sum((points - foot) ** 2, -1)
        v = ref.v[lead, lo] + t * (ref.v[lead, hi] - ref.v[lead, lo])
        cand = (dist, foot, ref.yaw[lead, lo], v)
        if best is None:
            best = cand
        else:
            closer = cand[0] < best[0]
            best = tuple(
                np.where(closer[..., None] if c.ndim > closer.ndim else closer, c, b_)
                for c, b_ in zip(cand, best, strict=True)
            )
    _, foot, yaw, v = best
    return foot, yaw, v


def linearize_numpy(X, U, ref, pairs, p, w, s, obstacles=None):
    """``admm.linearize`` without braking tails, as written in numpy before ``kernels.linearize``; obstacle rows
    (``obstacles``: ``admm.Obstacles``) are a pair's rows of the car against the fixed states."""
    A, B = jacobians(X[:, :-1], U, p)
    _, refs = ilqr.evaluate(X, U, ref, w)
    lx, lxx, lu, luu = ilqr.quadratise(X, U, refs, w, ilqr.input_reference(ref, U.shape[1]))
    ku = np.stack(
        (U[..., 0] - p.steer_max, -U[..., 0] - p.steer_max, U[..., 1] - p.accel_max, p.accel_min - U[..., 1]), axis=-1
    )
    margin = np.repeat(np.asarray(s.input_activation, dtype=float), 2)
    ou = (ku > -margin).astype(float)
    ku = ku * ou
    foot, yaw, _ = refs
    n = np.stack((-np.sin(yaw[:, 1:]), np.cos(yaw[:, 1:])), -1)
    lateral = np.sum(n * (X[:, 1:, :2] - foot[:, 1:]), -1)
    room = room_at(foot[:, 1:], ref)
    active = (lateral > room[..., 1] - s.road_activation) | (lateral < room[..., 0] + s.road_activation)
    Gr = np.zeros((*lateral.shape, 3, 4))
    Gr[..., 0, :2] = n
    Gr[..., 1, :2] = -n
    Gr[..., :2, :] *= active[..., None, None]
    slow = (X[:, 1:, 3] < s.speed_activation) & (U[..., 1] < 0.0)
    Gr[..., 2, 3] = -1.0 * slow
    kr = np.stack((lateral - room[..., 1], room[..., 0] - lateral, -X[:, 1:, 3]), -1)
    kr[..., :2] *= active[..., None]
    kr[..., 2] *= slow
    Ga, Gb, kp = _pair_rows_numpy(X[pairs[:, 0], 1:], X[pairs[:, 1], 1:], s)
    if obstacles is None:
        obstacles = admm.Obstacles.none(U.shape[1], 0)
    o = obstacles.pairs
    Go, _, ko = _pair_rows_numpy(X[o[:, 0], 1:], obstacles.X[o[:, 1], 1:], s)
    return A, B, lx, lxx, lu, luu, ku, ou, Gr, kr, Ga, Gb, kp, Go, ko


def _pair_rows_numpy(xa, xb, s):
    l1, da1, db1 = ellipse_rows_numpy(xa, xb, s.model)
    l2, da2, db2 = ellipse_rows_numpy(xb, xa, s.model)
    lval = np.concatenate([l1, l2], -1)
    on = lval < s.activation
    Ga = -np.concatenate([da1, db2], axis=-2) * on[..., None]
    Gb = -np.concatenate([db1, da2], axis=-2) * on[..., None]
    return Ga, Gb, (s.model.eps - lval) * on


def rollout_applied_numpy(x0: np.ndarray, U: np.ndarray, p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """``plan.dynamics.rollout_applied`` before it was compiled: ``clip_inputs`` and ``step``, step by step."""
    applied = np.clip(U, p.u_lower, p.u_upper)
    X = np.empty((*U.shape[:-2], U.shape[-2] + 1, 4))
    X[..., 0, :] = x0
    for t in range(U.shape[-2]):
        applied[..., t, 1] = np.maximum(applied[..., t, 1], -np.maximum(X[..., t, 3], 0.0) / p.dt)
        X[..., t + 1, :] = step(X[..., t, :], applied[..., t, :], p)
    return X, applied


def ilqr_solve_numpy(x0, U0, ref, p, w=ilqr.TrackingWeights(), s=ilqr.ILQRSettings()):
    """``plan.ilqr.solve`` before it was compiled whole: the module's numpy pieces, looped."""
    X, U = rollout_applied_numpy(x0, U0, p)
    J, refs = ilqr.evaluate(X, U, ref, w)
    u_ref = ilqr.input_reference(ref, U.shape[1])
    mu = np.full(len(x0), s.mu0)
    history = [J.sum()]
    K, k = np.zeros((*U.shape, 4)), np.zeros(U.shape)
    iterations = 0
    while iterations < s.max_iter:
        iterations += 1
        A, B = jacobians(X[:, :-1], U, p)
        lx, lxx, lu, luu = ilqr.quadratise(X, U, refs, w, u_ref)
        K, k = backward_pass_numpy(A, B, lx, lxx, lu, luu, mu)
        Xn, Un = feedback_rollout_numpy(X, U, K, k, np.asarray(s.alphas), p)
        Jn, refs_n = ilqr.evaluate(Xn, Un, ref, w)
        best = np.argmin(Jn, axis=0)
        pick = (best, np.arange(len(x0)))
        Jbest = Jn[pick]
        better = Jbest < J
        X = np.where(better[:, None, None], Xn[pick], X)
        U = np.where(better[:, None, None], Un[pick], U)
        refs = tuple(
            np.where(better.reshape(-1, *[1] * (old.ndim - 1)), new[pick], old)
            for new, old in zip(refs_n, refs, strict=True)
        )
        rel = (J - Jbest) / np.maximum(J, 1e-9)
        J = np.where(better, Jbest, J)
        mu = np.where(better, np.maximum(mu / 10.0, 1e-6), mu * 10.0)
        history.append(J.sum())
        if np.all(np.where(better, rel < s.tol, mu >= 1e4)):
            break
    return X, U, K, k, J, iterations, np.asarray(history)


# --- comparisons ---


@pytest.fixture
def lq():
    """A random but well-posed LQ problem for 5 vehicles: model at random states, PSD Hessians."""
    rng = np.random.default_rng(3)
    N, T = 5, 15
    x = np.column_stack([rng.normal(0, 20, (N, 2)), rng.uniform(-3, 3, N), rng.uniform(0, 10, N)])
    U = np.stack([rng.uniform(-0.5, 0.5, (N, T)), rng.uniform(-4, 2, (N, T))], -1)
    X = rollout(x, U, P)
    A, B = jacobians(X[:, :-1], U, P)
    Mx = rng.normal(size=(N, T + 1, 4, 4))
    lxx = Mx @ np.swapaxes(Mx, -1, -2) + 0.1 * np.eye(4)
    Mu = rng.normal(size=(N, T, 2, 2))
    luu = Mu @ np.swapaxes(Mu, -1, -2) + 0.1 * np.eye(2)
    return X, U, A, B, rng.normal(size=(N, T + 1, 4)), lxx, rng.normal(size=(N, T, 2)), luu, rng


def test_backward_pass(lq):
    X, _U, A, B, lx, lxx, lu, luu, rng = lq
    mu = rng.uniform(0, 1, len(X))
    K, k = ilqr.backward_pass(A, B, lx, lxx, lu, luu, mu)
    K0, k0 = backward_pass_numpy(A, B, lx, lxx, lu, luu, mu)
    assert np.allclose(K, K0, rtol=1e-10, atol=1e-10) and np.allclose(k, k0, rtol=1e-10, atol=1e-10)


def test_riccati_factor_and_solve(lq):
    _X, _U, A, B, lx, lxx, lu, luu, _ = lq
    f = ilqr.riccati_factor(A, B, lxx, luu, 1e-3)
    f0 = riccati_factor_numpy(A, B, lxx, luu, 1e-3)
    assert np.allclose(f.K, f0[0], atol=1e-10) and np.allclose(f.inv_quu, f0[1], atol=1e-10)
    assert np.allclose(f.qxu, f0[2], atol=1e-10)
    assert np.allclose(ilqr.riccati_solve(f, lx, lu), riccati_solve_numpy(f0, lx, lu), atol=1e-10)


def test_the_arc_recursions_are_the_generic_ones_to_the_bit(lq):
    """``kernels.lqr``'s ``*_arc`` recursions (the ADMM's and iLQR's) leave out the products by the exact-arc
    model's exact zeros and ones and keep every other sum in its order: the generic recursions' numbers to the bit,
    on the model's Jacobians (cars standing and driving straight among them)."""
    from lmmcodrive.plan.kernels import lqr

    X, U, A, B, lx, lxx, lu, luu, rng = lq
    X, U = X.copy(), U.copy()
    X[0, :, 3], U[1, :, 0] = 0.0, 0.0  # a car standing, one driving straight
    A, B = jacobians(X[:, :-1], U, P)
    a_free, b_free = np.zeros((4, 4), bool), np.zeros((4, 2), bool)
    a_free[[0, 1, 0, 1, 2], [2, 2, 3, 3, 3]] = True
    b_free[[0, 1, 2, 3], [0, 0, 0, 1]] = True
    assert (A[..., ~a_free] == np.eye(4)[~a_free]).all() and (B[..., ~b_free] == 0.0).all()  # the structure
    mu = rng.uniform(0, 1, len(X))
    generic = lqr.riccati_factor(A, B, lxx, luu, mu)
    arc = lqr.riccati_factor_arc(A, B, lxx, luu, mu)
    assert all(np.array_equal(g, a) for g, a in zip(generic, arc, strict=True))
    k = lqr.riccati_solve(A, B, generic[1], generic[2], lx, lu)
    assert np.array_equal(lqr.riccati_solve_arc(A, B, generic[1], generic[2], lx, lu), k)
    for g, a in zip(lqr.lqr_forward(A, B, generic[0], k), lqr.lqr_forward_arc(A, B, generic[0], k), strict=True):
        assert np.array_equal(g, a)
    for g, a in zip(
        lqr.backward_pass(A, B, lx, lxx, lu, luu, mu), lqr.backward_pass_arc(A, B, lx, lxx, lu, luu, mu), strict=True
    ):
        assert np.array_equal(g, a)


def test_feedback_rollout(lq):
    X, U, A, B, lx, lxx, lu, luu, _ = lq
    K, k = ilqr.backward_pass(A, B, lx, lxx, lu, luu, np.ones(len(X)))
    alphas = np.array([1.0, 0.5, 0.1])
    Xn, Un = ilqr.feedback_rollout(X, U, K, 3.0 * k, alphas, P)  # large steps: the clips are exercised
    Xr, Ur = feedback_rollout_numpy(X, U, K, 3.0 * k, alphas, P)
    assert np.allclose(Xn, Xr, atol=1e-10) and np.allclose(Un, Ur, atol=1e-12)
    assert (np.abs(Un[..., 0]) >= P.steer_max - 1e-12).any() and (Xn[..., 3] >= -1e-12).all()


def test_rollout_applied(lq):
    X, U, *_ = lq
    U = 3.0 * U  # beyond the bounds, and braking below zero speed: every clip acts
    got = rollout_applied(X[:, 0], U, P)
    want = rollout_applied_numpy(X[:, 0], U, P)
    assert np.allclose(got[0], want[0], atol=1e-10) and np.array_equal(got[1].shape, want[1].shape)
    assert np.allclose(got[1], want[1], atol=1e-12) and (got[1][..., 1] > P.accel_min - 1e-12).all()
    assert (np.abs(got[1][..., 0]) == P.steer_max).any()
    batched = rollout_applied(X[:, 0], np.stack([U, 0.5 * U]), P)  # leading axes: candidates
    assert batched[0].shape == (2, *X.shape) and np.allclose(batched[0][0], got[0])


@pytest.mark.parametrize("name", ["crossing", "four_way", "following", "head_on"])
def test_ilqr_solve(name):
    from tests.plan.scenarios import SCENARIOS

    x0 = SCENARIOS[name][0]
    _, U, ref = _perturbed(name, 8)  # an asymmetric corridor and a steering reference
    for settings in (ilqr.ILQRSettings(), ilqr.ILQRSettings(max_iter=2), ilqr.ILQRSettings(max_iter=0)):
        got = ilqr.solve(x0, 0.3 * U, ref, P, s=settings)
        X, Uw, K, k, J, iterations, history = ilqr_solve_numpy(x0, 0.3 * U, ref, P, s=settings)
        assert got.iterations == iterations and got.cost_history.shape == history.shape
        assert np.allclose(got.X, X, atol=1e-8) and np.allclose(got.U, Uw, atol=1e-8)
        assert np.allclose(got.K, K, atol=1e-6) and np.allclose(got.k, k, atol=1e-8)
        assert np.allclose(got.cost, J, rtol=1e-10) and np.allclose(got.cost_history, history, rtol=1e-10)
    assert iterations == 0 and np.allclose(got.X, rollout_applied_numpy(x0, 0.3 * U, P)[0])


def test_ellipse_rows():
    rng = np.random.default_rng(4)
    xa = np.column_stack([rng.normal(0, 5, (500, 2)), rng.uniform(-4, 4, 500), rng.uniform(0, 9, 500)])
    xb = np.column_stack([rng.normal(0, 5, (500, 2)), rng.uniform(-4, 4, 500), rng.uniform(0, 9, 500)])
    m = EllipseModel()
    for got, want in zip(
        ellipse_rows(xa.reshape(50, 10, 4), xb.reshape(50, 10, 4), m),
        ellipse_rows_numpy(xa.reshape(50, 10, 4), xb.reshape(50, 10, 4), m),
        strict=True,
    ):
        assert got.shape == want.shape and np.allclose(got, want, atol=1e-12)


def test_nearest_on_window():
    rng = np.random.default_rng(5)
    s = np.linspace(0, 40, 45)
    xy = np.stack([np.column_stack([s, 3 * np.sin(s / 7 + k)]) for k in range(3)])
    yaw = np.arctan2(np.gradient(xy[..., 1], axis=1), np.gradient(xy[..., 0], axis=1))
    ref = RefWindow(xy, yaw, rng.uniform(0, 10, (3, 45)))
    pts = rng.uniform(-5, 45, (2, 3, 16, 2))
    for got, want in zip(nearest_on_window(pts, ref), nearest_numpy(pts, ref), strict=True):
        assert got.shape == want.shape and np.allclose(got, want, atol=1e-12)


def test_the_boxed_nearest_piece_is_the_full_search_to_the_bit():
    """``nearest_piece_boxed`` skips the vertex boxes farther than its hint vertex; its answer is ``nearest_piece``'s
    for any hint: winding and looping windows, repeated vertices (ties), points on vertices, far away, NaN."""
    from lmmcodrive.plan.kernels.windows import nearest_piece, nearest_piece_boxed, vertex_boxes

    rng = np.random.default_rng(11)
    s = np.linspace(0, 40, 45)
    loop = np.column_stack([8 * np.cos(s / 6), 8 * np.sin(s / 6)])  # more than a turn: the window meets itself
    winding = np.column_stack([s, 3 * np.sin(s / 3)])
    ties = np.repeat(winding[::3], 3, axis=0)[:45]  # every vertex three times
    short = winding[:13]  # the last box holds fewer vertices
    for xy in (loop, winding, ties, short, rng.normal(0, 5, (45, 2))):
        boxes = vertex_boxes(xy[None])[0]
        points = np.concatenate([rng.uniform(-15, 45, (300, 2)), xy[rng.integers(0, len(xy), 40)],
                                 rng.normal(0, 1e4, (10, 2)), [[np.nan, 0.0], [0.0, np.inf]]])  # fmt: skip
        for px, py in points:
            want = nearest_piece(px, py, xy)
            for hint in (0, len(xy) - 1, int(rng.integers(0, len(xy)))):
                got = nearest_piece_boxed(px, py, xy, boxes, hint)[:4]
                assert np.array_equal(np.array(got, float).view(np.int64), np.array(want, float).view(np.int64))


def _perturbed(name, seed):
    from tests.plan.scenarios import SCENARIOS

    x0, U0, ref = SCENARIOS[name]
    rng = np.random.default_rng(seed)
    U = np.stack([rng.uniform(-0.6, 0.6, U0.shape[:2]), rng.uniform(-5.0, 3.0, U0.shape[:2])], -1)
    X = rollout(x0, U, P)
    X[..., :2] += rng.normal(0.0, 0.5, X[..., :2].shape)  # off the reference: road rows become active
    # a lane corridor that is asymmetric and varies along the window, as a fitted path or a lane change has it
    room = np.stack((-rng.uniform(0.1, 1.5, ref.yaw.shape), rng.uniform(0.1, 1.5, ref.yaw.shape)), -1)
    steer = rng.uniform(-0.3, 0.3, U.shape[:2])  # a steering reference along the horizon
    return X, U, RefWindow(ref.xy, ref.yaw, ref.v, room, steer)


@pytest.mark.parametrize("name", ["crossing", "four_way", "following", "head_on"])
@pytest.mark.parametrize("heading", [0.0, 0.7])
def test_linearize(name, heading):
    X, U, ref = _perturbed(name, 6)
    X[:, ::4, 2] += 2 * np.pi  # headings one turn on: the heading error is wrapped
    s = admm.ADMMSettings(tail_time=0.0)
    w = ilqr.TrackingWeights(q=(1.0, 1.0, heading, 0.1))
    pairs = admm.coupled_pairs(X, np.zeros(len(X), int), s.couple_distance)
    # every car also keeps clear of a fixed trajectory: the next car's, shifted by a metre
    fixed = np.roll(X, -1, axis=0) + np.array([1.0, -0.5, 0.0, 0.0])
    opairs = np.column_stack((np.arange(len(X)), np.arange(len(X))))
    obstacles = admm.Obstacles(fixed, np.zeros((len(X), 0, 4)), np.ones(len(X)), opairs)
    got = admm.linearize(X, U, ref, pairs, P, w, s, obstacles=obstacles).arrays()
    want = linearize_numpy(X, U, ref, pairs, P, w, s, obstacles)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and np.allclose(g, w, atol=1e-12)
    if name == "four_way":  # input, road, pair and obstacle rows are all exercised
        assert got[7].any() and got[8].any() and got[10].any() and got[13].any()


def test_obstacle_rows_are_the_pair_rows_of_a_car_against_a_fixed_plan():
    """A car's rows against an obstacle that moves exactly as its pair partner are that pair's rows of the car
    (``Ga``, all of ``k``), braking tails included; the partner's side is not there."""
    X, U, ref = _perturbed("four_way", 7)
    s = admm.ADMMSettings(tail_time=2.4)
    pairs = admm.coupled_pairs(X, np.zeros(4, int), s.couple_distance, admm.braking_tails(X[:, -1], ref, s)[0])
    E, _ = admm.braking_tails(X[:, -1], ref, s)
    obstacles = admm.Obstacles(
        X[pairs[:, 1]], E[pairs[:, 1]], np.ones(len(pairs)), np.column_stack((pairs[:, 0], np.arange(len(pairs))))
    )
    lin = admm.linearize(X, U, ref, pairs, P, ilqr.TrackingWeights(), s, obstacles=obstacles)
    T = U.shape[1]
    assert lin.kp[:, T:].any()  # tail rows are exercised
    assert np.allclose(lin.Go, lin.Ga, atol=1e-12) and np.allclose(lin.ko, lin.kp, atol=1e-12)


def test_braking_tail_on_a_straight_road():
    from tests.plan.scenarios import SCENARIOS

    _, _, ref = SCENARIOS["following"]  # straight along +x from (0, 0) and (10, 0)
    s = admm.ADMMSettings(tail_time=2.4, tail_step=0.3, tail_decel=4.0)
    xT = np.array([[20.0, 0.3, 0.05, 8.0], [26.0, -0.2, -0.03, 0.0]])
    E, _ = admm.braking_tails(xT, ref, s)
    tau = s.tail_taus
    dist = np.where(tau < 2.0, 8.0 * tau - 2.0 * tau**2, 8.0)  # stops after 2 s, 8 m further on
    assert np.allclose(E[0, :, 0], 20.0 + dist) and np.allclose(E[0, :, 1], 0.3)  # lateral offset kept
    assert np.allclose(E[0, :, 3], np.maximum(8.0 - 4.0 * tau, 0.0)) and np.allclose(E[0, :, 2], 0.05)
    assert np.allclose(E[1], xT[1])  # a stopped car stays where it is


def test_braking_tail_jacobian_and_rows():
    X, U, ref = _perturbed("four_way", 7)
    s = admm.ADMMSettings(tail_time=2.4)
    XT = X[:, -1]
    E, J = admm.braking_tails(XT, ref, s)
    h = 1e-6
    for i in range(4):
        d = np.zeros(4)
        d[i] = h
        fd = (admm.braking_tails(XT + d, ref, s)[0] - E) / h
        assert np.allclose(fd, J[..., i], atol=1e-5)
    # the tail rows of the linearisation: G = -dl/dx_T where active, k = eps - l
    pairs = admm.coupled_pairs(X, np.zeros(4, int), s.couple_distance, E)
    lin = admm.linearize(X, U, ref, pairs, P, ilqr.TrackingWeights(), s)
    T = U.shape[1]
    L0 = pair_values(E, pairs, s.model)
    on = np.abs(lin.kp[:, T:]) > 0
    assert on.any() and np.allclose(lin.kp[:, T:], (s.model.eps - L0) * on)
    for v in range(4):
        for i in range(4):
            Xp = X.copy()
            Xp[v, -1, i] += h
            fd = -(pair_values(admm.braking_tails(Xp[:, -1], ref, s)[0], pairs, s.model) - L0) / h
            for k, (a, b) in enumerate(pairs):
                G = lin.Ga if a == v else lin.Gb if b == v else None
                if G is not None:
                    assert np.allclose(G[k, T:, :, i], fd[k] * on[k], atol=1e-4)


@pytest.mark.parametrize(("offset", "heading"), [(0.0, 0.0), (0.1, 0.7), (-0.5, 0.0)])
def test_score(offset, heading):
    """The line search's compiled evaluation equals tracking cost, references, braking tails and the collision
    penalty computed separately; its penalty, which skips states too far apart to matter, equals the sum over
    every row."""
    X, _, ref = _perturbed("four_way", 8)
    U = np.random.default_rng(9).uniform(-0.5, 0.5, (2, 4, X.shape[1] - 1, 2))
    X = np.stack([X, X + np.array([1.5, -2.0, 0.1, 0.0])])  # two candidates; the second moves some pairs apart
    X[1, :2, :, :2] += 6.0
    s = admm.ADMMSettings(tail_time=2.4, penalty_offset=offset)
    labels = np.array([0, 1, 0, 1])
    pairs = np.array([[a, b] for a in range(4) for b in range(a + 1, 4)])
    w = ilqr.TrackingWeights(q=(1.0, 1.0, heading, 0.1))
    sc = admm.score(X, U, ref, labels, pairs, 2, w, s)
    cost, refs = ilqr.evaluate(X, U, ref, w)
    E, JE = admm.braking_tails(X[:, :, -1], ref, s)
    assert np.allclose(sc.cost, cost, atol=1e-9)
    assert np.allclose(sc.group_cost, np.stack([cost[:, labels == g].sum(1) for g in (0, 1)], 1), atol=1e-9)
    for got, want in zip((*sc.refs, *sc.tails), (*refs, E, JE), strict=True):
        assert got.shape == want.shape and np.allclose(got, want, atol=1e-12)
    for c in range(2):
        L = pair_values(np.concatenate([X[c, :, 1:], E[c]], axis=1), pairs, s.model)
        per_pair = (np.minimum(L - offset, 0.0) ** 2).sum(axis=(1, 2))
        want = [per_pair[labels[pairs[:, 0]] == g].sum() for g in (0, 1)]
        assert np.allclose(sc.group_penalty[c], want, atol=1e-12)
        if c == 0:
            assert (per_pair > 0).any() and (per_pair == 0).any()  # near and far pairs are both exercised


def steer_positions_numpy(s_route, speeds, s0, v0, horizon, dt, accel_max):
    """The loop of ``reference.steer_along`` before ``kernels.steer_positions``."""
    s = np.empty(horizon)
    here, v = float(s0), float(v0)
    for t in range(horizon):
        s[t] = here
        limit = float(np.interp(here, s_route, speeds))
        v = min(max(v, 0.0) + accel_max * dt, max(limit, 0.5))
        here += v * dt
    return s


def test_steer_positions_are_the_numpy_loop_to_the_bit():
    from lmmcodrive.plan import kernels

    rng = np.random.default_rng(5)
    for _ in range(300):
        n = int(rng.integers(3, 200))
        s_route = np.concatenate([[0.0], np.cumsum(rng.uniform(0.3, 1.5, n - 1))])
        speeds = rng.uniform(0.0, 10.0, n)
        s0, v0 = float(rng.uniform(0.0, s_route[-1] + 5.0)), float(rng.uniform(0.0, 12.0))  # also past the end
        got = kernels.steer_positions(s_route, speeds, s0, v0, 15, 0.1, 3.0)
        assert np.array_equal(got, steer_positions_numpy(s_route, speeds, s0, v0, 15, 0.1, 3.0))


def test_brake_back_is_the_python_loop_to_the_bit():
    from lmmcodrive.plan import kernels

    rng = np.random.default_rng(6)
    for _ in range(300):
        n = int(rng.integers(1, 300))
        v = np.minimum(rng.uniform(0.0, 15.0, n), 10.0)
        ds = rng.uniform(0.0, 1.5, max(n - 1, 0))
        a_dec = float(rng.uniform(0.5, 4.0))
        want = v.copy()
        for i in range(n - 2, -1, -1):  # the loop speed_profile ran in Python
            want[i] = min(want[i], np.sqrt(want[i + 1] ** 2 + 2.0 * a_dec * ds[i]))
        kernels.brake_back(v, ds, a_dec, 2.0)
        assert np.array_equal(v, want)


def test_wrap_is_the_remainder_to_the_bit():
    from lmmcodrive.geometry import wrap_to_pi
    from lmmcodrive.plan.kernels.common import wrap

    rng = np.random.default_rng(3)
    pi = np.pi
    near = [np.nextafter(pi, 0), np.nextafter(-pi, 0), np.nextafter(-pi, -4), np.nextafter(pi, 4)]
    edges = [0.0, -0.0, pi, -pi, 2 * pi, -2 * pi, 3 * pi, *near, 1e-300, -1e-300, 1e6, -1e300, np.inf, -np.inf, np.nan]
    angles = np.concatenate([edges, rng.normal(0, 3, 2000), rng.uniform(-pi, pi, 2000), rng.normal(0, 1e4, 200)])
    got = np.array([wrap(a) for a in angles])
    want = wrap_to_pi(angles)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))  # every bit, the signs of zeros and NaNs too


def test_nearest_at_a_step_is_numpys_norm_to_the_bit():
    from lmmcodrive.plan import kernels

    rng = np.random.default_rng(7)
    X, E = rng.normal(0, 10, (6, 16, 4)), rng.normal(0, 10, (6, 3, 4))
    a, b = np.triu_indices(6, 1)
    Y = np.concatenate([X, E], axis=1)
    want = np.linalg.norm(Y[a, :, :2] - Y[b, :, :2], axis=-1).min(axis=1)
    assert np.array_equal(kernels.nearest_at_a_step(X, E, a, b), want)
    assert np.array_equal(kernels.nearest_at_a_step(X, np.zeros((6, 0, 4)), a, b),
                          np.linalg.norm(X[a, :, :2] - X[b, :, :2], axis=-1).min(axis=1))  # fmt: skip


def test_close_at_a_step_is_the_einsum_mask_to_the_bit():
    """``touching_pairs``'s prefilter: the (pair, step) entries of the numpy mask it replaced, in its order, with
    distances exactly at the reach kept."""
    from lmmcodrive.plan import kernels

    rng = np.random.default_rng(11)
    centre = rng.normal(0, 6, (9, 12, 2))
    centre[4, 3] = centre[2, 3] + (3.0, 4.0)  # exactly 5 m apart: on the boundary
    a, b = np.triu_indices(9, 1)
    for reach2 in (0.0, 25.0, 30.0, 1e9):
        d = centre[a] - centre[b]
        want = np.nonzero(np.einsum("ptk,ptk->pt", d, d) <= reach2)
        got = kernels.close_at_a_step(centre, a, b, reach2)
        assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert len(kernels.close_at_a_step(centre, a[:0], b[:0], 25.0)[0]) == 0


def test_near_at_steps_is_numpys_norm_mask_and_min_to_the_bit():
    """``World``'s collision prefilter: the (step, pair) entries and the least distance of the numpy code it
    replaced, pairs at different levels counted as infinitely far."""
    from lmmcodrive.plan import kernels

    rng = np.random.default_rng(12)
    c = rng.normal(0, 8, (10, 11, 2))
    c[6, 7] = c[6, 1] + (3.0, 4.0)  # on the boundary
    a, b = np.triu_indices(11, 1)
    for apart in (np.zeros(len(a), dtype=bool), rng.random(len(a)) < 0.4, np.ones(len(a), dtype=bool)):
        distance = np.linalg.norm(c[:, a] - c[:, b], axis=-1)
        distance[:, apart] = np.inf
        for reach in (5.0, 7.5):
            step, near, least = kernels.near_at_steps(c, a, b, apart, reach)
            want = np.nonzero(distance <= reach)
            assert np.array_equal(step, want[0]) and np.array_equal(near, want[1])
            assert least == distance.min()


# --- the coupling's path pieces and their contacts (plan.coupling before kernels.paths) ---


def path_pieces_numpy(x0, xy, yaw, orient, rule):
    n, w = yaw.shape
    seg = np.linalg.norm(np.diff(xy, axis=1), axis=-1)
    s = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)
    near = np.argmin(np.sum((xy - x0[:, None, :2]) ** 2, axis=-1), axis=1)
    s_rel = s - s[np.arange(n), near][:, None]
    v = np.abs(x0[:, 3])
    t = rule.horizon
    reach = v * t + 0.5 * rule.accel * t * t + rule.front
    if rule.tail_time > 0:
        v_end = v + rule.accel * t
        reach += np.minimum(v_end * rule.tail_time, v_end**2 / (2.0 * rule.tail_decel))
    keep = (s_rel >= -rule.rear) & (s_rel <= reach[:, None])
    owner = np.broadcast_to(np.arange(n)[:, None], (n, w))[keep]
    points, ahead, pyaw = xy[keep], s_rel[keep], yaw[keep]
    heading = x0[:, 2] + np.where(orient < 0, np.pi, 0.0)
    axis = np.stack((np.cos(heading), np.sin(heading)), axis=-1)
    offsets = np.array([-rule.rear, 0.5 * (rule.front - rule.rear), rule.front])
    foot = (x0[:, None, :2] + offsets[None, :, None] * axis[:, None, :]).reshape(-1, 2)
    return (
        (
            np.concatenate([foot, points]),
            np.concatenate([np.repeat(np.arange(n), 3), owner]),
            np.concatenate([np.zeros(3 * n), ahead]),
            np.concatenate([np.repeat(heading, 3), pyaw]),
            s_rel[:, -1],
        ),
        axis,
        heading,
    )


def path_contacts_numpy(points, owner, ahead, yaw, pos, heading, n, gap, lateral, max_heading, block_lateral):
    import itertools

    from scipy.spatial import cKDTree

    from lmmcodrive.geometry import wrap_to_pi

    tree = cKDTree(points)
    close = tree.query_pairs(gap, output_type="ndarray")
    close = close[owner[close[:, 0]] != owner[close[:, 1]]]
    a, b = owner[close[:, 0]], owner[close[:, 1]]
    conflict = np.full((n, n), np.inf)
    np.minimum.at(conflict, (a, b), ahead[close[:, 0]])
    np.minimum.at(conflict, (b, a), ahead[close[:, 1]])
    behind = np.full((n, n), np.inf)
    found = tree.query_ball_point(pos, lateral)
    hits = np.fromiter(itertools.chain.from_iterable(found), dtype=int)
    j = np.repeat(np.arange(n), [len(f) for f in found])
    keep = (owner[hits] != j) & (ahead[hits] > 0.0)
    hits, j = hits[keep], j[keep]
    keep = np.abs(wrap_to_pi(heading[j] - yaw[hits])) < max_heading
    hits, j = hits[keep], j[keep]
    np.minimum.at(behind, (owner[hits], j), ahead[hits])
    blocking = np.full((n, n), np.inf)
    for jj, found_j in enumerate(tree.query_ball_point(pos, block_lateral)):
        best = {}
        for m in found_j:
            i = owner[m]
            if i == jj or not ahead[m] > 0.0 or not abs(wrap_to_pi(heading[jj] - yaw[m])) < max_heading:
                continue
            d2 = (points[m, 0] - pos[jj, 0]) ** 2 + (points[m, 1] - pos[jj, 1]) ** 2
            if i not in best or (d2, ahead[m]) < best[i]:
                best[i] = (d2, ahead[m])
        for i, (_, arc) in best.items():
            blocking[i, jj] = arc
    return conflict, behind, blocking


def _lanes_scene(seed: int, n: int, spread: float):
    """``n`` cars on curved windows of 60 points 1 m apart, in a square of side ``spread`` [m] (some reversing)."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0.0, spread, (n, 2))
    theta = rng.uniform(-np.pi, np.pi, n)[:, None] + np.cumsum(rng.normal(0.0, 0.05, (n, 60)), axis=1)
    xy = start[:, None, :] + np.cumsum(np.stack((np.cos(theta), np.sin(theta)), axis=-1), axis=1)
    yaw = np.arctan2(np.gradient(xy[..., 1], axis=1), np.gradient(xy[..., 0], axis=1))
    k = rng.integers(0, 20, n)
    x0 = np.column_stack(
        (xy[np.arange(n), k] + rng.normal(0.0, 0.3, (n, 2)), yaw[np.arange(n), k] + rng.normal(0.0, 0.2, n))
    )
    x0 = np.column_stack((x0, rng.uniform(-1.0, 12.0, n)))
    orient = np.where(rng.random(n) < 0.1, -1.0, 1.0)
    return x0, xy, yaw, orient


@pytest.mark.parametrize(("n", "spread"), [(2, 10.0), (10, 40.0), (30, 60.0), (60, 400.0), (100, 150.0)])
def test_path_pieces_and_contacts_are_the_numpy_and_kd_tree_ones_to_the_bit(n, spread):
    from lmmcodrive.plan import kernels
    from lmmcodrive.plan.coupling import CouplingRule

    contacts = wider = 0
    for seed in range(20):
        x0, xy, yaw, orient = _lanes_scene(seed, n, spread)
        for rule in (CouplingRule(), CouplingRule(tail_time=0.0)):
            reference, axis, heading = path_pieces_numpy(x0, xy, yaw, orient, rule)
            got = kernels.path_pieces(
                xy, yaw, x0, axis, heading, rule.horizon, rule.accel, rule.tail_time, rule.tail_decel, rule.front,
                rule.rear,
            )  # fmt: skip
            for a, b in zip(got, reference, strict=True):
                assert a.shape == b.shape and np.array_equal(a, b)
            points, owner, ahead, pyaw, _ = reference
            args = (points, owner, ahead, pyaw, np.ascontiguousarray(x0[:, :2]), x0[:, 2].copy(), n)
            limits = (rule.path_gap, rule.follow_lateral, rule.follow_heading, rule.block_lateral)
            got = kernels.path_contacts(*args, *limits)
            want = path_contacts_numpy(*args, *limits)
            for a, b in zip(got, want, strict=True):
                assert np.array_equal(a, b)
            conflict, behind, blocking = got
            contacts += int(np.isfinite(conflict).sum() + np.isfinite(behind).sum())
            wider += int(np.sum(np.isfinite(blocking) & ~np.isfinite(behind)))
    assert contacts > 0 and wider > 0  # the scenes do meet, and some cars are in a way but off its path


def test_longest_path_levels_are_kahns_levels():
    from lmmcodrive.graphs import longest_path_levels

    rng = np.random.default_rng(3)
    for _ in range(200):
        k = int(rng.integers(1, 30))
        rank = rng.permutation(k)  # edges from lower to higher rank: acyclic
        m = int(rng.integers(0, 3 * k))
        u, w = rng.integers(0, k, m), rng.integers(0, k, m)
        keep = rank[u] < rank[w]
        before, after = u[keep], w[keep]
        want = np.zeros(k, dtype=int)
        for v in sorted(range(k), key=lambda v: rank[v]):  # in topological order
            into = before[after == v]
            if len(into):
                want[v] = want[into].max() + 1
        assert np.array_equal(longest_path_levels(k, before, after), want)
    assert np.array_equal(longest_path_levels(3, np.zeros(0, int), np.zeros(0, int)), [0, 0, 0])


def test_path_contacts_refuse_a_point_that_is_not_finite():
    from lmmcodrive.plan import kernels

    points = np.array([[0.0, 0.0], [np.nan, 1.0]])
    with pytest.raises(ValueError, match="not finite"):
        kernels.path_contacts(
            points, np.array([0, 1]), np.zeros(2), np.zeros(2), np.zeros((2, 2)), np.zeros(2), 2, 3.0, 1.0, 0.6, 2.2
        )


def _reset_arrays(lin, dual, slack):
    """The compiled reset as it was written before its loops (array expressions), the reference: compiled, since
    numba's ``np.minimum`` keeps the sign of a zero ``k`` where numpy's does not."""
    ku, kr, kp, ko = lin[6], lin[9], lin[12], lin[14]
    yu, zu, su, yr, zr, sr, yp, zp, pp, sp, yo, zo, so = dual
    pp[:] = 0.0
    if not slack:
        su[:] = 0.0
        sr[:] = 0.0
        sp[:] = 0.0
        so[:] = 0.0
        return
    su[:] = np.minimum(ku, 0.0) * (zu == 0.0)
    sr[:] = np.minimum(kr, 0.0) * (zr == 0.0)
    so[:] = np.minimum(ko, 0.0) * (zo == 0.0)
    for p in range(kp.shape[0]):
        for side in range(2):
            sp[p, side] = 0.5 * np.minimum(kp[p], 0.0) * (zp[p, side] == 0.0)
    yu[:] = zu
    yr[:] = zr
    yp[:] = zp
    yo[:] = zo


def test_reset_multipliers_is_the_array_version_to_the_bit():
    """The compiled reset (loops over the rows) against the array expressions it replaced, with zero copies,
    signed zeros and NaN among the rows; and, but for the sign of zeros, ``admm.DualState.reset_multipliers``."""
    import numba as nb

    from lmmcodrive.plan.kernels.admm import reset_multipliers

    reference = nb.njit(_reset_arrays)
    rng = np.random.default_rng(4)
    cars, steps, rows_per_pair, pairs, fixed = 3, 5, 7, 2, 2

    def rows(*shape):
        a = rng.normal(0.0, 1.0, shape)
        flat = a.reshape(-1)
        pick = rng.integers(0, flat.size, 3 * flat.size // 4)
        flat[pick[::3]], flat[pick[1::3]], flat[pick[2::3]] = 0.0, -0.0, np.nan
        return a

    lin = [np.zeros(1)] * 15
    lin[6], lin[9] = rows(cars, steps, 4), rows(cars, steps, 3)
    lin[12], lin[14] = rows(pairs, rows_per_pair, 4), rows(fixed, rows_per_pair, 4)
    lin = tuple(lin)
    for slack in (True, False):
        state = admm.DualState.zeros(cars, pairs, steps, rows_per_pair, fixed)
        for a in state.arrays():
            a[...] = rng.normal(0.0, 1.0, a.shape) * (rng.random(a.shape) < 0.5)  # half the copies zero
        compiled = [a.copy() for a in state.arrays()]
        want = [a.copy() for a in state.arrays()]
        reset_multipliers(lin, tuple(compiled), slack)
        reference(lin, tuple(want), slack)
        for got, ref in zip(compiled, want, strict=True):
            assert np.array_equal(got.view(np.int64), ref.view(np.int64))  # every bit, signed zeros too
        fields = dict(zip(("ku", "kr", "kp", "ko"), (lin[6], lin[9], lin[12], lin[14]), strict=True))
        state.reset_multipliers(SimpleNamespace(**fields), slack)
        for got, ref in zip(compiled, state.arrays(), strict=True):
            assert np.array_equal(got, ref, equal_nan=True)


@pytest.mark.parametrize("tail_time", [0.0, 2.4])
@pytest.mark.parametrize("seed", [8, 9, 10])
def test_the_linearisations_acting_blocks_are_the_scan_of_its_rows(seed, tail_time):
    """The outer iteration takes which pair and obstacle row blocks act from ``_linearize``, which marks them as it
    writes the rows; ``admm_inner`` scans the arrays for them (``_acting``). The same blocks, with and without
    braking tails, pairs and obstacles near and far."""
    from lmmcodrive.plan.kernels import admm as kernel

    X, U, ref = _perturbed("four_way", seed)
    s = admm.ADMMSettings(tail_time=tail_time)
    pairs = admm.coupled_pairs(X, np.zeros(len(X), int), s.couple_distance)
    E, JE = admm.braking_tails(X[:, -1], ref, s)
    fixed = np.roll(X, -1, axis=0) + np.array([6.0, -4.0, 0.0, 0.0])
    opairs = np.column_stack((np.arange(len(X)), np.arange(len(X))))
    OE = np.repeat(fixed[:, -1:], E.shape[1], axis=1)
    obstacles = admm.Obstacles(fixed, OE, np.ones(len(X)), opairs)
    arrays = admm.linearize(X, U, ref, pairs, P, ilqr.TrackingWeights(), s, obstacles=obstacles).arrays()
    lin, acting_p, acting_o = kernel._linearize.py_func(
        np.ascontiguousarray(X), np.ascontiguousarray(U), *admm.nearest_on_window(X[..., :2], ref),
        np.ascontiguousarray(ref.xy), np.ascontiguousarray(ref.room), ref.steer_reference(U.shape[1]),
        np.ascontiguousarray(ref.orient), np.ascontiguousarray(ref.knot, dtype=np.int64), pairs.astype(np.int64), E,
        JE, *obstacles.arrays(), P.dt, P.wheelbase,
        np.array([P.steer_max, P.accel_min, P.accel_max, *s.input_activation]), np.asarray(ilqr.TrackingWeights().q),
        np.asarray(ilqr.TrackingWeights().r), np.array([s.road_activation, s.speed_activation]),
        admm._ellipse_params(s),
    )  # fmt: skip
    for got, want in zip(lin, arrays, strict=True):
        assert np.array_equal(got, want)
    want_p, want_o = kernel._acting(lin[10], lin[11], lin[13])
    assert want_p.any() and not want_p.all()
    assert np.array_equal(acting_p, want_p) and np.array_equal(acting_o, want_o)


def test_the_dual_iterations_skip_only_rows_that_add_nothing():
    """``admm_inner`` skips the Jacobian products of row blocks that are all zero (far pairs): against its own
    Python body with every block taken as acting, on a real linearisation (four cars at a junction, an obstacle
    each) with nonzero copies and multipliers on the zero rows too, the plans, feedback and every dual array are
    the same (to the bit but for the sign of zeros); with every block taken as idle they are not."""
    from lmmcodrive.plan.kernels import admm as kernel

    X, U, ref = _perturbed("four_way", 8)
    s = admm.ADMMSettings(tail_time=0.0)
    pairs = admm.coupled_pairs(X, np.zeros(len(X), int), s.couple_distance)
    fixed = np.roll(X, -1, axis=0) + np.array([6.0, -4.0, 0.0, 0.0])
    opairs = np.column_stack((np.arange(len(X)), np.arange(len(X))))
    obstacles = admm.Obstacles(fixed, np.zeros((len(X), 0, 4)), np.ones(len(X)), opairs)
    lin = admm.linearize(X, U, ref, pairs, P, ilqr.TrackingWeights(), s, obstacles=obstacles).arrays()
    acting_p, acting_o = kernel._acting(lin[10], lin[11], lin[13])
    assert acting_p.any() and not acting_p.all() and not acting_o.all()  # both kinds of block are there
    rng = np.random.default_rng(3)
    state = admm.DualState.zeros(len(X), len(pairs), U.shape[1], U.shape[1], len(opairs))
    for a in state.arrays():
        a[...] = np.abs(rng.normal(0.0, 1.0, a.shape)) * (rng.random(a.shape) < 0.5)
    compiled, dense = [a.copy() for a in state.arrays()], [a.copy() for a in state.arrays()]
    args = (pairs.astype(np.int64), opairs.astype(np.int64))
    got = kernel.admm_inner(lin, *args, tuple(compiled), s.sigma, s.rho, s.mu, 3)
    every = lambda Ga, Gb, Go: (np.ones((len(Ga), 2, Ga.shape[1]), bool), np.ones(Go.shape[:2], bool))  # noqa: E731
    original = kernel._acting
    kernel._acting = every
    try:
        want = kernel.admm_inner.py_func(lin, *args, tuple(dense), s.sigma, s.rho, s.mu, 3)
    finally:
        kernel._acting = original
    for g, w in zip((*got, *compiled), (*want, *dense), strict=True):
        assert np.array_equal(g, w)
    kernel._acting = lambda Ga, Gb, Go: tuple(~a for a in every(Ga, Gb, Go))  # every block idle: not the same
    try:
        idle = kernel.admm_inner.py_func(lin, *args, tuple(a.copy() for a in state.arrays()), s.sigma, s.rho, s.mu, 3)
    finally:
        kernel._acting = original
    assert not np.array_equal(idle[0], got[0])
