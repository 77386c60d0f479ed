"""Cooperative planners for a partition into groups: ``admm`` (DESIGN §10) and ``centralized`` (IPOPT).

Vehicles alone in their group plan with the batched iLQR of the independent planner (there is nothing to
coordinate); groups of two or more are solved by the group solver. For ``admm``, a vehicle that follows another
(``problem.follow``, ``plan.coupling``) keeps clear of its leader through obstacle rows, so it is solved by ADMM
even when it is alone in its group: the groups are solved level by level (``problem.levels``), and a follower keeps
clear of its leader's plan, solved at an earlier level, or of the leader's worst case (``coupling.worst_case``)
where the order had to be broken. With ``parallel = "batch"`` all groups
go to one batched ADMM call (a converged group is frozen while the others continue, so each group's answer is the
one it would get alone); with ``parallel = "process"`` a process pool sized to the cores takes them: for ADMM, one
batched call per worker over a share of the groups balanced by size (per-task overhead would otherwise dominate
many small groups), for IPOPT one task per group; serial when there is one group.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.errors import ConfigError
from lmmcodrive.geometry import boxes_overlap
from lmmcodrive.graphs import all_pairs
from lmmcodrive.plan import admm, centralized, ilqr, kernels
from lmmcodrive.plan.collision import EllipseModel, pair_values
from lmmcodrive.plan.coupling import CouplingRule, worst_case
from lmmcodrive.plan.dynamics import rollout_applied
from lmmcodrive.plan.problem import PlanningProblem, PlanResult, same_level, vehicle_params
from lmmcodrive.plan.reference import RefWindow


def admm_settings(config: PlannerConfig, vehicle: VehicleConfig | None = None) -> admm.ADMMSettings:
    vehicle = vehicle or VehicleConfig()
    if config.tail_time > 0 and not 0 < config.tail_decel <= -vehicle.accel_min:
        raise ConfigError(
            f"planner.tail_decel: must be in (0, {-vehicle.accel_min:g}] (the braking limit, -vehicle.accel_min) "
            f"with braking tails on, got {config.tail_decel:g}"
        )
    return admm.ADMMSettings(
        sigma=config.sigma,
        rho=config.rho,
        admm_iters=config.admm_iters,
        min_outer=config.min_outer,
        max_outer=config.max_outer,
        slack_start=config.slack_start,
        tol=config.admm_tol,
        penalty_per_vehicle=config.penalty_per_vehicle,
        penalty_offset=config.penalty_offset,
        obstacle_offset=config.retry_offset,
        tail_time=config.tail_time,
        tail_decel=config.tail_decel,
        model=EllipseModel(eps=config.collision_margin),
    )


def _solve_admm_batch(args):
    """Groups ``labels: (N,)`` (0..G-1, contiguous rows) in one batched ADMM call, with the obstacles of their
    followers; per group (X, U, iterations, status, coupled pairs, seconds of the whole call)."""
    x0, U0, ref, labels, p, w, s, obstacles = args
    res = admm.solve(x0, U0, ref, labels, p, w, s, obstacles)
    pair_group = labels[res.pairs[:, 0]]
    out = []
    for k in range(int(labels.max()) + 1):
        rows = labels == k
        n_pairs = int(np.sum(pair_group == k))
        out.append((res.X[rows], res.U[rows], res.outer_iterations[k], res.status[k], n_pairs, res.wall_time))
    return out


def _stopping_shortfall(gap, way_f, v_f, way_l, v_l, brake, room):
    """How far [m] a follower is short, at the step where the next round starts, of stopping ``room`` behind where
    its leader stops braking at ``brake`` from there (``keep_stopping_room``): ``gap`` between their rear axles
    now along the follower's path [m], each one's planned way to that step ``way_f, way_l`` [m] and its speed there
    ``v_f, v_l`` [m/s] (negative: standing). Arrays broadcast."""
    v_f, v_l = np.maximum(v_f, 0.0), np.maximum(v_l, 0.0)
    return room + (v_f**2 - v_l**2) / (2.0 * brake) - (gap + way_l - way_f)


def _travelled(X: np.ndarray, execute: int) -> np.ndarray:
    """The planned way ``(n,)`` [m] of each car of ``X: (n, T+1, 4)`` to step ``execute``."""
    return np.linalg.norm(np.diff(X[:, : execute + 1, :2], axis=1), axis=-1).sum(axis=1)


def keep_stopping_room(
    x0: np.ndarray,
    X: np.ndarray,
    U: np.ndarray,
    inline: np.ndarray,
    p,
    execute: int,
    room: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Cap the acceleration of each car behind another on its path (``inline: (K, 3)``: follower, leader, the gap
    between their rear axles along the follower's path [m], ``PlanningProblem.inline``) so that where the next
    round starts (step ``execute`` of its plan, which the world executes as planned) it can still stop ``room``
    behind wherever its leader could stop, braking at full force from there: the safe speed of Gipps'
    car-following, with the MPC round as the reaction time. The coupling calls such a pair one-way while this
    holds; a follower whose plan keeps clear only of its leader's current plan and braking tail can be left too
    close when the leader plans again and brakes earlier (traced on Town02 at 30 CAVs, Hungarian episode 3, 170-172
    s: a car accelerating behind one braking for a car stopping at its drop-off; a round later the pair was too
    close for an order, the joint solve swerved both out of their lane to pass, and the next round they touched).

    The cap is the largest of a grid of accelerations (refined once) that leaves the pair not short, applied to
    every step of the plan with its steering kept and rolled out through the model; where none does, the follower
    brakes at full force. Leaders are taken first in repeated passes (a capped car may leave its own follower
    short). ``p``: the vehicle parameters. Returns the plans and how many cars were capped."""
    inline = np.asarray(inline, dtype=float).reshape(-1, 3)
    if not len(inline):
        return X, U, 0
    brake = -p.accel_min
    f_all, lead_all = inline[:, 0].astype(int), inline[:, 1].astype(int)

    def shortfall(travelled):
        way_f, way_l, v_f, v_l = travelled[f_all], travelled[lead_all], X[f_all, execute, 3], X[lead_all, execute, 3]
        return _stopping_shortfall(inline[:, 2], way_f, v_f, way_l, v_l, brake, room)

    travelled = _travelled(X, execute)
    if not np.any(shortfall(travelled) > 1e-6):
        return X, U, 0
    X, U = X.copy(), U.copy()
    capped: set[int] = set()
    braking: set[int] = set()  # at full force already: nothing more to ask of them
    for _ in range(len(inline) + 1):
        bad = np.flatnonzero(shortfall(travelled) > 1e-6)
        if not len(bad):
            break
        changed = False
        for k in bad:
            f, lead = int(inline[k, 0]), int(inline[k, 1])
            top = float(U[f, :, 1].max())
            if f in braking or top <= p.accel_min:
                continue
            lo, hi = p.accel_min, top
            best = None
            for _refine in range(2):
                caps = np.linspace(lo, hi, 17)
                Uc = np.repeat(U[f][None], len(caps), axis=0)
                Uc[:, :, 1] = np.minimum(Uc[:, :, 1], caps[:, None])
                Xc, Uc = rollout_applied(x0[f], Uc, p)
                short = _stopping_shortfall(
                    inline[k, 2], _travelled(Xc, execute), Xc[:, execute, 3], travelled[lead], X[lead, execute, 3],
                    brake, room,
                )  # fmt: skip
                good = np.flatnonzero(short <= 1e-6)
                if not len(good):
                    break
                c = int(good.max())
                best = (Xc[c], Uc[c])
                if c == len(caps) - 1:
                    break
                lo, hi = caps[c], caps[c + 1]
            if best is None:  # no cap leaves it its room: the most it can have, braking at full force
                Ub = U[f].copy()
                Ub[:, 1] = p.accel_min
                Xb, Ub = rollout_applied(x0[f], Ub, p)
                best = (Xb, Ub)
                braking.add(f)
            X[f], U[f] = best
            travelled[f] = _travelled(X[f : f + 1], execute)[0]
            capped.add(f)
            changed = True
        if not changed:
            break
    return X, U, len(capped)


def _group_labels(problem: PlanningProblem) -> np.ndarray:
    """The group of each row ``(N,)`` (its index in ``problem.groups``; -1: in none)."""
    label = np.full(len(problem.x0), -1)
    for k, g in enumerate(problem.groups):
        label[np.asarray(g, dtype=int)] = k
    return label


def _with_plans(
    obstacles: admm.Obstacles, holders: int, X: np.ndarray, ref: RefWindow, orient: np.ndarray, s
) -> admm.Obstacles:
    """``obstacles`` of a batch of ``holders`` rows, and the fixed plans ``X: (M, T+1, 4)`` of cars on windows
    ``ref`` (with their braking tails under the settings ``s``) kept clear of by every row of the batch (obstacle
    rows: P-DMPC's priority inside a group)."""
    tails = admm.braking_tails(X[:, -1], ref, s)[0]
    row, m = np.meshgrid(np.arange(holders), np.arange(len(X)), indexing="ij")  # row by row, as the kernels take them
    extra = np.column_stack((row.ravel(), len(obstacles.X) + m.ravel()))
    return admm.Obstacles(
        np.concatenate((obstacles.X, X)),
        np.concatenate((obstacles.E, tails)),
        np.concatenate((obstacles.orient, orient)),
        np.concatenate((obstacles.pairs.reshape(-1, 2), extra)).astype(np.int64),
    )


def _alone(problem: PlanningProblem, rows: np.ndarray) -> np.ndarray:
    """Which of ``rows`` are in no joint group of ``problem`` (a mask): only these keep clear of their stop line
    through a standing car. In a joint group the window's end holds a car (``sim.problem.stop_line``): a wall
    there left a follower too close behind it no joint plan, and the two touched (Town02, Hungarian, episode 1)."""
    joint = np.zeros(len(problem.x0), dtype=bool)
    for g in problem.groups:
        if len(g) > 1:
            joint[np.asarray(g)] = True
    return ~joint[rows]


def path_stop_steering(states: np.ndarray, ref: RefWindow, steps: int, params) -> np.ndarray:
    """The steering ``(n, steps)`` [rad] of a stop at full force (``params.accel_min``) from ``states: (n, 4)``
    that follows each car's path, its window ``ref.xy``, ``ref.yaw``: ``atan(L kappa)`` within the bound, with the
    path's curvature at the arc length braking reaches at each step, from the window vertex nearest the car (a car
    off its path or turned against it keeps that offset: no feedback). A function of the state and the path only,
    so a stop found clear from where a round leaves a car is the stop the car brakes along from there the next
    round (the world executes plans exactly)."""
    xy, yaw = np.asarray(ref.xy, dtype=float), np.asarray(ref.yaw, dtype=float)
    n = len(states)
    if n == 0 or xy.shape[1] < 2:
        return np.zeros((n, steps))
    rows = np.arange(n)
    ds = np.hypot(np.diff(xy[:, :, 0], axis=1), np.diff(xy[:, :, 1], axis=1))  # (n, W - 1)
    s = np.concatenate((np.zeros((n, 1)), np.cumsum(ds, axis=1)), axis=1)
    turn = (np.diff(yaw, axis=1) + np.pi) % (2.0 * np.pi) - np.pi
    kappa = np.divide(turn, ds, out=np.zeros_like(ds), where=ds > 1e-9)  # per piece; padding pieces are 0
    near = np.argmin(np.hypot(xy[:, :, 0] - states[:, None, 0], xy[:, :, 1] - states[:, None, 1]), axis=1)
    dt = params.dt
    speed = np.maximum(np.abs(states[:, 3])[:, None] + params.accel_min * dt * np.arange(steps)[None], 0.0)
    along = s[rows, near][:, None] + np.concatenate((np.zeros((n, 1)), np.cumsum(speed * dt, axis=1)[:, :-1]), 1)
    piece = np.clip((s[:, None, :] <= along[:, :, None]).sum(axis=2) - 1, 0, ds.shape[1] - 1)
    return np.clip(np.arctan(params.wheelbase * kappa[rows[:, None], piece]), -params.steer_max, params.steer_max)


def touching_pairs(
    X: np.ndarray, orient: np.ndarray, vehicle: VehicleConfig, steps: int | None = None, of: np.ndarray | None = None
) -> np.ndarray:
    """The pairs ``(P, 2)`` (rows of ``X: (n, T+1, 4)``, by their first such step) whose world footprints
    (``vehicle``'s boxes) overlap at a planned step after the first, up to step ``steps`` (None: all);
    ``orient: (n,)``, ``RefWindow.orient``: -1 for a car reversing in a flipped state, whose box centre lies
    behind its reference point. ``of``: only the pairs with a car of these rows (None: every pair)."""
    n = len(X)
    if n < 2:
        return np.zeros((0, 2), dtype=int)
    X = X[:, 1 : None if steps is None else steps + 1]
    yaw = X[..., 2]
    off = vehicle.center_offset * np.asarray(orient, dtype=float)[:, None]
    centre = X[..., :2] + off[..., None] * np.stack((np.cos(yaw), np.sin(yaw)), -1)
    a, b = all_pairs(n)
    if of is not None:
        mine = np.zeros(n, dtype=bool)
        mine[np.asarray(of, dtype=int)] = True
        keep = mine[a] | mine[b]
        a, b = a[keep], b[keep]
    p, t = kernels.close_at_a_step(centre, a, b, vehicle.length**2 + vehicle.width**2)  # within the diagonal
    if not len(p):
        return np.zeros((0, 2), dtype=int)
    hit = boxes_overlap(centre[a[p], t], yaw[a[p], t], centre[b[p], t], yaw[b[p], t], vehicle.length, vehicle.width)
    if not hit.any():
        return np.zeros((0, 2), dtype=int)
    q, first = np.unique(p[hit], return_index=True)  # np.nonzero runs t upwards within each pair
    order = q[np.lexsort((q, t[hit][first]))]
    return np.column_stack((a[order], b[order])).astype(int)


def _among(pairs: np.ndarray, only: np.ndarray | None) -> np.ndarray:
    """The rows of ``pairs: (P, 2)`` that are in ``only: (Q, 2)`` (None: all of them)."""
    if only is None or not len(pairs):
        return pairs
    keep = {(int(a), int(b)) for a, b in np.asarray(only).tolist()}
    return pairs[[(int(a), int(b)) in keep for a, b in pairs.tolist()]].reshape(-1, 2)


def footprints_touch(X: np.ndarray, orient: np.ndarray, vehicle: VehicleConfig) -> bool:
    """Whether the world's footprints of two of the vehicles ``X: (n, T+1, 4)`` overlap at a planned step after
    the first (``touching_pairs``)."""
    return len(touching_pairs(X, orient, vehicle)) > 0


def closest_pair_value(X: np.ndarray, orient: np.ndarray, model: EllipseModel) -> float:
    """The smallest ``l`` of any pair of ``X: (n, T+1, 4)`` at any step after the first."""
    a, b = all_pairs(len(X))
    return float(pair_values(X[:, 1:], np.column_stack((a, b)), model, orient).min())


def closest_pair(X: np.ndarray, orient: np.ndarray, model: EllipseModel) -> tuple[int, int]:
    """The pair ``(i, j)`` of ``X: (n, T+1, 4)`` with the smallest ``l`` at a step after the first."""
    a, b = all_pairs(len(X))
    worst = int(pair_values(X[:, 1:], np.column_stack((a, b)), model, orient).min(axis=(1, 2)).argmin())
    return int(a[worst]), int(b[worst])


def _shares(sizes: list[int], n: int) -> list[list[int]]:
    """Split groups (by index) into at most ``n`` shares of similar work, largest group first onto the lightest
    share; the work of a group of ``m`` is taken as ``m^2`` (its pairs)."""
    loads = [0] * min(n, len(sizes))
    shares: list[list[int]] = [[] for _ in loads]
    for k in sorted(range(len(sizes)), key=lambda k: -sizes[k]):
        j = loads.index(min(loads))
        shares[j].append(k)
        loads[j] += sizes[k] ** 2
    return [sorted(share) for share in shares if share]


def _results_of(futures):
    return lambda: [f.result() for f in futures]


#: IPOPT statuses whose solution the world may execute.
IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _solve_central_group(args):
    """IPOPT on one group; what is executed is always checked: the exact rollout of IPOPT's inputs (clipped to
    their bounds) when IPOPT reports success, else the ADMM's plan for the group (status ``fallback:<IPOPT's>``)."""
    x0, U0, ref, p, w, model, admm_s, max_iter = args
    res = centralized.solve(x0, U0, ref, p, w, model, max_iter=max_iter)
    pairs = len(x0) * (len(x0) - 1) // 2  # every pair
    if res.status in IPOPT_SUCCESS and np.isfinite(res.U).all():
        X, U = rollout_applied(x0, res.U, p)
        return X, U, res.iterations, res.status, pairs, res.wall_time
    t = time.perf_counter()
    fallback = admm.solve(x0, U0, ref, np.zeros(len(x0), dtype=int), p, w, admm_s)
    seconds = res.wall_time + time.perf_counter() - t
    return fallback.X, fallback.U, res.iterations, f"fallback:{res.status}", pairs, seconds


class _GroupPlanner:
    name = "group"

    def __init__(self, planner: PlannerConfig, vehicle: VehicleConfig) -> None:
        self.config = planner
        self.params = vehicle_params(vehicle)
        self.weights = ilqr.TrackingWeights(tuple(planner.q), tuple(planner.r))
        self.ilqr_settings = ilqr.ILQRSettings(max_iter=planner.max_iter, tol=planner.tol)
        self._pool: ProcessPoolExecutor | None = None

    def _group_args(self, problem: PlanningProblem, g: np.ndarray):
        raise NotImplementedError

    def _group_fn(self):
        raise NotImplementedError

    def _solved_alone(self, problem: PlanningProblem) -> np.ndarray:
        """Rows that the group solver takes even when alone in their group (none here)."""
        return np.zeros(0, dtype=int)

    def _start_groups(self, problem: PlanningProblem, multi: list[np.ndarray]):
        """Start solving the multi-vehicle groups: a pool works on them while the caller plans the singletons.
        Returns a callable giving per-group (X, U, iterations, status, coupled pairs, seconds)."""
        fn = self._group_fn()
        tasks = [self._group_args(problem, g) for g in multi]
        if self._pooled(len(tasks)):
            return _results_of([self._pool.submit(fn, t) for t in tasks])
        return lambda: [fn(t) for t in tasks]

    def _pooled(self, n_tasks: int) -> bool:
        """Whether ``n_tasks`` go to the process pool (``parallel: process``, more than one task and worker);
        starts the pool on first use."""
        if self.config.parallel != "process" or n_tasks <= 1 or self.workers <= 1:  # workers: os.cpu_count, 50 us
            return False
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers)
        return True

    @property
    def workers(self) -> int:
        return self.config.workers or os.cpu_count() or 1

    def _levels(self, problem: PlanningProblem, multi: list[np.ndarray]) -> list[list[int]]:
        """The groups of ``multi`` (indices) level by level: by ``problem.levels`` (graph evolution's order, a
        leader's group before its followers', ``plan.coupling``), all at once without it."""
        if not multi:
            return []
        if problem.levels is None:
            return [list(range(len(multi)))]
        level_of = {int(g[0]): int(k) for g, k in zip(problem.groups, problem.levels, strict=True)}
        level = np.array([level_of[int(g[0])] for g in multi])
        return [np.flatnonzero(level == k).tolist() for k in np.unique(level)]

    def _solve(self, problem: PlanningProblem, groups: list[np.ndarray], X: np.ndarray, solved: np.ndarray):
        """Per group of ``groups`` (X, U, iterations, status, coupled pairs, seconds); ``X`` holds the plans of
        the rows already ``solved`` (earlier levels)."""
        return self._start_groups(problem, groups)()

    def plan(self, problem: PlanningProblem) -> PlanResult:
        t0 = time.perf_counter()
        n = len(problem.x0)
        groups = problem.groups or tuple(np.array([i]) for i in range(n))
        X = np.empty((n, problem.U0.shape[1] + 1, 4))
        U = np.empty_like(problem.U0)
        grouped = set(self._solved_alone(problem).tolist())
        singles = np.array([int(g[0]) for g in groups if len(g) == 1 and int(g[0]) not in grouped], dtype=int)
        multi = [np.asarray(g, dtype=int) for g in groups if len(g) > 1 or int(g[0]) in grouped]
        levels = self._levels(problem, multi)
        info = {
            "group_sizes": [len(g) for g in groups],
            "status": [],
            "group_seconds": [],
            "coupled_pairs": 0,
            "follow_pairs": len(problem.follow),
            "levels": len(levels),
            "solves": [],  # per group solved: (its rows, outer iterations, status), for the viewer
        }
        iterations = 0
        solved = np.zeros(n, dtype=bool)
        if len(singles):
            res = ilqr.solve(
                problem.x0[singles],
                problem.U0[singles],
                problem.ref.take(singles),
                self.params,
                self.weights,
                self.ilqr_settings,
            )
            X[singles], U[singles] = res.X, res.U
            solved[singles] = True
            iterations = res.iterations
        for level in levels:
            batch = [multi[k] for k in level]
            for g, (Xg, Ug, it, status, n_pairs, secs) in zip(
                batch, self._solve(problem, batch, X, solved), strict=True
            ):
                X[g], U[g] = Xg, Ug
                solved[g] = True
                iterations = max(iterations, int(it))
                info["coupled_pairs"] += int(n_pairs)
                info["status"].append(status)
                info["group_seconds"].append(secs)
                info["solves"].append((np.asarray(g, dtype=int), int(it), str(status)))
        info["failed_solves"] = sum(1 for st in info["status"] if str(st).startswith("fallback:"))
        info["retries"] = sum(1 for st in info["status"] if str(st).startswith(("retried:", "retry-kept-first:")))
        return PlanResult(X, U, iterations, time.perf_counter() - t0, tuple(len(g) for g in groups), info)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


class ADMMPlanner(_GroupPlanner):
    """Decentralized consensus ADMM per group (``plan.admm``), with one retry for a group whose accepted plan lets
    two footprints touch (``planner.retry_offset``)."""

    name = "admm"

    def __init__(self, planner: PlannerConfig, vehicle: VehicleConfig) -> None:
        super().__init__(planner, vehicle)
        self.settings = admm_settings(planner, vehicle)
        self.vehicle = vehicle
        strict = planner.retry_offset > self.settings.penalty_offset
        self.retry_settings = (
            dataclasses.replace(self.settings, penalty_offset=planner.retry_offset) if strict else None
        )
        self.model = EllipseModel(eps=planner.collision_margin)
        self._repairs_left = self.REPAIR_PAIRS
        rule = CouplingRule.of(planner, vehicle)
        self.stopping_room = rule.stand_off - rule.gap_slack  # what the coupling asks of a one-way follower

    def plan(self, problem: PlanningProblem) -> PlanResult:
        result = self._plan(problem)
        if self.config.safe_stop:
            result = self._safe_stop(problem, result)
        return result

    def _plan(self, problem: PlanningProblem) -> PlanResult:
        self._repairs_left = self.REPAIR_PAIRS  # the round's budget of pair repairs (_repair_pairs)
        result = super().plan(problem)
        result = self._part_across_groups(problem, result)
        if not self.config.stopping_room or not len(problem.inline):
            return result
        execute = min(self.config.execute, problem.U0.shape[1])
        # a car of a joint group keeps its group's plan: its partners were planned against it, and held back
        # where they expected it to move on it is in their way (at 100 CAVs on Town10HD, 5x the collisions)
        inline = np.asarray(problem.inline).reshape(-1, 3)
        use = _alone(problem, inline[:, 0].astype(int))
        if not self.config.stopping_room_joint:
            X, U, capped = keep_stopping_room(
                problem.x0, result.X, result.U, inline[use], self.params, execute, self.stopping_room
            )
            return dataclasses.replace(result, X=X, U=U, info=dict(result.info, stopping_room_capped=capped))
        # planner.stopping_room_joint: the followers of joint groups whose leaders are not in them too (a jam's
        # creeping cars left be), their groups planned again around them (_replan_partners); a capped car's
        # partners planned again may leave their own followers short: cap and plan again, a few passes, all from
        # the round's planner.retry_work
        label, f = _group_labels(problem), inline[:, 0].astype(int)
        fast = problem.x0[f, 3] >= self.config.stopping_room_joint_speed
        use |= (label[f] != label[inline[:, 1].astype(int)]) & fast
        self._replan_work, self._pinned, total = self.config.retry_work, np.zeros(len(problem.x0), dtype=bool), 0
        for _ in range(self.REPLAN_PASSES):
            X, U, capped = keep_stopping_room(
                problem.x0, result.X, result.U, inline[use], self.params, execute, self.stopping_room
            )
            if not capped:
                break
            total += capped
            capped_result = dataclasses.replace(result, X=X, U=U)
            result = self._replan_partners(problem, label, result, capped_result, execute)
        return dataclasses.replace(result, info=dict(result.info, stopping_room_capped=total))

    #: how long a stop may take in ``planner.safe_stop``'s check [s]: 10 m/s at 5 m/s^2 takes 2 s
    STOP_TIME = 2.5

    def _safe_stop(self, problem: PlanningProblem, result: PlanResult) -> PlanResult:
        """``planner.safe_stop``: the fleet's plans checked once more after every other repair, as the world will
        execute them (``planner.execute`` steps) and then as if every car braked at full force from where they
        leave it (``STOP_TIME``), each steering along its path (``path_stop_steering``): where two cars' footprints
        would overlap, now or in that stop, one of them brakes at full force from now, or both, where that parts
        the two: of those, what leaves the fewest such pairs in the fleet, then fewer braked, then the car the
        other is further ahead of (the one behind yields), then the slower car. A car brakes as the last round's
        check had it stop (along its path from where it stands, which is where that round left it), so two cars
        that passed that check part when both brake; a braked car's new pairs (the car behind it, planned against
        its plan) are taken in turn. The stop held the car's last planned steering before: a car that left the
        executed steps still turning then stopped on an arc out of its lane, into the car beside it (traced on
        Town01 at 50 CAVs, DF episode 2, 177 s: a car finishing a left turn out of a junction was braked there, its
        stop curving into the next lane where a car came up towards the junction, and a 384-s knot grew round
        it). A round thus leaves the fleet where everyone can still stop without a touch wherever braking gives
        that (RSS's and P-DMPC's fallback: a plan is kept only with a safe stop after it); a pair already too close
        to part is left to its plans. A round where no pair fails the check is returned as it was."""
        execute = min(self.config.execute, problem.U0.shape[1])
        orient, x0, n = problem.ref.orient, problem.x0, len(problem.x0)
        steps = round(self.STOP_TIME / self.params.dt)

        def braking(states, ref, length):  # a stop along the path from ``states``, for ``length`` steps
            out = np.zeros((len(states), length, 2))
            out[:, :, 0] = path_stop_steering(states, ref, length, self.params)
            out[:, :, 1] = self.params.accel_min
            return out

        def failing(X, of=None):  # the pairs that touch as executed, or in everyone's stop after it
            stop = rollout_applied(X[:, execute], braking(X[:, execute], problem.ref, steps), self.params)[0]
            stopped = np.concatenate((X[:, : execute + 1], stop[:, 1:]), axis=1)
            pairs = touching_pairs(stopped, orient, self.vehicle, of=of)
            return pairs[same_level(problem.height, pairs)]

        pairs = failing(result.X)
        if not len(pairs):
            return result
        X, U = result.X.copy(), result.U.copy()
        braked = np.zeros(n, dtype=bool)
        tried: set[tuple[int, int]] = set()
        while True:
            pending = [(int(a), int(b)) for a, b in pairs if (int(a), int(b)) not in tried]
            if not pending:
                break
            a, b = pending[0]
            tried.add((a, b))
            best = None
            for choice in ((a,), (b,), (a, b)):
                if any(braked[c] for c in choice):
                    continue
                trial, Ut = X.copy(), U.copy()
                for c in choice:  # the stop the last round's check had for it
                    Uc = braking(x0[c : c + 1], problem.ref.take(np.array([c])), U.shape[1])[0]
                    trial[c], Ut[c] = rollout_applied(x0[c], Uc, self.params)
                mine = failing(trial, of=list(choice))  # only the braked cars' pairs change
                if np.any((mine[:, 0] == a) & (mine[:, 1] == b)):
                    continue  # the two still meet
                others = int(np.sum(~np.isin(pairs, list(choice)).any(axis=1)))
                behind = 0.0
                if len(choice) == 1:  # how far the other car is ahead of this one, along its heading
                    c, o = choice[0], b if choice[0] == a else a
                    heading = x0[c, 2] if orient[c] > 0 else x0[c, 2] + np.pi
                    behind = -float(np.dot(x0[o, :2] - x0[c, :2], (np.cos(heading), np.sin(heading))))
                key = (others + len(mine), len(choice), behind, float(np.abs(x0[list(choice), 3]).sum()))
                if best is None or key < best[0]:
                    best = (key, choice, trial, Ut)
            if best is None:
                continue  # no braking parts them: no car is stood for nothing
            _, choice, X, U = best
            braked[list(choice)] = True
            pairs = failing(X)
        info = dict(result.info, safe_stop_braked=int(braked.sum()))
        return dataclasses.replace(result, X=X, U=U, info=info)

    def _touching_with(self, problem: PlanningProblem, X: np.ndarray, g: np.ndarray, Xg: np.ndarray, execute: int):
        """How many pairs with a car of ``g`` touch in the executed steps when ``g`` drives ``Xg`` and every other
        car its plan in ``X`` (cars at different levels never touch)."""
        trial = X.copy()
        trial[g] = Xg
        pairs = touching_pairs(trial, problem.ref.orient, self.vehicle, steps=execute, of=g)
        return int(np.sum(same_level(problem.height, pairs)))

    #: passes of capping and planning partners again (``planner.stopping_room_joint``), at most, in a round
    REPLAN_PASSES = 3

    def _replan_partners(self, problem, label: np.ndarray, before: PlanResult, capped: PlanResult, execute: int):
        """``planner.stopping_room_joint``: a joint group whose follower had its acceleration capped for a leader
        outside the group (``keep_stopping_room``) is planned again, its other cars against the capped plans
        (obstacle rows, P-DMPC's priority inside the group), so that no partner keeps a plan that expected the
        capped car to move on. Where that cannot be done (the round's ``planner.retry_work`` spent) or its plans
        touch any car in the executed steps more often than the group's first plans did, the group keeps its first
        plans. ``label``: each row's group (``_group_labels``)."""
        X, U = capped.X, capped.U
        changed = np.flatnonzero(np.any(U != before.U, axis=(1, 2)))
        self._pinned[changed] = True  # capped: kept as capped in the passes after this one
        orient = problem.ref.orient
        kept = 0
        X_out, U_out = X.copy(), U.copy()
        for k in np.unique(label[changed]).tolist():
            g = np.asarray(problem.groups[k], dtype=int)
            moved = self._pinned[g]
            fixed_rows, rest = g[moved], g[~moved]
            if not len(rest):
                continue  # a car alone in its group: capped as any such car
            if self._replan_work <= 0:
                X_out[g], U_out[g] = before.X[g], before.U[g]
                continue
            Xg, Ug = X[g].copy(), U[g].copy()
            settings = self.retry_settings or self.settings
            cap = max(settings.min_outer, min(self._replan_work // len(rest), settings.max_outer))
            settings = dataclasses.replace(settings, max_outer=cap)
            obstacles = self._obstacles(problem, X, np.ones(len(problem.x0), dtype=bool)).take(rest)
            obstacles = _with_plans(
                obstacles, len(rest), X[fixed_rows], problem.ref.take(fixed_rows), orient[fixed_rows], settings
            )
            args = (
                problem.x0[rest], U[rest], problem.ref.take(rest), np.zeros(len(rest), dtype=int), self.params,
                self.weights, settings, obstacles,
            )  # fmt: skip
            ((Xr, Ur, it, *_),) = _solve_admm_batch(args)
            self._replan_work -= len(rest) * int(it)
            Xg[~moved], Ug[~moved] = Xr, Ur
            if self._touching_with(problem, X_out, g, Xg, execute) > self._touching_with(
                problem, X_out, g, before.X[g], execute
            ):
                X_out[g], U_out[g] = before.X[g], before.U[g]  # worse than the group's first plans: those
                continue
            X_out[g], U_out[g] = Xg, Ug
            kept += 1
        joint = before.info.get("stopping_room_joint", 0) + kept
        return dataclasses.replace(capped, X=X_out, U=U_out, info=dict(capped.info, stopping_room_joint=joint))

    def _part_across_groups(self, problem: PlanningProblem, result: PlanResult) -> PlanResult:
        """Footprints that touch between cars of different groups (planned apart: a pair the coupling called
        independent or one-way) are parted as a joint group's are after its retry: the pair solved again as a
        group of two against the plans of the cars near it (``_repair_pairs``, from the round's budget), then one
        of the two braking at full force (``_yield_by_braking``). Traced on Town02 at 30 CAVs (Hungarian episode
        2, 242.9 s): a car turning left across the lane of an oncoming car held at the junction was independent of
        it (their paths 3.9 m apart, lanes side by side), swerved 0.7 rad into that lane to keep clear of its own
        leaders, and hit it. Only touches in the steps the world executes this round count (a later one is planned
        again next round). A round whose executed plans touch only inside groups is returned as it was."""
        n = len(problem.x0)
        orient = problem.ref.orient
        pairs = touching_pairs(result.X, orient, self.vehicle, steps=self.config.execute)  # what is executed
        pairs = pairs[same_level(problem.height, pairs)]  # a car on a bridge passes over the road under it
        if not len(pairs) or not problem.groups:
            return result
        label = _group_labels(problem)
        across = pairs[label[pairs[:, 0]] != label[pairs[:, 1]]]
        if not len(across):
            return result
        rows = np.arange(n)
        obstacles = self._obstacles(problem, result.X, np.ones(n, dtype=bool))
        X, U, repaired = self._repair_pairs(problem, rows, result.X, result.U, obstacles, across)
        X, U, braked = self._yield_by_braking(problem, rows, X, U, across)
        info = dict(result.info, parted_across=repaired, braked_across=braked)
        return dataclasses.replace(result, X=X, U=U, info=info)

    def _solved_alone(self, problem: PlanningProblem) -> np.ndarray:
        """Followers and held cars: they keep clear of their leaders' plans or worst case and of their stop lines
        through the ADMM's obstacle rows."""
        held = problem.stops[:, 0].astype(int)
        return np.unique(np.concatenate((problem.follow[:, 0], held[_alone(problem, held)])))

    def _solve(self, problem, groups, X, solved):
        obstacles = self._obstacles(problem, X, solved)
        collect = self._start_first(problem, groups, obstacles)
        if self.retry_settings is None:
            return collect()
        return self._retry_touching(problem, groups, obstacles, collect())

    def _obstacles(self, problem: PlanningProblem, X: np.ndarray, solved: np.ndarray) -> admm.Obstacles:
        """What each follower of ``problem.follow`` keeps clear of: its leader's plan with that plan's braking tail
        where the leader is already ``solved`` (``X``), else its worst case (braking at full force from now along
        its reference), and the pairs (follower row, obstacle); and what each held car planned alone keeps clear
        of: a car standing just beyond its stop line (``PlanningProblem.stops``)."""
        s, T = self.settings, problem.U0.shape[1]
        obstacles = admm.Obstacles.none(T, len(s.tail_taus))
        if len(problem.follow):
            leaders, which = np.unique(problem.follow[:, 1], return_inverse=True)
            ref = problem.ref.take(leaders)
            Xo, Eo = worst_case(problem.x0[leaders], ref, T, self.params.dt, s.tail_taus, -self.params.accel_min)
            known = solved[leaders]
            if known.any():
                Xo[known] = X[leaders[known]]
                Eo[known] = admm.braking_tails(Xo[known, -1], ref.take(np.flatnonzero(known)), s)[0]
            pairs = np.column_stack((problem.follow[:, 0], which)).astype(np.int64)
            obstacles = admm.Obstacles(Xo, Eo, ref.orient, pairs)
        stops = problem.stops[_alone(problem, problem.stops[:, 0].astype(int))]
        if len(stops):  # a standing car just beyond each stop line of a car planned alone
            pose = np.column_stack((stops[:, 1:], np.zeros(len(stops))))
            obstacles = obstacles.with_standing(pose, stops[:, 0].astype(np.int64))
        return obstacles

    def _batch_args(self, problem, groups: list[np.ndarray], obstacles: admm.Obstacles, settings=None):
        idx = np.concatenate(groups)
        labels = np.concatenate([np.full(len(g), k) for k, g in enumerate(groups)])
        ref = problem.ref.take(idx)
        return (
            problem.x0[idx],
            problem.U0[idx],
            ref,
            labels,
            self.params,
            self.weights,
            settings or self.settings,
            obstacles.take(idx),
        )

    def _retry_touching(self, problem, multi, obstacles, results):
        """Solve again, with the strict stopping rule, the groups whose plan lets footprints touch after the
        current state, from three warm starts (the round's own, and each car of the closest pair braking at full
        force throughout: ADMM is a local method, and which car gives way decides which local solution it finds),
        in one batched call; keep the best of the plans: footprints apart first, then the closest pair's ``l``.
        The call's outer iterations are at most ``planner.retry_work`` vehicle-iterations over the cars it solves
        (all 200 for a group of four, 8 for one of a hundred), and never fewer than the first solve took, so a
        retry costs a bounded amount whatever the group's size."""
        orient = problem.ref.orient
        touching = [k for k, g in enumerate(multi) if footprints_touch(results[k][0], orient[g], self.vehicle)]
        if not touching:
            return results
        groups, starts, owner = [], [], []
        for k in touching:
            g = multi[k]
            i, j = closest_pair(results[k][0], orient[g], self.model)
            for brake in (None, i, j):
                U0 = problem.U0[g].copy()
                if brake is not None:
                    U0[brake, :, 1] = self.params.accel_min
                groups.append(g)
                starts.append(U0)
                owner.append(k)
        cap = max(self.config.retry_work // len(np.concatenate(groups)), *(int(results[k][2]) for k in touching))
        cap = max(self.settings.min_outer, min(cap, self.retry_settings.max_outer))
        settings = dataclasses.replace(self.retry_settings, max_outer=cap)
        args = list(self._batch_args(problem, groups, obstacles, settings))
        args[1] = np.concatenate(starts)
        retry = _solve_admm_batch(tuple(args))
        out = list(results)
        best = {k: (self._rank(results[k][0], multi[k], orient), None) for k in touching}
        for k, r in zip(owner, retry, strict=True):
            rank = self._rank(r[0], multi[k], orient)
            if rank > best[k][0]:
                best[k] = (rank, r)
        for k in touching:
            chosen = best[k][1]
            if chosen is None:
                out[k] = (*results[k][:3], f"retry-kept-first:{results[k][3]}", *results[k][4:])
            else:
                Xr, Ur, it, status, n_pairs, secs = chosen
                out[k] = (Xr, Ur, max(int(it), int(results[k][2])), f"retried:{status}", n_pairs, secs)
            Xk, Uk, repaired = self._repair_pairs(problem, multi[k], out[k][0], out[k][1], obstacles)
            if repaired:
                out[k] = (Xk, Uk, out[k][2], f"{out[k][3]}:repaired {repaired}", *out[k][4:])
            Xk, Uk, braked = self._yield_by_braking(problem, multi[k], out[k][0], out[k][1])
            if braked:
                out[k] = (Xk, Uk, out[k][2], f"{out[k][3]}:braked {braked}", *out[k][4:])
        return out

    #: touching pairs solved again on their own after the retry, at most, in a round (all groups together)
    REPAIR_PAIRS = 3

    def _repair_pairs(self, problem, g, X, U, obstacles, only=None) -> tuple[np.ndarray, np.ndarray, int]:
        """A group's plan ``X, U`` whose footprints still touch after the retry: each touching pair (in the order
        they touch, while the round has repairs left: ``REPAIR_PAIRS``) is solved again as a group of two, the
        plans of the group's other cars near it fixed (obstacle rows, as a follower keeps clear of its leader's
        plan: P-DMPC's priorities inside the group), from its own plan and from each of the two braking at full
        force; the first answer in that order that leaves neither car touching any car of the group replaces the
        pair's plans. Returns the plan and how many pairs were parted.

        A group of two converges where a large group's bounded retry does not (at 100 CAVs on Town10HD every
        collision traced was a joint group of 4-93 cars whose retry still touched); each pair costs one batched
        call of three two-car solves, and a round at most ``REPAIR_PAIRS`` such calls (8 a group made a jam's p90
        round 1.96 s against 0.47 s without the repair)."""
        orient = problem.ref.orient[g]
        pairs = _among(touching_pairs(X, orient, self.vehicle), only)
        if not len(pairs):
            return X, U, 0
        X, U = X.copy(), U.copy()
        settings = self.retry_settings or self.settings
        repaired = 0
        for a, b in pairs.tolist():
            if self._repairs_left <= 0:
                break
            now = touching_pairs(X, orient, self.vehicle)
            if not np.any(np.all(now == (a, b), axis=1)) or orient[a] < 0 or orient[b] < 0:
                continue  # parted by an earlier repair; a reversing car keeps its back path
            rows = np.array([g[a], g[b]])
            centre = X[:, :, :2]
            gap = np.linalg.norm(centre[:, None] - centre[[a, b]][None], axis=-1).min(axis=(1, 2))
            others = np.array([k for k in range(len(g)) if k not in (a, b) and gap[k] < 15.0], dtype=int)
            starts = [U[[a, b]]]
            for c in (0, 1):
                brake = U[[a, b]].copy()
                brake[c, :, 1] = self.params.accel_min
                starts.append(brake)
            copies = np.tile(rows, len(starts))
            fixed = obstacles.take(copies)
            if len(others):
                fixed = _with_plans(
                    fixed, len(copies), X[others], problem.ref.take(g[others]), orient[others], settings
                )
            self._repairs_left -= 1
            labels = np.repeat(np.arange(len(starts)), 2)
            args = (
                problem.x0[copies], np.concatenate(starts), problem.ref.take(copies), labels, self.params,
                self.weights, settings, fixed,
            )  # fmt: skip
            for Xp, Up, *_ in _solve_admm_batch(args):
                trial = X.copy()
                trial[[a, b]] = Xp
                left = touching_pairs(trial, orient, self.vehicle)
                if not np.any((left == a) | (left == b)):
                    X[[a, b]], U[[a, b]] = Xp, Up
                    repaired += 1
                    break
        return X, U, repaired

    def _yield_by_braking(self, problem, g, X, U, only=None) -> tuple[np.ndarray, np.ndarray, int]:
        """A group's plan ``X, U`` whose footprints still touch after the retry and the pair repair: one car
        of each touching pair, in the order they touch, brakes at full force along its planned steering instead
        (rolled out through the model), where that leaves it touching no car of the group; the other keeps its
        plan. Of the two, the one that leaves fewer pairs touching brakes, then the slower one. Returns the plan
        and how many cars brake.

        Executing a touching plan is a collision (at 100 CAVs on Town10HD every collision was a joint group whose
        retry still touched); braking both cars of the pair was tried and stood cars in the jams."""
        orient, x0 = problem.ref.orient[g], problem.x0[g]
        pairs = _among(touching_pairs(X, orient, self.vehicle), only)
        if not len(pairs):
            return X, U, 0
        X, U = X.copy(), U.copy()
        braked: set[int] = set()
        tried: set[tuple[int, int]] = set()
        while True:
            pending = [(int(a), int(b)) for a, b in pairs if (int(a), int(b)) not in tried]
            if not pending:
                return X, U, len(braked)
            a, b = pending[0]
            tried.add((a, b))
            best = None
            for c in (a, b):
                if c in braked or orient[c] < 0:
                    continue
                Uc = U[c].copy()
                Uc[:, 1] = self.params.accel_min
                Xc, Uc = rollout_applied(x0[c], Uc, self.params)
                trial = X.copy()
                trial[c] = Xc
                left = touching_pairs(trial, orient, self.vehicle)
                if np.any(left == c):
                    continue
                key = (len(left), abs(float(x0[c, 3])), c)
                if best is None or key < best[0]:
                    best = (key, c, Xc, Uc, left)
            if best is not None:
                _, c, X[c], U[c], pairs = best
                pairs = _among(pairs, only)
                braked.add(c)

    def _rank(self, X, g, orient) -> tuple[bool, float]:
        return (not footprints_touch(X, orient[g], self.vehicle), closest_pair_value(X, orient[g], self.model))

    def _start_first(self, problem, multi, obstacles):
        if not self._pooled(len(multi)):
            return lambda: _solve_admm_batch(self._batch_args(problem, multi, obstacles))
        shares = _shares([len(g) for g in multi], self.workers)
        tasks = [self._batch_args(problem, [multi[k] for k in share], obstacles) for share in shares]
        futures = [self._pool.submit(_solve_admm_batch, t) for t in tasks]

        def collect():
            out = [None] * len(multi)
            for share, results in zip(shares, _results_of(futures)(), strict=True):
                for k, r in zip(share, results, strict=True):
                    out[k] = r
            return out

        return collect


class CentralizedPlanner(_GroupPlanner):
    """IPOPT on each group's joint problem (``plan.centralized``): the yardstick, not fast."""

    name = "centralized"

    def __init__(self, planner: PlannerConfig, vehicle: VehicleConfig, max_iter: int = 500) -> None:
        super().__init__(planner, vehicle)
        self.admm_settings = admm_settings(planner, vehicle)
        self.max_iter = max_iter

    def _group_args(self, problem, g):
        model = EllipseModel(eps=self.config.collision_margin)
        ref = problem.ref.take(g)
        return (problem.x0[g], problem.U0[g], ref, self.params, self.weights, model, self.admm_settings, self.max_iter)

    def _group_fn(self):
        return _solve_central_group
