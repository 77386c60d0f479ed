"""Cooperative motion planning by decentralized dual consensus ADMM (DESIGN §10, the paper's Algorithm 2).

Per outer iteration the group's nonlinear problem is linearised around the joint iterate ``(X, U)``: dynamics
``dx_{t+1} = A_t dx_t + B_t du_t`` (dx_0 = 0), the Gauss-Newton tracking model ``f_i`` of ``ilqr.quadratise``, and
constraint rows ``G w + k <= 0`` in three kinds of blocks:

- input rows (per vehicle, steps 0..T-1): ``+-delta``, ``+-a`` within their bounds, active only within
  ``input_activation`` of the bound;
- state rows (per vehicle, steps 1..T): ``|n' (p - p_ref)| <= b``, the lateral offset from the reference stays in
  the lane (the paper's bounded region S), active only within ``road_activation`` of the bound; and ``-v <= 0``
  where ``v < speed_activation`` and the vehicle brakes (vehicles stop, they do not reverse; the rollouts clip
  ``a >= -v / dt`` to match);
- pair rows (per coupled pair, steps 1..T): ``eps - l <= 0`` for a's two circles against b's ellipse and b's two
  circles against a's ellipse (``plan.collision``), active only where ``l < activation``.

The linearised problem ``min sum_i f_i(w_i) s.t. sum_i (G_i w_i + k_i) <= 0`` is solved through its dual. Each
vehicle keeps copies ``y, z`` and multipliers ``p, s`` of the rows it appears in only (its own rows, and the rows of
each pair it belongs to, whose constant ``k`` the two vehicles share equally), so a vehicle's work grows with its
neighbours, not with its group. One ADMM iteration, for every row block ``b`` a vehicle holds, with ``H`` the other
holders of the block (none, or the pair partner) and ``c_b = 1 / (sigma + 2 rho |H|)``::

    1. exchange y with the partner (the only message)
    2. p += rho sum_{j in H} (y - y_j);          s += sigma (y - z)
    3. r  = sigma z + rho sum_{j in H} (y + y_j) - p - s + k_share
    4. w  = argmin f_i(w) + 1/2 sum_b c_b || G_b w + r_b ||^2  under the linearised dynamics: one LQR pass
    5. y  = c_b (r_b + G_b w);                   z = max(0, y + s / sigma)

(This is DESIGN's step list with the rows written as ``G w + k <= 0``, so ``k`` enters step 3 with a plus sign and
the projection is onto the non-negative orthant.) After ``admm_iters`` iterations the nonlinear model is rolled out
with the last LQR feedback, ``u = clip(u_bar + K (x - x_bar) + alpha k)``, alpha in ``alphas``; all vehicles of a
group take the alpha with the smallest collision penalty, then the smallest tracking cost. ``p, s`` reset every
outer iteration (``s`` to the rows' slack with ``slack_start``, see ``DualState.reset_multipliers``), ``y, z``
warm-start. Why rows are active near their bounds only, and why ``s`` starts at the slack: docs/architecture.md
("Why grouped cars stopped"). A group stops after at least ``min_outer`` outer iterations when its relative
cost change is below ``tol`` and its collision penalty ``sum min(l, 0)^2`` is below ``penalty_per_vehicle * n``.

Several independent groups can be solved in one batch: pairs only join vehicles of the same group, and a group that
has converged is frozen while the others continue, so the answer per group is the same as solving it alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from lmmcodrive.config import PlannerConfig
from lmmcodrive.plan import ilqr, kernels
from lmmcodrive.plan.collision import EllipseModel, ellipse_rows, pair_values
from lmmcodrive.plan.dynamics import VehicleParams, jacobians, rollout_applied
from lmmcodrive.plan.reference import RefWindow

_GU = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # input rows: +delta, -delta, +a, -a


_DEFAULTS = PlannerConfig()  # the user-facing defaults (DESIGN §10) are defined once, in config.py


@dataclass(frozen=True)
class ADMMSettings:
    """Parameters of the cooperative planner; the shared ones default to ``PlannerConfig``'s (DESIGN §10)."""

    sigma: float = _DEFAULTS.sigma
    rho: float = _DEFAULTS.rho
    admm_iters: int = _DEFAULTS.admm_iters
    min_outer: int = _DEFAULTS.min_outer
    max_outer: int = _DEFAULTS.max_outer
    slack_start: bool = _DEFAULTS.slack_start
    tol: float = _DEFAULTS.admm_tol
    penalty_per_vehicle: float = _DEFAULTS.penalty_per_vehicle
    penalty_offset: float = _DEFAULTS.penalty_offset
    alphas: tuple[float, ...] = (1.0, 0.5)
    activation: float = 0.5
    road_half_width: float = _DEFAULTS.road_half_width
    road_activation: float = 0.5
    input_activation: tuple[float, float] = (0.05, 0.5)
    speed_activation: float = 1.0
    couple_distance: float = 15.0
    mu: float = 1e-6
    model: EllipseModel = field(default_factory=EllipseModel)


@dataclass(frozen=True)
class ADMMResult:
    """Solution of a batch of groups.

    Attributes:
        X, U: trajectories ``(N, T+1, 4)``, ``(N, T, 2)``.
        status: per group, ``converged`` or ``max_outer``.
        outer_iterations: per group; admm_iterations: total inner iterations run.
        consensus_residual, dual_residual: per inner iteration, max |y_i - y_j| over pair rows and
            sigma * max |z - z_prev|.
        collision_penalty: per group, final ``sum min(l, 0)^2``; cost: per vehicle tracking cost.
        pairs: the coupled pairs ``(P, 2)``; wall_time [s].
    """

    X: np.ndarray
    U: np.ndarray
    status: tuple[str, ...]
    outer_iterations: tuple[int, ...]
    admm_iterations: int
    consensus_residual: np.ndarray
    dual_residual: np.ndarray
    collision_penalty: np.ndarray
    cost: np.ndarray
    pairs: np.ndarray
    wall_time: float


@dataclass
class Linearization:
    """One outer iteration's linear-quadratic data (see the module docstring for the row layout)."""

    A: np.ndarray  # (N, T, 4, 4)
    B: np.ndarray  # (N, T, 4, 2)
    lx: np.ndarray  # (N, T+1, 4)
    lxx: np.ndarray  # (N, T+1, 4, 4)
    lu: np.ndarray  # (N, T, 2)
    luu: np.ndarray  # (N, T, 2, 2)
    ku: np.ndarray  # (N, T, 4) input rows, steps 0..T-1
    ou: np.ndarray  # (N, T, 4) 1 where an input row is active, else 0
    Gr: np.ndarray  # (N, T, 3, 4) state rows (road left, road right, speed), steps 1..T
    kr: np.ndarray  # (N, T, 3)
    Ga: np.ndarray  # (P, T, 4, 4) pair rows wrt the first vehicle, steps 1..T
    Gb: np.ndarray  # (P, T, 4, 4) wrt the second
    kp: np.ndarray  # (P, T, 4)


@dataclass
class DualState:
    """Per-row copies: own rows ``(N, T, 4)`` inputs and ``(N, T, 3)`` state; pair rows ``(P, 2, T, 4)``, side 0
    held by ``pairs[:, 0]`` and side 1 by ``pairs[:, 1]``."""

    yu: np.ndarray
    zu: np.ndarray
    su: np.ndarray
    yr: np.ndarray
    zr: np.ndarray
    sr: np.ndarray
    yp: np.ndarray
    zp: np.ndarray
    pp: np.ndarray
    sp: np.ndarray

    @classmethod
    def zeros(cls, n: int, n_pairs: int, T: int) -> DualState:
        z = np.zeros
        return cls(
            z((n, T, 4)),
            z((n, T, 4)),
            z((n, T, 4)),
            z((n, T, 3)),
            z((n, T, 3)),
            z((n, T, 3)),
            z((n_pairs, 2, T, 4)),
            z((n_pairs, 2, T, 4)),
            z((n_pairs, 2, T, 4)),
            z((n_pairs, 2, T, 4)),
        )

    def reset_multipliers(self, lin: Linearization | None = None, slack: bool = True) -> None:
        """Start an outer iteration: ``p = 0``; ``s = 0`` (DESIGN) or, with ``slack``, ``s`` at its fixed-point
        value for a zero step: the row's slack ``min(k, 0)`` where its copy ``z`` is zero (split equally between
        the two holders of a pair row), with ``y = z`` so that the first ``s`` update adds nothing.

        With ``s = 0`` every row in the activation band acts, in the first dual iteration, as if it were tight:
        the primal step is pulled towards the row's bound (inputs towards the middle of their box, cars in a
        coupled pair towards each other until ``l = eps``); with two dual iterations per linearisation that bias
        dominates the step. See docs/architecture.md."""
        self.pp[:] = 0.0
        if lin is None or not slack:
            self.su[:] = self.sr[:] = self.sp[:] = 0.0
            return
        self.su = np.minimum(lin.ku, 0.0) * (self.zu == 0.0)
        self.sr = np.minimum(lin.kr, 0.0) * (self.zr == 0.0)
        self.sp = 0.5 * np.minimum(lin.kp, 0.0)[:, None] * (self.zp == 0.0)
        self.yu, self.yr, self.yp = self.zu.copy(), self.zr.copy(), self.zp.copy()


def coupled_pairs(X: np.ndarray, labels: np.ndarray, distance: float) -> np.ndarray:
    """Pairs ``(P, 2)`` (i < j) of the same group whose trajectories come within ``distance`` [m] at a common step."""
    n = len(X)
    i, j = np.triu_indices(n, k=1)
    same = labels[i] == labels[j]
    i, j = i[same], j[same]
    if len(i) == 0:
        return np.zeros((0, 2), dtype=int)
    gap = np.linalg.norm(X[i, :, :2] - X[j, :, :2], axis=-1).min(axis=1)
    keep = gap < distance
    return np.column_stack((i[keep], j[keep])).astype(int)


def linearize(X, U, ref: RefWindow, pairs, p: VehicleParams, w: ilqr.TrackingWeights, s: ADMMSettings):
    """Dynamics, cost model and constraint rows around ``(X, U)``."""
    A, B = jacobians(X[:, :-1], U, p)
    _, refs = ilqr.evaluate(X, U, ref, w)
    lx, lxx, lu, luu = ilqr.quadratise(X, U, refs, w)
    ku = np.stack(
        (U[..., 0] - p.steer_max, -U[..., 0] - p.steer_max, U[..., 1] - p.accel_max, p.accel_min - U[..., 1]), axis=-1
    )
    margin = np.repeat(np.asarray(s.input_activation, dtype=float), 2)
    ou = (ku > -margin).astype(float)  # an input row is active near its bound only (see the module docstring)
    ku = ku * ou
    foot, yaw, _ = refs
    n = np.stack((-np.sin(yaw[:, 1:]), np.cos(yaw[:, 1:])), -1)  # (N, T, 2)
    lateral = np.sum(n * (X[:, 1:, :2] - foot[:, 1:]), -1)
    active = np.abs(lateral) > s.road_half_width - s.road_activation
    Gr = np.zeros((*lateral.shape, 3, 4))
    Gr[..., 0, :2] = n
    Gr[..., 1, :2] = -n
    Gr[..., :2, :] *= active[..., None, None]
    slow = (X[:, 1:, 3] < s.speed_activation) & (U[..., 1] < 0.0)  # stopping: keep v >= 0 in the linear model
    Gr[..., 2, 3] = -1.0 * slow
    kr = np.stack((lateral - s.road_half_width, -lateral - s.road_half_width, -X[:, 1:, 3]), -1)
    kr[..., :2] *= active[..., None]
    kr[..., 2] *= slow
    T = U.shape[1]
    if len(pairs):
        xa, xb = X[pairs[:, 0], 1:], X[pairs[:, 1], 1:]
        l1, da1, db1 = ellipse_rows(xa, xb, s.model)  # a's circles vs b's ellipse
        l2, da2, db2 = ellipse_rows(xb, xa, s.model)  # b's circles vs a's ellipse
        lval = np.concatenate([l1, l2], -1)
        on = lval < s.activation
        Ga = -np.concatenate([da1, db2], axis=-2) * on[..., None]
        Gb = -np.concatenate([db1, da2], axis=-2) * on[..., None]
        kp = (s.model.eps - lval) * on
    else:
        Ga = Gb = np.zeros((0, T, 4, 4))
        kp = np.zeros((0, T, 4))
    return Linearization(A, B, lx, lxx, lu, luu, ku, ou, Gr, kr, Ga, Gb, kp)


def lqr_step(lin: Linearization, index, aug, factor: ilqr.RiccatiFactor | None = None):
    """Primal step for the vehicles ``index``: LQR on the cost model plus the augmented row terms
    ``aug = (lx_add, lxx_add, lu_add, luu_add)``; returns ``dX: (n, T+1, 4)``, ``dU: (n, T, 2)``, ``K``, ``k``.

    The Hessians do not change between the ADMM iterations of one outer iteration (only ``r`` does), so a
    ``factor`` from the first iteration can be passed back in; then only the vector recursion runs."""
    lx, lu = lin.lx[index] + aug[0], lin.lu[index] + aug[2]
    if factor is None:
        A, B = lin.A[index], lin.B[index]
        factor = ilqr.riccati_factor(A, B, lin.lxx[index] + aug[1], lin.luu[index] + aug[3], 1e-6)
    K, k = factor.K, ilqr.riccati_solve(factor, lx, lu)
    dX, dU = kernels.lqr_forward(factor.A, factor.B, K, k)
    return dX, dU, K, k, factor


def own_terms(lin: Linearization, index, ru: np.ndarray, rr: np.ndarray, sigma: float):
    """Augmented terms of a vehicle's own rows (c = 1 / sigma): contributions to lx, lxx, lu, luu."""
    c = 1.0 / sigma
    n, T = ru.shape[:2]
    ou = lin.ou[index]
    lu = c * np.einsum("ri,ntr->nti", _GU, ou * ru)
    luu = c * np.einsum("ri,ntr,rj->ntij", _GU, ou, _GU)
    Gr = lin.Gr[index]
    lx = np.zeros((n, T + 1, 4))
    lxx = np.zeros((n, T + 1, 4, 4))
    lx[:, 1:] = c * np.einsum("ntri,ntr->nti", Gr, rr)
    lxx[:, 1:] = c * np.einsum("ntri,ntrj->ntij", Gr, Gr)
    return lx, lxx, lu, luu


def pair_terms(G: np.ndarray, r: np.ndarray, c: float):
    """Augmented terms of one side of pair rows: ``G: (P, T, 4, 4)``, ``r: (P, T, 4)`` -> lx (P, T, 4), lxx."""
    return c * np.einsum("ptri,ptr->pti", G, r), c * np.einsum("ptri,ptrj->ptij", G, G)


def admm_iteration(lin: Linearization, st: DualState, pairs: np.ndarray, s: ADMMSettings, factor=None):
    """One ADMM iteration of every vehicle (batched); returns ``(dX, dU, K, k, factor)`` of the primal step (pass
    ``factor`` back in for the next iteration of the same linearisation)."""
    n = lin.A.shape[0]
    # 2. multipliers (pair rows: the partner's copy is the other side)
    other = st.yp[:, ::-1]
    st.pp += s.rho * (st.yp - other)
    st.sp += s.sigma * (st.yp - st.zp)
    st.su += s.sigma * (st.yu - st.zu)
    st.sr += s.sigma * (st.yr - st.zr)
    # 3. r
    rp = s.sigma * st.zp + s.rho * (st.yp + other) - st.pp - st.sp + 0.5 * lin.kp[:, None]
    ru = s.sigma * st.zu - st.su + lin.ku
    rr = s.sigma * st.zr - st.sr + lin.kr
    # 4. primal: own rows plus the pair rows each vehicle holds, scattered onto vehicles
    lx, lxx, lu, luu = own_terms(lin, np.arange(n), ru, rr, s.sigma)
    cp = 1.0 / (s.sigma + 2.0 * s.rho)
    if len(pairs):
        kernels.add_pair_terms(lin.Ga, lin.Gb, np.ascontiguousarray(rp), pairs, cp, lx, lxx)
    dX, dU, K, k, factor = lqr_step(lin, np.arange(n), (lx, lxx, lu, luu), factor)
    # 5. y and z
    st.yu = (1.0 / s.sigma) * (ru + lin.ou * np.einsum("ri,nti->ntr", _GU, dU))
    st.yr = (1.0 / s.sigma) * (rr + np.einsum("ntri,nti->ntr", lin.Gr, dX[:, 1:]))
    if len(pairs):
        st.yp = kernels.pair_copies(lin.Ga, lin.Gb, np.ascontiguousarray(rp), pairs, dX, cp)
    st.zu = np.maximum(0.0, st.yu + st.su / s.sigma)
    st.zr = np.maximum(0.0, st.yr + st.sr / s.sigma)
    st.zp = np.maximum(0.0, st.yp + st.sp / s.sigma)
    return dX, dU, K, k, factor


def _group_sums(values: np.ndarray, labels: np.ndarray, n_groups: int) -> np.ndarray:
    out = np.zeros((values.shape[0], n_groups)) if values.ndim == 2 else np.zeros(n_groups)
    if values.ndim == 2:
        for a in range(values.shape[0]):
            np.add.at(out[a], labels, values[a])
    else:
        np.add.at(out, labels, values)
    return out


def _pair_penalty(X: np.ndarray, pairs: np.ndarray, model: EllipseModel, offset: float = 0.0) -> np.ndarray:
    """Penalty ``sum min(l - offset, 0)^2`` per pair ``(P,)`` over steps 1..T."""
    if len(pairs) == 0:
        return np.zeros(0)
    return np.sum(np.minimum(pair_values(X, pairs, model)[:, 1:] - offset, 0.0) ** 2, axis=(1, 2))


def solve(
    x0: np.ndarray,
    U0: np.ndarray,
    ref: RefWindow,
    labels: np.ndarray,
    p: VehicleParams,
    w: ilqr.TrackingWeights = ilqr.TrackingWeights(),
    s: ADMMSettings = ADMMSettings(),
) -> ADMMResult:
    """Plan the vehicles ``x0: (N, 4)`` in the groups given by ``labels: (N,)`` from inputs ``U0: (N, T, 2)``."""
    t_start = time.perf_counter()
    labels = np.asarray(labels)
    _, labels = np.unique(labels, return_inverse=True)
    n_groups = int(labels.max()) + 1 if len(labels) else 0
    X, U = rollout_applied(x0, U0, p)
    pairs = coupled_pairs(X, labels, s.couple_distance)
    i, j = np.triu_indices(len(x0), k=1)
    group_pairs = np.column_stack((i, j))[labels[i] == labels[j]].astype(int)
    pair_group = labels[group_pairs[:, 0]] if len(group_pairs) else np.zeros(0, dtype=int)
    size = np.bincount(labels, minlength=n_groups)
    st = DualState.zeros(len(x0), len(pairs), U.shape[1])
    J = ilqr.tracking_cost(X, U, ref, w)
    Jg = _group_sums(J, labels, n_groups)
    active = np.ones(n_groups, dtype=bool)
    converged = np.zeros(n_groups, dtype=bool)
    outer = np.zeros(n_groups, dtype=int)
    penalty_g = _group_sums(_pair_penalty(X, group_pairs, s.model, s.penalty_offset), pair_group, n_groups)
    cons_hist, dual_hist = [], []
    inner = 0
    alphas = np.asarray(s.alphas)
    while active.any():
        lin = linearize(X, U, ref, pairs, p, w, s)
        st.reset_multipliers(lin, s.slack_start)
        factor = None
        for _ in range(s.admm_iters):
            zprev = (st.zu.copy(), st.zr.copy(), st.zp.copy())
            _, _, K, k, factor = admm_iteration(lin, st, pairs, s, factor)
            inner += 1
            cons_hist.append(float(np.abs(st.yp[:, 0] - st.yp[:, 1]).max()) if len(pairs) else 0.0)
            dz = max(
                float(np.abs(a - b).max()) if a.size else 0.0 for a, b in zip((st.zu, st.zr, st.zp), zprev, strict=True)
            )
            dual_hist.append(s.sigma * dz)
        Xn, Un = ilqr.feedback_rollout(X, U, K, k, alphas, p)
        Jn = ilqr.tracking_cost(Xn, Un, ref, w)  # (nA, N)
        pen = np.stack(
            [
                _group_sums(_pair_penalty(Xn[a], group_pairs, s.model, s.penalty_offset), pair_group, n_groups)
                for a in range(len(alphas))
            ]
        )  # (nA, G)
        Jn_g = _group_sums(Jn, labels, n_groups)
        order = np.lexsort((Jn_g, np.round(pen, 12)), axis=0)[0]  # smallest penalty, then smallest cost
        pick = order[labels]
        upd = active[labels]
        X = np.where(upd[:, None, None], Xn[pick, np.arange(len(x0))], X)
        U = np.where(upd[:, None, None], Un[pick, np.arange(len(x0))], U)
        J_new = Jn_g[order, np.arange(n_groups)]
        pen_new = pen[order, np.arange(n_groups)]
        rel = np.abs(Jg - J_new) / np.maximum(np.abs(Jg), 1e-9)
        outer += active
        ok = active & (outer >= s.min_outer) & (rel < s.tol) & (pen_new < s.penalty_per_vehicle * size)
        converged |= ok
        Jg = np.where(active, J_new, Jg)
        penalty_g = np.where(active, pen_new, penalty_g)
        active &= ~(ok | (outer >= s.max_outer))
    status = tuple("converged" if c else "max_outer" for c in converged)
    return ADMMResult(
        X,
        U,
        status,
        tuple(int(o) for o in outer),
        inner,
        np.asarray(cons_hist),
        np.asarray(dual_hist),
        penalty_g,
        ilqr.tracking_cost(X, U, ref, w),
        pairs,
        time.perf_counter() - t_start,
    )
