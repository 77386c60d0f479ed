"""Kinds of coupling: followers and cars that yield at a crossing plan after their leader, against its plan; cars
whose paths stay apart need nothing; the rest plan jointly; orders that go round are broken."""

from __future__ import annotations

import dataclasses

import numpy as np

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.plan import admm
from lmmcodrive.plan.collision import EllipseModel, pair_values
from lmmcodrive.plan.cooperative import ADMMPlanner
from lmmcodrive.plan.coupling import CouplingRule, _ordered_groups, candidate_pairs, classify, couple, worst_case
from lmmcodrive.plan.dynamics import VehicleParams
from lmmcodrive.plan.problem import PlanningProblem
from tests.plan.scenarios import boxes_touch, scenario

P = VehicleParams()
RULE = CouplingRule.of(PlannerConfig(), VehicleConfig())


def _all_pairs(n):
    return np.column_stack(np.triu_indices(n, k=1))


def test_a_queue_in_one_lane_is_a_chain_of_followers():
    x0, _, ref = scenario([(0, 0), (12, 0), (24, 0)], [(1, 0)] * 3, [8, 8, 8])
    c = classify(x0, ref, _all_pairs(3), RULE)
    assert sorted(map(tuple, c.follow.tolist())) == [(0, 1), (0, 2), (1, 2)]  # each follows the cars ahead
    assert c.joint == 0 and all(len(g) == 1 for g in c.groups)
    level = {int(g[0]): int(k) for g, k in zip(c.groups, c.levels, strict=True)}
    assert level == {2: 0, 1: 1, 0: 2}  # solved front to back


def test_at_a_crossing_the_car_that_gets_there_later_yields_and_two_that_cannot_stop_plan_jointly():
    # car 0 is 13 m from the crossing at 8 m/s, car 1 30 m from it at 8 m/s: car 1 yields (it follows car 0)
    x0, _, ref = scenario([(-13, -1.75), (1.75, -30)], [(1, 0), (0, 1)], [8, 8])
    c = classify(x0, ref, _all_pairs(2), RULE)
    assert c.follow.tolist() == [[1, 0]] and c.kinds["ordered"] == 1 and c.joint == 0
    assert [len(g) for g in c.groups] == [1, 1] and c.levels[[len(g) for g in c.groups].index(1)] >= 0
    level = {int(g[0]): int(k) for g, k in zip(c.groups, c.levels, strict=True)}
    assert level[0] < level[1]  # the leader's group is solved first
    # both 9 m from it at 10 m/s: neither can stop short of it any more
    x0, _, ref = scenario([(-9, -1.75), (1.75, -9)], [(1, 0), (0, 1)], [10, 10])
    c = classify(x0, ref, _all_pairs(2), RULE)
    assert c.joint == 1 and len(c.follow) == 0 and [len(g) for g in c.groups] == [2]


def test_oncoming_lanes_need_nothing_unless_too_close():
    # oncoming cars in lanes 3.5 m apart: their paths never come within 3 m
    x0, _, ref = scenario([(0, -1.75), (30, 1.75)], [(1, 0), (-1, 0)], [9, 9])
    c = classify(x0, ref, _all_pairs(2), RULE)
    assert c.kinds == {"joint": 0, "follow": 0, "ordered": 0, "independent": 1}
    # too close (2.2 m, the head-on scenario), both at speed: joint
    x0, _, ref = scenario([(0, 0), (30, 2.2)], [(1, 0), (-1, 0)], [9, 9])
    assert classify(x0, ref, _all_pairs(2), RULE).joint == 1


def test_orders_that_go_round_are_broken():
    """Follow pairs on a cycle of groups leave the order (their followers then keep clear of the leaders' worst
    case); ordered pairs on a cycle become one joint group."""
    behind = np.array([[1, 0], [2, 1], [0, 2]])  # 1 follows 0, 2 follows 1, 0 follows 2: a ring
    groups, levels, edges, merged = _ordered_groups(4, np.zeros((0, 2), int), behind, np.zeros((0, 2), int))
    assert [len(g) for g in groups] == [1, 1, 1, 1] and len(edges) == 3 and merged == 0
    ordered = behind.copy()
    groups, levels, edges, merged = _ordered_groups(4, np.zeros((0, 2), int), np.zeros((0, 2), int), ordered)
    assert sorted(len(g) for g in groups) == [1, 3] and len(edges) == 0 and merged == 3
    # a chain keeps its order, one level per link
    groups, levels, edges, merged = _ordered_groups(3, np.zeros((0, 2), int), np.array([[1, 0], [2, 1]]), ordered[:0])
    assert {int(g[0]): int(k) for g, k in zip(groups, levels, strict=True)} == {0: 0, 1: 1, 2: 2}


def test_a_car_backing_off_plans_jointly_with_the_cars_of_its_knot_only():
    """A reversing car and the cars of its back-off (``RefWindow.knot``) plan together; its pairs with other cars,
    and the pairs of the knot's other cars, are classified as any pair is (a queue behind stays a queue)."""
    x0, _, ref = scenario([(0, 0), (12, 0), (24, 0), (36, 0)], [(1, 0)] * 4, [5, 5, 5, 5])
    # car 1 backs off out of knot 7 with car 2 (car 0 stands behind it, car 3 ahead of car 2, neither in the knot)
    ref = dataclasses.replace(ref, orient=np.array([1.0, -1.0, 1.0, 1.0]), knot=np.array([-1, 7, 7, -1]))
    c = classify(x0, ref, _all_pairs(4), RULE)
    assert c.joint == 1 and [sorted(g.tolist()) for g in c.groups if len(g) > 1] == [[1, 2]]
    assert (2, 3) in set(map(tuple, c.follow.tolist()))  # car 2 follows car 3 as before
    # with the whole queue in the knot, only the reversing car's three pairs are joint (all six were)
    ref = dataclasses.replace(ref, knot=np.array([7, 7, 7, 7]))
    c = classify(x0, ref, _all_pairs(4), RULE)
    assert c.joint == 3


def test_only_linked_pairs_are_classified():
    x0, _, ref = scenario([(0, 0), (12, 0), (24, 0)], [(1, 0)] * 3, [8, 8, 8])
    c = classify(x0, ref, np.array([[0, 1]]), RULE)
    assert c.follow.tolist() == [[0, 1]]
    groups = (np.array([0, 2]), np.array([1]))
    assert candidate_pairs(groups).tolist() == [[0, 2]]


def test_joint_coupling_keeps_the_grouping():
    x0, U0, ref = scenario([(0, 0), (12, 0)], [(1, 0)] * 2, [8, 8])
    problem = PlanningProblem(x0, U0, ref)
    groups = (np.array([0, 1]),)
    same, kinds = couple(problem, groups, None)
    assert same.groups == groups and len(same.follow) == 0 and kinds.joint == 1
    typed, kinds = couple(problem, groups, RULE)
    assert [len(g) for g in typed.groups] == [1, 1] and typed.follow.tolist() == [[0, 1]]


def test_worst_case_is_full_braking_along_the_path():
    x0, _, ref = scenario([(5, 0.3)], [(1, 0)], [10])
    taus = np.array([0.3, 0.6, 1.2])
    X, E = worst_case(x0, ref, 15, 0.1, taus, 5.0)
    t = np.concatenate([np.arange(16) * 0.1, 1.5 + taus])
    s = np.where(t < 2.0, 10 * t - 2.5 * t**2, 10.0)
    got = np.concatenate([X[0], E[0]])
    assert np.allclose(got[:, 0], 5 + s) and np.allclose(got[:, 1], 0.3)  # lateral offset kept
    assert np.allclose(got[:, 3], np.maximum(10 - 5 * t, 0.0))


def _follower_and_leader():
    # a car at 10 m/s, 18 m behind a car that keeps 4 m/s: the follower must brake
    return scenario([(0, 0), (18, 0)], [(1, 0)] * 2, [10, 4], v_ref=[10.0, 4.0])


def _clearance(follower_X, leader_X, ref, s):
    """The smallest ``l`` between the follower's plan and a leader's trajectory, braking tails included."""
    E, _ = admm.braking_tails(np.stack([follower_X[-1], leader_X[-1]]), ref, s)
    seq = np.stack([np.concatenate([follower_X[1:], E[0]]), np.concatenate([leader_X[1:], E[1]])])
    return pair_values(seq, np.array([[0, 1]]), EllipseModel(eps=0.2)).min()


def test_a_follower_plans_after_its_leader_and_keeps_clear_of_its_plan():
    x0, U0, ref = _follower_and_leader()
    planner = ADMMPlanner(PlannerConfig(), VehicleConfig())
    groups = (np.array([0]), np.array([1]))
    problem = PlanningProblem(x0, U0, ref, groups=groups, follow=np.array([[0, 1]]), levels=np.array([1, 0]))
    res = planner.plan(problem)
    assert res.info["status"] and res.info["follow_pairs"] == 1 and res.info["levels"] == 1
    assert _clearance(res.X[0], res.X[1], ref, planner.settings) >= planner.settings.obstacle_offset - 0.005
    assert not boxes_touch(res.X)
    # without the one-way coupling the follower, planning alone, would drive into the leader
    alone = planner.plan(PlanningProblem(x0, U0, ref, groups=groups))
    assert _clearance(alone.X[0], alone.X[1], ref, planner.settings) < 0.0


def test_a_leader_not_yet_solved_counts_by_its_worst_case():
    x0, U0, ref = _follower_and_leader()
    planner = ADMMPlanner(PlannerConfig(), VehicleConfig())
    problem = PlanningProblem(x0, U0, ref, groups=(np.array([0]), np.array([1])), follow=np.array([[0, 1]]))
    s = planner.settings
    unsolved = planner._obstacles(problem, np.zeros((2, 16, 4)), np.zeros(2, dtype=bool))
    Xw, Ew = worst_case(x0[1:], ref.take(np.array([1])), 15, 0.1, s.tail_taus, 5.0)
    assert np.allclose(unsolved.X[0], Xw[0]) and np.allclose(unsolved.E[0], Ew[0])
    plan = np.repeat(x0[None], 16, axis=0).transpose(1, 0, 2)  # a leader standing where it is
    solved = planner._obstacles(problem, plan, np.array([False, True]))
    assert np.allclose(solved.X[0], plan[1]) and unsolved.pairs.tolist() == solved.pairs.tolist() == [[0, 0]]


def _held(ref, row, metres):
    """``ref`` with row ``row``'s window ending ``metres`` ahead of its start, as a stop line ends it."""
    xy, yaw, v = ref.xy.copy(), ref.yaw.copy(), ref.v.copy()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy[row], axis=0), axis=1))])
    end = int(np.searchsorted(s, metres, side="right")) - 1
    xy[row, end + 1 :], yaw[row, end + 1 :], v[row, end:] = xy[row, end], yaw[row, end], 0.0
    return dataclasses.replace(ref, xy=xy, yaw=yaw, v=v)


def test_a_follower_too_close_behind_a_held_car_is_ordered_after_it():
    # 6 m behind, 5 m/s against 2 m/s: too close to follow by its leader's worst case, so the pair was joint and
    # the solve could push the held car past its line; held 8 m ahead, the leader stands there at the latest
    x0, _, ref = scenario([(0, 0), (6, 0)], [(1, 0), (1, 0)], [5, 2])
    free = classify(x0, ref, _all_pairs(2), RULE)
    assert free.joint == 1 and len(free.follow) == 0
    ref = _held(ref, 1, 8.0)
    assert classify(x0, ref, _all_pairs(2), RULE).joint == 1  # not told which car is held
    held = classify(x0, ref, _all_pairs(2), RULE, held=np.array([False, True]))
    assert held.follow.tolist() == [[0, 1]] and held.kinds["ordered"] == 1 and held.joint == 0
    level = {int(g[0]): int(k) for g, k in zip(held.groups, held.levels, strict=True)}
    assert level[1] < level[0]  # the held car is planned first, then its follower against its plan
    # a follower that could not stop behind the line either stays joint
    x0, _, ref = scenario([(0, 0), (6, 0)], [(1, 0), (1, 0)], [9, 2])
    too_fast = classify(x0, _held(ref, 1, 2.0), _all_pairs(2), RULE, held=np.array([False, True]))
    assert too_fast.joint == 1 and len(too_fast.follow) == 0


def test_cars_at_different_levels_are_never_coupled():
    """A bridge over a road: two cars whose paths cross in x, y (the crossing of the test above, both too close
    to stop) plan jointly at one level and alone when one is 11 m above the other, whatever the grouping said."""
    x0, U0, ref = scenario([(-9, -1.75), (1.75, -9)], [(1, 0), (0, 1)], [10, 10])
    groups = (np.array([0, 1]),)
    for height, together in ((np.array([0.0, 0.5]), True), (np.array([0.0, 11.0]), False)):
        problem = PlanningProblem(x0, U0, ref, height=height)
        typed, kinds = couple(problem, groups, RULE)
        assert (kinds.joint == 1 and [len(g) for g in typed.groups] == [2]) == together
        assert len(typed.follow) == 0
        paper, kinds = couple(problem, groups, None)  # every linked pair joint: the link itself goes
        assert [len(g) for g in paper.groups] == ([2] if together else [1, 1]) and kinds.joint == int(together)


def test_same_level_compares_road_heights():
    from lmmcodrive.maps.network import LEVEL_APART
    from lmmcodrive.plan.problem import same_level

    pairs = np.array([[0, 1], [0, 2], [1, 2]])
    height = np.array([0.0, LEVEL_APART - 0.1, 11.0])
    assert same_level(height, pairs).tolist() == [True, False, False]
    assert same_level(None, pairs).tolist() == [True, True, True]


def test_inline_pairs_are_the_cars_in_a_way_ahead_whatever_their_kind():
    # a queue (followers), a car close behind another (joint), one 1.5 m off the lane ahead (in the way, off the
    # path), and one in the next lane 4 m over (in nobody's way)
    x0, _, ref = scenario([(0, 0), (12, 0), (18, 0), (30, 1.5), (20, 4.0)], [(1, 0)] * 5, [8, 8, 8, 2, 8])
    c = classify(x0, ref, _all_pairs(5), RULE)
    inline = {(int(f), int(lead)): gap for f, lead, gap in c.inline}
    assert set(inline) == {(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)}
    assert abs(inline[(0, 1)] - 12.0) <= 0.5 and abs(inline[(1, 2)] - 6.0) <= 0.5  # rear axle to rear axle
    assert (1, 2) not in {tuple(p) for p in c.follow.tolist()}  # too close to follow: joint, still in line
    # side by side less than a width apart, each in the other's way: neither is behind
    x0, _, ref = scenario([(0, 0), (0.5, 1.5)], [(1, 0)] * 2, [5, 5])
    assert len(classify(x0, ref, _all_pairs(2), RULE).inline) == 0


def test_couple_hands_the_inline_pairs_to_the_problem():
    x0, U0, ref = scenario([(0, 0), (12, 0)], [(1, 0)] * 2, [8, 8])
    problem, coupling = couple(PlanningProblem(x0, U0, ref), (np.array([0, 1]),), RULE)
    assert problem.inline.shape == (1, 3) and problem.inline[0, :2].tolist() == [0, 1]
    assert np.array_equal(problem.inline, coupling.inline)
