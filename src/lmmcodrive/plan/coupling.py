"""Kinds of coupling (beyond the paper; DESIGN §10b): what a pair that graph evolution links needs.

Graph evolution links the pairs of vehicles at collision risk, and the paper plans every group of linked vehicles
jointly. As a fleet grows, the links chain: at 100 CAVs on Town10HD the median largest group was 86 cars, and a
round took seconds. Most links are not symmetric conflicts. A car queued behind another in its lane needs only to
keep clear of it, whatever the car ahead plans; oncoming cars and cars in the next lane need nothing while both
keep their lanes. So each linked pair is classified from the two cars' paths over what they can reach in the
horizon and its braking tails (``reach``):

- **independent**: the two path pieces (each car's footprint now and its reference ahead) never come within
  ``path_gap`` (3 m: two 2 m cars on their paths keep 1 m between their sides) of each other. No rows: each car's
  road rows keep it in its lane.
- **follow** (one-way): the leader's rear axle lies on the follower's path ahead (within ``follow_lateral`` of it,
  heading along it within ``follow_heading``), not the other way round, and far enough ahead that the follower can
  stop behind wherever the leader could stop (``stand_off`` plus the difference of their braking distances at
  ``brake``, less ``gap_slack``). The follower keeps clear of the leader's *worst case*: braking at full force from
  its current state along its own path (``worst_case``). A car cannot
  stop harder than that and never reverses on its own, so wherever the leader's plan takes it, it is at or beyond
  that point of its path: the follower's plan needs nothing from the leader's, and both plan at once. This is the
  safe-speed rule of traffic simulation's car-following (Gipps; SUMO's Krauss model), written as the ADMM's
  obstacle rows (``admm.Obstacles``): the rows of the pair, held by the follower alone. The leader has no row.
- **joint**: everything else: paths that cross or merge, a car changing lanes beside another (the car ahead on
  its path but only a metre ahead: traced on Town10HD, DF episode 4 at 516 s, such a pair taken as one-way left
  the lane-changer no plan that kept clear, and the two touched), a follower too close to stop behind its leader's
  worst case, pairs with a car that backs off out of a knot (``RefWindow.orient``, ``RefWindow.knot``). These are
  planned together by consensus ADMM, in the connected components of the joint pairs.

A one-way coupling asks more room than a joint one: the follower must be able to stop behind wherever the leader
could stop, about a second of headway plus the standstill gap at speed, where a joint plan lets two cars drive
nose to tail. ``joint`` coupling (``planner.coupling: joint``) plans every linked pair jointly, as the paper does.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.geometry import wrap_to_pi
from lmmcodrive.plan import kernels
from lmmcodrive.plan.collision import EllipseModel, stand_off
from lmmcodrive.plan.grouping import components
from lmmcodrive.plan.planner import PlanningProblem
from lmmcodrive.plan.reference import RefWindow


@dataclass(frozen=True)
class CouplingRule:
    """Thresholds of the classification (module docstring): ``path_gap``, ``follow_lateral`` [m],
    ``follow_heading`` [rad]; ``brake`` [m/s^2], the hardest braking, ``stand_off`` [m], the rear-axle gap of two
    cars in line at the collision margin (``collision.stand_off``), ``gap_slack`` [m]; the reach of a car over the
    horizon: ``horizon`` [s], ``accel`` [m/s^2] from its speed, then its braking tail, ``tail_time`` [s] at
    ``tail_decel`` [m/s^2]; ``front`` and ``rear`` [m], its footprint ahead of and behind its rear axle."""

    path_gap: float = 3.0
    follow_lateral: float = 1.0
    follow_heading: float = 0.6
    brake: float = 5.0
    stand_off: float = stand_off()
    gap_slack: float = 0.5
    horizon: float = 1.5
    accel: float = 3.0
    tail_time: float = 2.4
    tail_decel: float = 5.0
    front: float = 3.6
    rear: float = 1.2

    @classmethod
    def of(cls, planner: PlannerConfig, vehicle: VehicleConfig) -> CouplingRule:
        """The reach of the configured horizon, braking tails and footprint."""
        return cls(
            brake=-vehicle.accel_min,
            stand_off=stand_off(EllipseModel(eps=planner.collision_margin)),
            horizon=planner.horizon * vehicle.dt,
            accel=vehicle.accel_max,
            tail_time=planner.tail_time,
            tail_decel=planner.tail_decel,
            front=vehicle.center_offset + 0.5 * vehicle.length,
            rear=0.5 * vehicle.length - vehicle.center_offset,
        )


@dataclass(frozen=True)
class Coupling:
    """The classified links of a round: ``groups`` (row-index arrays, largest first, every vehicle in one: the
    components of the joint pairs), ``follow: (F, 2)`` (follower row, leader row) and the number of linked pairs
    of each kind."""

    groups: tuple[np.ndarray, ...]
    follow: np.ndarray
    joint: int
    independent: int

    @property
    def kinds(self) -> dict[str, int]:
        return {"joint": self.joint, "follow": len(self.follow), "independent": self.independent}


def candidate_pairs(groups: tuple[np.ndarray, ...]) -> np.ndarray:
    """Every pair ``(P, 2)`` (i < j) of rows in one group: the pairs a partition links."""
    out = [np.column_stack(np.triu_indices(len(g), k=1)) for g in groups if len(g) > 1]
    if not out:
        return np.zeros((0, 2), dtype=int)
    rows = [np.sort(np.asarray(g, dtype=int)) for g in groups if len(g) > 1]
    return np.concatenate([g[p] for g, p in zip(rows, out, strict=True)]).astype(int)


def _path_pieces(x0: np.ndarray, ref: RefWindow, rule: CouplingRule):
    """Each car's path piece: its footprint axis now (rear, centre, front) and its reference from ``rear`` behind
    to its reach ahead. Returns the points ``(K, 2)``, their owner ``(K,)``, their arc position ahead of the car's
    rear axle ``(K,)`` [m] (footprint points: 0) and the reference heading there ``(K,)``."""
    n, w = ref.yaw.shape
    seg = np.linalg.norm(np.diff(ref.xy, axis=1), axis=-1)
    s = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)
    near = np.argmin(np.sum((ref.xy - x0[:, None, :2]) ** 2, axis=-1), axis=1)
    s_rel = s - s[np.arange(n), near][:, None]
    v = np.abs(x0[:, 3])
    t = rule.horizon
    reach = v * t + 0.5 * rule.accel * t * t + rule.front
    if rule.tail_time > 0:
        v_end = v + rule.accel * t
        reach += np.minimum(v_end * rule.tail_time, v_end**2 / (2.0 * rule.tail_decel))
    keep = (s_rel >= -rule.rear) & (s_rel <= reach[:, None])
    owner = np.broadcast_to(np.arange(n)[:, None], (n, w))[keep]
    points, ahead, yaw = ref.xy[keep], s_rel[keep], ref.yaw[keep]
    heading = x0[:, 2] + np.where(ref.orient < 0, np.pi, 0.0)
    axis = np.stack((np.cos(heading), np.sin(heading)), axis=-1)
    offsets = np.array([-rule.rear, 0.5 * (rule.front - rule.rear), rule.front])
    foot = (x0[:, None, :2] + offsets[None, :, None] * axis[:, None, :]).reshape(-1, 2)
    return (
        np.concatenate([foot, points]),
        np.concatenate([np.repeat(np.arange(n), 3), owner]),
        np.concatenate([np.zeros(3 * n), ahead]),
        np.concatenate([np.repeat(heading, 3), yaw]),
    )


def classify(x0: np.ndarray, ref: RefWindow, candidates: np.ndarray, rule: CouplingRule = CouplingRule()) -> Coupling:
    """Classify the linked pairs ``candidates: (P, 2)`` of vehicles ``x0: (N, 4)`` on reference windows ``ref``
    (module docstring)."""
    n = len(x0)
    candidates = np.asarray(candidates, dtype=int).reshape(-1, 2)
    if n == 0 or not len(candidates):
        return Coupling(tuple(np.array([i]) for i in range(n)), np.zeros((0, 2), dtype=int), 0, 0)
    points, owner, ahead, yaw = _path_pieces(x0, ref, rule)
    tree = cKDTree(points)
    close = tree.query_pairs(rule.path_gap, output_type="ndarray")
    a, b = owner[close[:, 0]], owner[close[:, 1]]
    near = np.zeros((n, n), dtype=bool)
    near[a, b] = near[b, a] = True
    # on_path[i, j]: j's rear axle is on i's path ahead of i, heading along it; gap[i, j]: how far ahead [m]
    on_path = np.zeros((n, n), dtype=bool)
    gap = np.full((n, n), np.inf)
    heading = x0[:, 2]
    for j, hits in enumerate(tree.query_ball_point(x0[:, :2], rule.follow_lateral)):
        hits = np.asarray(hits, dtype=int)
        hits = hits[(owner[hits] != j) & (ahead[hits] > 0.0)]
        hits = hits[np.abs(wrap_to_pi(heading[j] - yaw[hits])) < rule.follow_heading]
        on_path[owner[hits], j] = True
        np.minimum.at(gap[:, j], owner[hits], ahead[hits])
    # a follower must be able to stop behind wherever its leader could stop
    v = np.maximum(x0[:, 3], 0.0)
    room = rule.stand_off + (v[:, None] ** 2 - v[None, :] ** 2) / (2.0 * rule.brake) - rule.gap_slack
    on_path &= gap >= room
    i, j = candidates[:, 0], candidates[:, 1]
    special = (ref.orient[i] < 0) | (ref.orient[j] < 0) | ((ref.knot[i] >= 0) & (ref.knot[i] == ref.knot[j]))
    i_follows = on_path[i, j] & ~on_path[j, i] & ~special
    j_follows = on_path[j, i] & ~on_path[i, j] & ~special
    follow = np.concatenate([np.column_stack((i, j))[i_follows], np.column_stack((j, i))[j_follows]])
    one_way = i_follows | j_follows
    joint = ~one_way & (near[i, j] | special)
    _, labels = components(n, candidates[joint])
    groups = sorted((np.flatnonzero(labels == g) for g in np.unique(labels)), key=lambda g: (-len(g), g[0]))
    return Coupling(tuple(groups), follow.astype(int), int(joint.sum()), int((~one_way & ~joint).sum()))


def worst_case(x0: np.ndarray, ref: RefWindow, steps: int, dt: float, taus: np.ndarray, decel: float):
    """Where cars ``x0: (M, 4)`` would be if they braked at ``decel`` [m/s^2] from now along their windows
    ``ref`` (keeping their lateral offset and heading error; ``kernels.tail_states``): states ``(M, steps + 1, 4)``
    at the horizon's steps and ``(M, J, 4)`` at ``taus`` [s] after its end."""
    times = np.concatenate([np.arange(1, steps + 1) * dt, steps * dt + np.asarray(taus, dtype=float)])
    flat = np.ascontiguousarray(x0, dtype=float).reshape(-1, 4)
    E, _ = kernels.tail_states(flat, np.arange(len(flat)), ref.xy, ref.yaw, times, decel)
    X = np.concatenate([flat[:, None], E[:, :steps]], axis=1)
    return X, E[:, steps:]


def couple(problem: PlanningProblem, groups: tuple[np.ndarray, ...], rule: CouplingRule | None):
    """The round's problem with the groups of a grouping, classified by ``rule`` into joint groups and one-way
    couplings (None: every linked pair joint, as the paper plans them), and the ``Coupling``."""
    if rule is None:
        joint = len(candidate_pairs(groups))
        return replace(problem, groups=groups), Coupling(groups, np.zeros((0, 2), dtype=int), joint, 0)
    coupling = classify(problem.x0, problem.ref, candidate_pairs(groups), rule)
    return replace(problem, groups=coupling.groups, follow=coupling.follow), coupling
