"""Kinds of coupling: followers plan against their leader's worst case, cars whose paths stay apart need nothing,
the rest plan jointly; the follower's plan keeps clear of wherever the leader can be."""

from __future__ import annotations

import dataclasses

import numpy as np

from lmmcodrive.config import PlannerConfig, VehicleConfig
from lmmcodrive.plan import admm
from lmmcodrive.plan.collision import EllipseModel, pair_values
from lmmcodrive.plan.cooperative import ADMMPlanner
from lmmcodrive.plan.coupling import CouplingRule, candidate_pairs, classify, couple, worst_case
from lmmcodrive.plan.dynamics import VehicleParams
from lmmcodrive.plan.planner import PlanningProblem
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


def test_crossing_paths_plan_jointly_and_oncoming_lanes_need_nothing():
    x0, _, ref = scenario([(-13, -1.75), (1.75, -13)], [(1, 0), (0, 1)], [8, 8])
    c = classify(x0, ref, _all_pairs(2), RULE)
    assert c.joint == 1 and len(c.follow) == 0 and [len(g) for g in c.groups] == [2]
    # oncoming cars in lanes 3.5 m apart: their paths never come within 3 m
    x0, _, ref = scenario([(0, -1.75), (30, 1.75)], [(1, 0), (-1, 0)], [9, 9])
    c = classify(x0, ref, _all_pairs(2), RULE)
    assert c.kinds == {"joint": 0, "follow": 0, "independent": 1}
    # too close (2.2 m, the head-on scenario): joint
    x0, _, ref = scenario([(0, 0), (30, 2.2)], [(1, 0), (-1, 0)], [9, 9])
    assert classify(x0, ref, _all_pairs(2), RULE).joint == 1


def test_a_car_backing_off_plans_jointly_with_its_neighbours():
    x0, _, ref = scenario([(0, 0), (12, 0)], [(1, 0)] * 2, [5, 5])
    ref = dataclasses.replace(ref, orient=np.array([1.0, -1.0]))
    c = classify(x0, ref, _all_pairs(2), RULE)
    assert c.joint == 1 and len(c.follow) == 0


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
    # a car at 10 m/s, 18 m behind a car doing 4 m/s: the follower must brake
    return scenario([(0, 0), (18, 0)], [(1, 0)] * 2, [10, 4], v_ref=[10.0, 10.0])


def test_a_follower_keeps_clear_of_the_leaders_worst_case_alone():
    x0, U0, ref = _follower_and_leader()
    planner = ADMMPlanner(PlannerConfig(), VehicleConfig())
    problem = PlanningProblem(x0, U0, ref, groups=(np.array([0]), np.array([1])), follow=np.array([[0, 1]]))
    res = planner.plan(problem)
    assert res.info["status"] and res.info["follow_pairs"] == 1  # the follower went to the ADMM, alone
    s = planner.settings
    Xw, Ew = worst_case(x0[1:], ref.take(np.array([1])), 15, 0.1, s.tail_taus, 5.0)
    E, _ = admm.braking_tails(res.X[:, -1], ref, s)
    follower = np.concatenate([res.X[0, 1:], E[0]])[None]
    leader = np.concatenate([Xw[0, 1:], Ew[0]])[None]
    clearance = pair_values(np.concatenate([follower, leader]), np.array([[0, 1]]), EllipseModel(eps=0.2))
    assert clearance.min() >= 0.2 - 0.02
    # and against the leader's actual plan (it plans alone, ignoring the follower) the boxes never touch
    assert not boxes_touch(res.X)
    # without the one-way coupling the follower, planning alone, would drive into the leader's worst case
    alone = planner.plan(PlanningProblem(x0, U0, ref, groups=(np.array([0]), np.array([1]))))
    follower = np.concatenate([alone.X[0, 1:], admm.braking_tails(alone.X[:, -1], ref, s)[0][0]])[None]
    assert pair_values(np.concatenate([follower, leader]), np.array([[0, 1]]), EllipseModel()).min() < 0.0
