"""Kinds of coupling (beyond the paper; DESIGN §10b): what a pair that graph evolution links needs.

Graph evolution links the pairs of vehicles at collision risk, and the paper plans every group of linked vehicles
jointly. As a fleet grows, the links chain: at 100 CAVs on Town10HD the median largest group was 86 cars, and a
round took seconds. Most links are not symmetric conflicts: a car queued behind another needs only to keep clear of
it, a car that reaches a crossing later can wait for the one that gets there first, and oncoming cars or cars in
the next lane need nothing while both keep their lanes. So each linked pair is classified from the two cars' paths
over what they can reach in the horizon and its braking tails (``reach``):

- **independent**: the two path pieces (each car's footprint now and its reference ahead) never come within
  ``path_gap`` (3 m: two 2 m cars on their paths keep 1 m between their sides) of each other. No rows: each car's
  road rows keep it in its lane.
- **follow** (one-way, behind): the leader's rear axle lies on the follower's path ahead (within ``follow_lateral``,
  heading along it within ``follow_heading``), not the other way round, and far enough ahead that the follower can
  stop behind wherever the leader could stop (``stand_off`` plus the difference of their braking distances at
  ``brake``, less ``gap_slack``).
- **ordered** (one-way, at a crossing or a merge): the paths come within ``path_gap``; the car that would reach
  the conflict later (its distance there over its speed) and can still stop short of it yields, as does the only
  one that can stop. Neither able to stop: joint.
- **joint**: the rest (two cars both past stopping before their conflict, a follower too close to stop behind its
  leader, a car that backs off out of a knot with the cars of its back-off: ``RefWindow.orient``,
  ``RefWindow.knot``): planned together by consensus ADMM, in the connected components of the joint pairs. A
  reversing car's pairs with other cars, and the pairs of its back-off's other cars, are classified as any pair is
  (with all of them joint, a jammed fleet became one group: Town10HD at 100 CAVs, 71-84 of 100 cars from 45 s on,
  against 9-17 so).

The one-way pairs order the groups (P-DMPC's priorities): a follower's group is solved after its leader's, level by
level (``levels``), and the follower keeps clear of the leader's plan and that plan's braking tail through the
ADMM's obstacle rows (``admm.Obstacles``: the pair's rows, held by the follower alone; the leader has none). A
round's time then grows with the number of levels and the largest joint group, not with the fleet. A cycle of one-way
pairs between groups (cars queued all round a block, crossing orders that go round) cannot be ordered: its
follow pairs leave the order (such a follower keeps clear of its leader's *worst case* instead, braking at full
force from now along its path, ``worst_case``: a car cannot stop harder and never reverses on its own, so wherever
its plan takes it, it is at or beyond that point, and the follower needs nothing from its plan, as the safe-speed
rule of traffic simulation's car-following has it, Gipps, SUMO's Krauss), and a cycle of ordered pairs left is
merged into one joint group.

Why not every pair joint at 10 CAVs too: a merging or crossing pair planned jointly can settle on both cars
stopping side by side (traced on a generated town, FCFS episode 2: a right turn and a left turn into one exit,
265 s and 13 back-offs), where an order lets one go. Why the gap rule for followers: a lane-changer a metre behind
the car it merges beside, taken as its follower, had no plan that kept clear, and the two touched (Town10HD, DF
episode 4, 516 s). ``joint`` coupling (``planner.coupling: joint``) plans every linked pair jointly, as the paper
does.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.graphs import all_pairs, components, groups_of, longest_path_levels, strong_components
from lmmcodrive.plan import kernels
from lmmcodrive.plan.collision import EllipseModel, stand_off
from lmmcodrive.plan.problem import PlanningProblem, same_level
from lmmcodrive.plan.reference import RefWindow


@dataclass(frozen=True)
class CouplingRule:
    """Thresholds of the classification (module docstring): ``path_gap``, ``follow_lateral`` [m],
    ``follow_heading`` [rad]; ``block_lateral`` [m], how far off a car's path another's rear axle is still in its
    way (``Coupling.inline``: a car's width and 0.2 m; two cars side by side less than a width apart overlap);
    ``brake`` [m/s^2], the hardest braking, ``stand_off`` [m], the rear-axle gap of two
    cars in line at the collision margin (``collision.stand_off``), ``gap_slack`` [m]; the reach of a car over the
    horizon: ``horizon`` [s], ``accel`` [m/s^2] from its speed, then its braking tail, ``tail_time`` [s] at
    ``tail_decel`` [m/s^2]; ``front`` and ``rear`` [m], its footprint ahead of and behind its rear axle."""

    path_gap: float = 3.0
    follow_lateral: float = 1.0
    follow_heading: float = 0.6
    block_lateral: float = 2.2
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
            block_lateral=vehicle.width + 0.2,
        )


@dataclass(frozen=True)
class Coupling:
    """The classified links of a round: ``groups`` (row-index arrays, largest first, every vehicle in one: the
    components of the joint pairs), ``follow: (F, 2)`` (follower row, leader row), the number of linked pairs
    of each kind, and ``inline: (K, 3)``: every linked pair of which one car is in the other's way ahead (its rear
    axle within ``CouplingRule.block_lateral`` of the other's path, heading along it, and not the other way round),
    however close and whatever its kind (follower row, leader row, the leader's rear axle ahead of the follower's
    along the follower's path [m]; ``PlanningProblem.inline``)."""

    groups: tuple[np.ndarray, ...]
    follow: np.ndarray
    joint: int
    independent: int
    ordered: int = 0
    levels: np.ndarray | None = None
    inline: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def kinds(self) -> dict[str, int]:
        """Linked pairs by kind: ``follow`` counts every one-way pair (behind and ordered), ``ordered`` those at a
        crossing or merge."""
        return {
            "joint": self.joint,
            "follow": len(self.follow),
            "ordered": self.ordered,
            "independent": self.independent,
        }


def candidate_pairs(groups: tuple[np.ndarray, ...]) -> np.ndarray:
    """Every pair ``(P, 2)`` (i < j) of rows in one group: the pairs a partition links."""
    out = [np.column_stack(all_pairs(len(g))) for g in groups if len(g) > 1]
    if not out:
        return np.zeros((0, 2), dtype=int)
    rows = [np.sort(np.asarray(g, dtype=int)) for g in groups if len(g) > 1]
    return np.concatenate([g[p] for g, p in zip(rows, out, strict=True)]).astype(int)


def _path_pieces(x0: np.ndarray, ref: RefWindow, rule: CouplingRule):
    """Each car's path piece: its footprint axis now (rear, centre, front) and its reference from ``rear`` behind
    to its reach ahead. Returns the points ``(K, 2)``, their owner ``(K,)``, their arc position ahead of the car's
    rear axle ``(K,)`` [m] (footprint points: 0), the reference heading there ``(K,)``, and how far ahead of its
    rear axle each car's window ends ``(N,)`` [m] (a held car's: its stop line, ``sim.problem.stop_line``)."""
    heading = x0[:, 2] + np.where(ref.orient < 0, np.pi, 0.0)
    axis = np.stack((np.cos(heading), np.sin(heading)), axis=-1)  # numpy's sine and cosine, as before the kernel
    return kernels.path_pieces(
        ref.xy, ref.yaw, np.ascontiguousarray(x0, dtype=float), axis, heading, rule.horizon, rule.accel,
        rule.tail_time, rule.tail_decel, rule.front, rule.rear,
    )  # fmt: skip


def classify(
    x0: np.ndarray,
    ref: RefWindow,
    candidates: np.ndarray,
    rule: CouplingRule = CouplingRule(),
    held: np.ndarray | None = None,
) -> Coupling:
    """Classify the linked pairs ``candidates: (P, 2)`` of vehicles ``x0: (N, 4)`` on reference windows ``ref``
    (module docstring); ``held``: the rows that stop at a stop line this round (``PlanningProblem.stops``)."""
    n = len(x0)
    candidates = np.asarray(candidates, dtype=int).reshape(-1, 2)
    if n == 0 or not len(candidates):
        return Coupling(tuple(np.array([i]) for i in range(n)), np.zeros((0, 2), dtype=int), 0, 0)
    points, owner, ahead, yaw, window_end = _path_pieces(x0, ref, rule)
    # conflict[i, j]: where on i's path [m ahead of its rear axle] it first comes within path_gap of j's path;
    # gap[i, j]: how far ahead on i's path j's rear axle lies, heading along it (inf: not on it)
    conflict, gap, way = kernels.path_contacts(
        points, owner, ahead, yaw, np.ascontiguousarray(x0[:, :2]), np.ascontiguousarray(x0[:, 2]), n,
        rule.path_gap, rule.follow_lateral, rule.follow_heading, rule.block_lateral,
    )  # fmt: skip
    near = np.isfinite(conflict)
    on_path = np.isfinite(gap)
    in_way = np.isfinite(way)
    in_way &= ~in_way.T  # side by side, each in the other's way: neither is behind
    # a follower must be able to stop behind wherever its leader could stop
    v = np.maximum(x0[:, 3], 0.0)
    room = rule.stand_off + (v[:, None] ** 2 - v[None, :] ** 2) / (2.0 * rule.brake) - rule.gap_slack
    # behind a held leader: the leader stops at its line whatever the follower does, so a follower that can stop
    # behind the line is ordered after it, however close it is now (joint, the follower would push it on)
    behind_held = on_path & ~on_path.T & (gap < room)
    if held is not None and held.any():
        line = gap + np.maximum(window_end, 0.0)[None, :]  # follower i to where its leader j stands at the latest
        behind_held &= held[None, :] & (line >= rule.stand_off + v[:, None] ** 2 / (2.0 * rule.brake) - rule.gap_slack)
    else:
        behind_held[:] = False
    on_path &= gap >= room
    i, j = candidates[:, 0], candidates[:, 1]
    # a reversing car and a car of its back-off: joint, with the smaller margin of such pairs (kernels.linearize)
    special = ((ref.orient[i] < 0) | (ref.orient[j] < 0)) & (ref.knot[i] >= 0) & (ref.knot[i] == ref.knot[j])
    i_follows = on_path[i, j] & ~on_path[j, i] & ~special
    j_follows = on_path[j, i] & ~on_path[i, j] & ~special
    i_after_held = behind_held[i, j] & ~special
    j_after_held = behind_held[j, i] & ~special
    # crossing or merging paths: the car that can stop short of the conflict and would reach it later yields
    rest = near[i, j] & ~i_follows & ~j_follows & ~i_after_held & ~j_after_held & ~special
    si, sj = conflict[i, j], conflict[j, i]
    stop_i = si - rule.front - v[i] ** 2 / (2.0 * rule.brake) > rule.gap_slack
    stop_j = sj - rule.front - v[j] ** 2 / (2.0 * rule.brake) > rule.gap_slack
    ti, tj = si / np.maximum(v[i], 1.0), sj / np.maximum(v[j], 1.0)
    i_yields = (rest & stop_i & (~stop_j | (ti > tj) | ((ti == tj) & (i > j)))) | i_after_held
    j_yields = (rest & stop_j & ~i_yields) | j_after_held
    ordered = np.concatenate([np.column_stack((i, j))[i_yields], np.column_stack((j, i))[j_yields]])
    follow = np.concatenate([np.column_stack((i, j))[i_follows], np.column_stack((j, i))[j_follows]])
    one_way = i_follows | j_follows | i_yields | j_yields
    joint = ~one_way & (near[i, j] | special)
    groups, levels, edges, merged = _ordered_groups(n, candidates[joint], follow.astype(int), ordered.astype(int))
    n_joint = int(joint.sum()) + merged
    forward = (ref.orient[i] > 0) & (ref.orient[j] > 0)
    i_behind, j_behind = in_way[i, j] & forward, in_way[j, i] & forward
    inline = np.concatenate(
        [
            np.column_stack((i, j, way[i, j]))[i_behind],
            np.column_stack((j, i, way[j, i]))[j_behind],
        ]
    ).reshape(-1, 3)
    return Coupling(groups, edges, n_joint, int((~one_way & ~joint).sum()), len(ordered) - merged, levels, inline)


def _ordered_groups(n: int, joint: np.ndarray, behind: np.ndarray, ordered: np.ndarray):
    """Groups (components of the ``joint`` pairs), the level of each (a group is solved after the groups of its
    leaders), the one-way edges (follower, leader) between groups, and how many one-way pairs became joint.

    An ``ordered`` pair (a crossing or merge) must be solved in order: the follower plans against the leader's plan.
    A ``behind`` pair may break the order (then the follower plans against its leader's worst case, which holds
    whatever the leader plans). So the order is taken from every edge where it makes no cycle; a cycle of groups
    (cars queued all round a block, crossing orders that go round) first drops its behind edges from the order,
    and the ordered cycles left are merged into one joint group each."""
    edges = np.concatenate([behind, ordered]).reshape(-1, 2)
    is_ordered = np.concatenate([np.zeros(len(behind), bool), np.ones(len(ordered), bool)])
    _, labels = components(n, joint)

    def cycles(use):
        k = int(labels.max()) + 1
        ga, gb = labels[edges[:, 1]], labels[edges[:, 0]]  # the leader's group before the follower's
        keep = use & (ga != gb)
        if int(keep.sum()) < 2:  # a cycle of groups needs two edges at least (most rounds have none)
            return np.zeros(len(edges), dtype=bool)
        scc = strong_components(k, ga[keep], gb[keep])
        return keep & (scc[ga] == scc[gb])  # edges inside a cycle

    use = np.ones(len(edges), dtype=bool)
    use &= ~(cycles(use) & ~is_ordered)  # behind edges on cycles leave the order
    merge = cycles(use)  # ordered cycles: joint
    merged = int(merge.sum())
    if merged:
        _, labels = components(n, np.concatenate([joint, edges[merge]]))
    between = labels[edges[:, 0]] != labels[edges[:, 1]]
    groups = groups_of(labels)
    index = np.empty(n, dtype=int)
    for k, g in enumerate(groups):
        index[g] = k
    order = use & between & ~cycles(use & between)
    levels = longest_path_levels(len(groups), index[edges[order, 1]], index[edges[order, 0]])
    return tuple(groups), levels, edges[between].reshape(-1, 2), merged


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
    couplings (None: every linked pair joint, as the paper plans them), and the ``Coupling``. A linked pair at
    different levels (a bridge and the road under it: ``plan.problem.same_level``) is not coupled at all."""
    pairs = candidate_pairs(groups)
    level = same_level(problem.height, pairs)
    if rule is None:
        if not level.all():  # the groups again, as the components of the pairs that stay linked
            pairs = pairs[level]
            _, labels = components(len(problem.x0), pairs)
            groups = tuple(groups_of(labels))
        return replace(problem, groups=groups), Coupling(groups, np.zeros((0, 2), dtype=int), len(pairs), 0)
    held = np.zeros(len(problem.x0), dtype=bool)
    held[problem.stops[:, 0].astype(int)] = True
    coupling = classify(problem.x0, problem.ref, pairs[level], rule, held)
    coupled = replace(
        problem,
        groups=coupling.groups,
        follow=coupling.follow,
        levels=coupling.levels,
        inline=coupling.inline,
    )
    return coupled, coupling
