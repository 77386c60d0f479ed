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
  circles against a's ellipse (``plan.collision``), active only where ``l < activation``. A car that reverses out
  of a deadlock (``RefWindow.orient`` -1, ``sim.backoff``) keeps ``l >= reverse_margin`` (0) instead with the cars
  of its knot (the same ``RefWindow.knot``), which hold still meanwhile: sliding back past the nose of a car that
  stands beside it takes its front circle through that car's ellipse well clear of its box (``l`` 0.02 at a
  1.7 m gap in the four-car knot of the tests), and with ``eps`` it could not move at all;
- braking-tail rows (per coupled pair, with ``tail_time > 0``): the same rows for the states both vehicles would
  reach ``tau = tail_step, 2 tail_step, ..`` seconds after the horizon braking at ``tail_decel`` along their
  references (``braking_tails``), linearised onto the terminal states. A plan that keeps them leaves every car of
  the group a way to stop without contact, which the next round can take (the 1.5 s horizon is shorter than the
  2 s a car needs to stop from 10 m/s). A tail row counts only while its ``l`` falls along the tail;
- obstacle rows (per vehicle and ``Obstacles`` pair): the same pair rows and tail rows against a trajectory the
  vehicle cannot change, linearised with respect to the vehicle alone and held by it alone, as its own rows
  (``c = 1 / sigma``, the whole ``k``, no message): a follower against its leader's worst case
  (``plan.coupling``). Their penalty in the line search and the stopping rule counts ``l`` below
  ``obstacle_offset`` (0.16, where boxes can touch) as a violation, not below 0: a follower is in no group with its
  leader, so the retry that checks a group's footprints never sees the pair, and a follower's plan accepted at
  ``l = 0.015`` against its leader's worst case touched the leader's own plan (Town10HD, FCFS episode 2, 184 s: a
  car merging 4 m behind a faster one whose plan drifted towards it within its lane).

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

After the start's rollout and its coupled pairs, a solve is one compiled call (``plan.kernels.solve_groups``):
each outer iteration linearises (``linearize``), runs the ``admm_iters`` dual iterations (``admm_inner``), rolls
the feedback out for every step size and scores the candidates (``score_candidates``: tracking cost, collision
penalty, and the references and braking tails the next linearisation reuses), in ``outer_iteration``; the line
search and the stopping rule run in ``outer_loop``, and the retirement of stopped components in
``solve_groups``. ``plan.admm_agents`` keeps the same iteration written per vehicle in numpy, with explicit
messages, and a test checks that both agree.

Several independent groups can be solved in one batch: pairs only join vehicles of the same group, and a group that
has stopped leaves the batch while the others continue, so the answer per group is the same as solving it alone
and costs what it would alone. Within a group, vehicles that no chain of coupled pairs joins share no row, so
each connected component of the pair graph is solved as its own problem (own step size and stopping rule); the
result reports per group (converged when all its components are, their largest iteration count).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np

from lmmcodrive.config import PlannerConfig
from lmmcodrive.graphs import all_pairs, components
from lmmcodrive.plan import ilqr, kernels
from lmmcodrive.plan.collision import EllipseModel
from lmmcodrive.plan.dynamics import VehicleParams, rollout_applied
from lmmcodrive.plan.reference import RefWindow, nearest_on_window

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
    obstacle_offset: float = _DEFAULTS.retry_offset
    alphas: tuple[float, ...] = (1.0, 0.5)
    activation: float = 0.5
    road_activation: float = 0.5
    input_activation: tuple[float, float] = (0.05, 0.5)
    speed_activation: float = 1.0
    couple_distance: float = 15.0
    mu: float = 1e-6
    tail_time: float = _DEFAULTS.tail_time
    tail_step: float = 0.3
    tail_decel: float = _DEFAULTS.tail_decel
    reverse_margin: float = 0.0
    model: EllipseModel = field(default_factory=EllipseModel)

    @cached_property
    def tail_taus(self) -> np.ndarray:
        """Times after the horizon's end at which the braking tails are constrained [s] (empty: no tails)."""
        if self.tail_time <= 0.0:
            return np.zeros(0)
        return np.arange(1, int(np.ceil(self.tail_time / self.tail_step - 1e-9)) + 1) * self.tail_step


@dataclass(frozen=True)
class ADMMResult:
    """Solution of a batch of groups.

    Attributes:
        X, U: trajectories ``(N, T+1, 4)``, ``(N, T, 2)``.
        status: per group, ``converged`` or ``max_outer``.
        outer_iterations: per group; admm_iterations: total inner iterations run.
        consensus_residual, dual_residual: per inner iteration, max |y_i - y_j| over pair rows and
            sigma * max |z - z_prev|.
        collision_penalty: per group, final ``sum min(l - penalty_offset, 0)^2`` over steps 1..T and the braking
            tails of every pair of its coupled components (``score``).
        pairs: the coupled pairs ``(P, 2)``; wall_time [s].
        ref, weights: the windows and weights tracked, for ``cost``.
    """

    X: np.ndarray
    U: np.ndarray
    status: tuple[str, ...]
    outer_iterations: tuple[int, ...]
    admm_iterations: int
    consensus_residual: np.ndarray
    dual_residual: np.ndarray
    collision_penalty: np.ndarray
    pairs: np.ndarray
    wall_time: float
    ref: RefWindow
    weights: ilqr.TrackingWeights

    @property
    def cost(self) -> np.ndarray:
        """The tracking cost per vehicle ``(N,)``, computed when asked (the planner never asks)."""
        return ilqr.tracking_cost(self.X, self.U, self.ref, self.weights)


@dataclass(frozen=True)
class Obstacles:
    """Trajectories that some vehicles plan against and cannot change (``plan.coupling``: a follower against its
    leader's worst case): states ``X: (M, T+1, 4)``, their braking-tail states ``E: (M, J, 4)`` at the settings'
    ``tail_taus`` after the horizon, footprint orientations ``orient: (M,)`` (``RefWindow.orient``), and ``pairs:
    (O, 2)``, each a vehicle row and the obstacle it keeps clear of. A vehicle holds the rows of its obstacle pairs
    alone, as it holds its input and road rows."""

    X: np.ndarray
    E: np.ndarray
    orient: np.ndarray
    pairs: np.ndarray

    @classmethod
    def none(cls, T: int, J: int) -> Obstacles:
        """No obstacle, for a horizon of ``T`` steps and ``J`` tail states."""
        return cls(np.zeros((0, T + 1, 4)), np.zeros((0, J, 4)), np.zeros(0), np.zeros((0, 2), dtype=np.int64))

    def with_standing(self, states: np.ndarray, rows: np.ndarray) -> Obstacles:
        """These obstacles and cars standing still at ``states: (S, 4)``, the one of row ``rows[k]`` kept clear
        of by that row alone."""
        T1, J = self.X.shape[1], self.E.shape[1]
        first = len(self.X)
        return Obstacles(
            np.concatenate((self.X, np.repeat(states[:, None], T1, axis=1))),
            np.concatenate((self.E, np.repeat(states[:, None], J, axis=1))),
            np.concatenate((self.orient, np.ones(len(states)))),
            np.concatenate((self.pairs, np.column_stack((rows, first + np.arange(len(states)))))).astype(np.int64),
        )

    def take(self, rows: np.ndarray) -> Obstacles:
        """The obstacle pairs of the vehicles ``rows`` (an index array; a vehicle may appear more than once),
        renumbered as positions in ``rows``."""
        position, k = np.nonzero(np.asarray(rows)[:, None] == self.pairs[None, :, 0])
        return Obstacles(self.X, self.E, self.orient, np.column_stack((position, self.pairs[k, 1])).astype(np.int64))

    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(X, E, orient, pairs)`` as the kernels take them."""
        return (
            np.ascontiguousarray(self.X, dtype=float),
            np.ascontiguousarray(self.E, dtype=float),
            np.ascontiguousarray(self.orient, dtype=float),
            np.ascontiguousarray(self.pairs, dtype=np.int64).reshape(-1, 2),
        )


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
    Ga: np.ndarray  # (P, R, 4, 4) pair rows wrt the first vehicle: steps 1..T, then R - T tail rows (on state T)
    Gb: np.ndarray  # (P, R, 4, 4) wrt the second
    kp: np.ndarray  # (P, R, 4)
    Go: np.ndarray  # (O, R, 4, 4) obstacle rows wrt their car (steps 1..T, then the tail rows)
    ko: np.ndarray  # (O, R, 4)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return tuple(getattr(self, f.name) for f in fields(self))

    def row_state(self) -> np.ndarray:
        """The state index ``(R,)`` each pair-row step constrains (tail rows constrain state T)."""
        T = self.ku.shape[1]
        return np.minimum(np.arange(1, self.kp.shape[1] + 1), T)


@dataclass
class DualState:
    """Per-row copies: own rows ``(N, T, 4)`` inputs and ``(N, T, 3)`` state; pair rows ``(P, 2, R, 4)``, side 0
    held by ``pairs[:, 0]`` and side 1 by ``pairs[:, 1]``; obstacle rows ``(O, R, 4)``, held by their car."""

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
    yo: np.ndarray
    zo: np.ndarray
    so: np.ndarray

    @classmethod
    def zeros(cls, n: int, n_pairs: int, T: int, R: int | None = None, n_obstacle_pairs: int = 0) -> DualState:
        """All zero; ``R`` pair-row steps (default ``T``: no tail rows)."""
        R = T if R is None else R
        z = np.zeros
        own = [z((n, T, 4)) for _ in range(3)] + [z((n, T, kernels.NR)) for _ in range(3)]
        shared = [z((n_pairs, 2, R, 4)) for _ in range(4)]
        return cls(*own, *shared, *(z((n_obstacle_pairs, R, 4)) for _ in range(3)))

    def arrays(self) -> tuple[np.ndarray, ...]:
        return tuple(getattr(self, f.name) for f in fields(self))

    def reset_multipliers(self, lin: Linearization, slack: bool = True) -> None:
        """Start an outer iteration: ``p = 0``; ``s = 0`` (DESIGN) or, with ``slack``, ``s`` at its fixed-point
        value for a zero step: the row's slack ``min(k, 0)`` where its copy ``z`` is zero (split equally between
        the two holders of a pair row), with ``y = z`` so that the first ``s`` update adds nothing.

        With ``s = 0`` every row in the activation band acts, in the first dual iteration, as if it were tight:
        the primal step is pulled towards the row's bound (inputs towards the middle of their box, cars in a
        coupled pair towards each other until ``l = eps``); with two dual iterations per linearisation that bias
        dominates the step. See docs/architecture.md."""
        self.pp[:] = 0.0
        if not slack:
            self.su[:] = self.sr[:] = self.sp[:] = self.so[:] = 0.0
            return
        self.su = np.minimum(lin.ku, 0.0) * (self.zu == 0.0)
        self.sr = np.minimum(lin.kr, 0.0) * (self.zr == 0.0)
        self.sp = 0.5 * np.minimum(lin.kp, 0.0)[:, None] * (self.zp == 0.0)
        self.so = np.minimum(lin.ko, 0.0) * (self.zo == 0.0)
        self.yu, self.yr, self.yp, self.yo = self.zu.copy(), self.zr.copy(), self.zp.copy(), self.zo.copy()


def braking_tails(XT: np.ndarray, ref: RefWindow, s: ADMMSettings) -> tuple[np.ndarray, np.ndarray]:
    """Braking tails of terminal states ``XT: (..., N, 4)``: the states ``s.tail_taus`` after the horizon's end
    if every vehicle braked at ``s.tail_decel`` along its reference from there, ``E: (..., N, J, 4)``, and their
    Jacobians with respect to the terminal state ``(..., N, J, 4, 4)`` (``plan.kernels.tail_states``)."""
    taus = s.tail_taus
    lead = XT.shape[:-1]
    owner = np.broadcast_to(np.arange(ref.xy.shape[0]), lead).reshape(-1)
    flat = np.ascontiguousarray(XT, dtype=float).reshape(-1, 4)
    E, J = kernels.tail_states(flat, owner, ref.xy, ref.yaw, taus, s.tail_decel)
    return E.reshape(*lead, len(taus), 4), J.reshape(*lead, len(taus), 4, 4)


def coupled_pairs(X: np.ndarray, labels: np.ndarray, distance: float, E: np.ndarray | None = None) -> np.ndarray:
    """Pairs ``(P, 2)`` (i < j) of the same group whose trajectories (and braking tails ``E: (N, J, 4)``, if
    given) come within ``distance`` [m] at a common step."""
    n = len(X)
    i, j = all_pairs(n)
    same = labels[i] == labels[j]
    i, j = i[same], j[same]
    if len(i) == 0:
        return np.zeros((0, 2), dtype=int)
    E = np.zeros((n, 0, 4)) if E is None else E
    gap = kernels.nearest_at_a_step(np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(E, dtype=float), i, j)
    keep = gap < distance
    return np.column_stack((i[keep], j[keep])).astype(int)


def _ellipse_params(s: ADMMSettings) -> np.ndarray:
    m = s.model
    inv = (1.0 / m.semi_axes[0], 1.0 / m.semi_axes[1])
    return np.array([*m.circle_offsets, *inv, m.center_offset, m.eps, s.activation, s.reverse_margin])


def linearize(
    X,
    U,
    ref: RefWindow,
    pairs,
    p: VehicleParams,
    w: ilqr.TrackingWeights,
    s: ADMMSettings,
    refs=None,
    tails=None,
    obstacles: Obstacles | None = None,
):
    """Dynamics, cost model and constraint rows around ``(X, U)`` (compiled, ``plan.kernels.linearize``), with
    the pair rows of the braking tails of ``X``'s terminal states when ``s.tail_time > 0``, and the rows of the
    ``obstacles`` pairs. ``refs = (foot, yaw, v_ref)`` at every state and ``tails = (E, dE/dx_T)``, when given,
    are those of ``X`` (from ``score``)."""
    foot, yaw, vref = nearest_on_window(X[..., :2], ref) if refs is None else refs
    E, JE = braking_tails(X[:, -1], ref, s) if tails is None else tails
    obstacles = obstacles or Obstacles.none(U.shape[1], E.shape[1])
    arrays = kernels.linearize(
        np.ascontiguousarray(X, dtype=float),
        np.ascontiguousarray(U, dtype=float),
        foot,
        yaw,
        vref,
        np.ascontiguousarray(ref.xy, dtype=float),
        np.ascontiguousarray(ref.room, dtype=float),
        ref.steer_reference(U.shape[1]),
        np.ascontiguousarray(ref.orient, dtype=float),
        np.ascontiguousarray(ref.knot, dtype=np.int64),
        np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2),
        E,
        JE,
        *obstacles.arrays(),
        p.dt,
        p.wheelbase,
        np.array([p.steer_max, p.accel_min, p.accel_max, *s.input_activation], dtype=float),
        np.asarray(w.q, dtype=float),
        np.asarray(w.r, dtype=float),
        np.array([s.road_activation, s.speed_activation]),
        _ellipse_params(s),
    )
    return Linearization(*arrays)


def admm_iterations(
    lin: Linearization,
    st: DualState,
    pairs: np.ndarray,
    s: ADMMSettings,
    iters: int,
    obstacle_pairs: np.ndarray | None = None,
):
    """``iters`` ADMM iterations of every vehicle (steps 2-5, batched and compiled: ``plan.kernels.admm_inner``);
    ``st`` is updated in place. Returns the last primal step ``dX: (N, T+1, 4)``, ``dU: (N, T, 2)``, its LQR
    feedback ``K, k``, and the consensus and dual residuals of every iteration."""
    pairs = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    opairs = np.zeros((0, 2), dtype=np.int64) if obstacle_pairs is None else obstacle_pairs
    opairs = np.ascontiguousarray(opairs, dtype=np.int64).reshape(-1, 2)
    if len(opairs) != len(lin.ko):
        raise ValueError(f"{len(lin.ko)} obstacle pairs were linearised, {len(opairs)} given")
    return kernels.admm_inner(lin.arrays(), pairs, opairs, st.arrays(), s.sigma, s.rho, s.mu, iters)


@dataclass(frozen=True)
class Scores:
    """Candidates ``(nA, ...)`` as the line search sees them (``score``): tracking cost per vehicle ``cost``, its
    sums per group ``group_cost`` and the collision penalty per group ``group_penalty`` ``(nA, G)``; the
    references at every state ``refs = (foot, yaw, v_ref)`` and the braking tails ``tails = (E, dE/dx_T)``."""

    cost: np.ndarray
    group_cost: np.ndarray
    group_penalty: np.ndarray
    refs: tuple[np.ndarray, np.ndarray, np.ndarray]
    tails: tuple[np.ndarray, np.ndarray]


def score(
    X,
    U,
    ref: RefWindow,
    labels,
    pairs,
    n_groups: int,
    w: ilqr.TrackingWeights,
    s: ADMMSettings,
    obstacles: Obstacles | None = None,
) -> Scores:
    """Tracking cost, collision penalty (``kernels.pair_penalty`` of ``pairs``, by the group of their first vehicle,
    and of the ``obstacles`` pairs, by the group of their vehicle) and the data the next linearisation needs, of
    candidates ``X: (nA, N, T+1, 4)``, ``U: (nA, N, T, 2)`` in groups ``labels: (N,)`` (compiled,
    ``plan.kernels.score_candidates``)."""
    pairs = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    labels = np.asarray(labels, dtype=np.int64)
    OX, OE, oorient, opairs = (obstacles or Obstacles.none(U.shape[-2], len(s.tail_taus))).arrays()
    cost, cost_g, pen_g, foot, yaw, v, E, JE = kernels.score_candidates(
        np.ascontiguousarray(X, dtype=float),
        np.ascontiguousarray(U, dtype=float),
        ref.xy,
        ref.yaw,
        ref.v,
        ref.steer_reference(U.shape[-2]),
        np.asarray(w.q, dtype=float),
        np.asarray(w.r, dtype=float),
        s.tail_taus,
        s.tail_decel,
        labels,
        pairs,
        labels[pairs[:, 0]],
        n_groups,
        np.ascontiguousarray(ref.orient, dtype=float),
        _ellipse_params(s),
        s.penalty_offset,
        OX,
        OE,
        opairs,
        oorient,
        max(s.penalty_offset, s.obstacle_offset),
    )
    return Scores(cost, cost_g, pen_g, (foot, yaw, v), (E, JE))


def _dense_labels(labels) -> np.ndarray:
    """``np.unique(labels, return_inverse=True)[1]``: each label's rank among the distinct labels, without
    numpy's sort machinery (50 us for the handful of labels of a round's groups)."""
    values = np.asarray(labels).ravel().tolist()
    rank = {v: k for k, v in enumerate(sorted(set(values)))}
    return np.array([rank[v] for v in values], dtype=np.intp)


def _group_sums(values: np.ndarray, labels: np.ndarray, n_groups: int) -> np.ndarray:
    """Sums over the last axis of ``values`` by ``labels``: ``(..., M)`` -> ``(..., n_groups)``."""
    if values.ndim == 1:  # in label order, as np.add.at adds them
        return np.bincount(labels, weights=values, minlength=n_groups)
    out = np.zeros((*values.shape[:-1], n_groups))
    np.add.at(np.moveaxis(out, -1, 0), labels, np.moveaxis(values, -1, 0))
    return out


def _kernel_parameters(p: VehicleParams, w: ilqr.TrackingWeights, s: ADMMSettings) -> tuple[tuple, tuple, tuple]:
    """The constant arguments of ``kernels.outer_iteration``: ``model``, ``weights`` and ``settings``."""
    limits = np.array([p.steer_max, p.accel_min, p.accel_max, *s.input_activation], dtype=float)
    model = (float(p.dt), float(p.wheelbase), limits)
    weights = (np.asarray(w.q, dtype=float), np.asarray(w.r, dtype=float))
    settings = (
        np.array([s.road_activation, s.speed_activation], dtype=float),
        _ellipse_params(s),
        float(s.sigma),
        float(s.rho),
        float(s.mu),
        int(s.admm_iters),
        bool(s.slack_start),
        np.asarray(s.alphas, dtype=float),
        np.asarray(s.tail_taus, dtype=float),
        float(s.tail_decel),
        float(s.penalty_offset),
        float(max(s.penalty_offset, s.obstacle_offset)),
    )
    return model, weights, settings


def _window(ref: RefWindow, T: int) -> tuple[np.ndarray, ...]:
    """The reference windows as ``kernels.outer_iteration`` takes them: ``(xy, yaw, v, room, steer, orient,
    knot)``."""
    c = np.ascontiguousarray
    return (
        c(ref.xy, dtype=float),
        c(ref.yaw, dtype=float),
        c(ref.v, dtype=float),
        c(ref.room, dtype=float),
        ref.steer_reference(T),
        c(ref.orient, dtype=float),
        c(ref.knot, dtype=np.int64),
    )


def solve(
    x0: np.ndarray,
    U0: np.ndarray,
    ref: RefWindow,
    labels: np.ndarray,
    p: VehicleParams,
    w: ilqr.TrackingWeights = ilqr.TrackingWeights(),
    s: ADMMSettings = ADMMSettings(),
    obstacles: Obstacles | None = None,
) -> ADMMResult:
    """Plan the vehicles ``x0: (N, 4)`` in the groups given by ``labels: (N,)`` from inputs ``U0: (N, T, 2)``;
    the vehicles of ``obstacles.pairs`` also keep clear of those fixed trajectories."""
    t_start = time.perf_counter()
    obstacles = obstacles or Obstacles.none(U0.shape[1], len(s.tail_taus))
    groups = _dense_labels(labels)
    n_in = int(groups.max()) + 1 if len(groups) else 0
    X, U = rollout_applied(x0, U0, p)
    pairs = coupled_pairs(X, groups, s.couple_distance, braking_tails(X[:, -1], ref, s)[0])
    coupled = pairs
    # Vehicles of a group that no chain of coupled pairs joins share no row: each connected component of the
    # pair graph is its own problem (own line search, own stopping rule), and the group's result gathers them.
    n_groups, labels = components(len(x0), pairs)
    group_of = np.zeros(n_groups, dtype=int)
    group_of[labels] = groups
    i, j = all_pairs(len(x0))
    group_pairs = np.column_stack((i, j))[labels[i] == labels[j]].astype(int)
    # The rest is one compiled call (``kernels.solve_groups``): the dual state at zero, the start's scoring, the
    # outer iterations with the line search and the stopping rule, and the working set: a component that stops
    # is retired from it (its rows, pairs and dual rows), so the others' iterations cost what they would alone.
    model, weights, settings = _kernel_parameters(p, w, s)
    rule = (int(s.min_outer), int(s.max_outer), float(s.tol), float(s.penalty_per_vehicle))
    c = np.ascontiguousarray
    X_out, U_out, cons_hist, dual_hist, runs, _, penalty_g, converged, outer = kernels.solve_groups(
        c(X, dtype=float), c(U, dtype=float), _window(ref, U.shape[1]), c(pairs, dtype=np.int64).reshape(-1, 2),
        c(labels, dtype=np.int64), c(group_pairs, dtype=np.int64).reshape(-1, 2), n_groups, obstacles.arrays(),
        model, weights, settings, rule,
    )  # fmt: skip
    inner = int(runs) * s.admm_iters
    done = np.ones(n_in, dtype=bool)
    np.logical_and.at(done, group_of, converged)
    outer_in = np.zeros(n_in, dtype=int)
    np.maximum.at(outer_in, group_of, outer)
    return ADMMResult(
        X_out,
        U_out,
        tuple("converged" if c else "max_outer" for c in done),
        tuple(int(o) for o in outer_in),
        inner,
        cons_hist,
        dual_hist,
        _group_sums(penalty_g, group_of, n_in),
        coupled,
        time.perf_counter() - t_start,
        ref,
        w,
    )
