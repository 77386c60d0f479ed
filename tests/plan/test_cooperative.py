"""The cooperative planners behind the planner protocol: groups, singletons, batch vs process pool, IPOPT."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lmmcodrive.config import ExperimentConfig, apply_overrides
from lmmcodrive.errors import ConfigError
from lmmcodrive.plan import admm
from lmmcodrive.plan.collision import pair_values
from lmmcodrive.plan.cooperative import (
    ADMMPlanner,
    closest_pair,
    closest_pair_value,
    footprints_touch,
    touching_pairs,
)
from lmmcodrive.plan.dynamics import rollout, rollout_applied
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.plan.problem import PlanningProblem, vehicle_params
from lmmcodrive.plan.reference import RefWindow
from tests.plan.scenarios import SCENARIOS, boxes_touch, scenario


def _two_groups_and_a_single() -> PlanningProblem:
    xa, Ua, ra = SCENARIOS["crossing"]
    xb, Ub, rb = SCENARIOS["following"]
    shift = np.array([400.0, 0.0])
    xb = xb + np.array([*shift, 0.0, 0.0])
    rb = RefWindow(rb.xy + shift, rb.yaw, rb.v)
    xs, Us, rs = SCENARIOS["head_on"]
    xs, Us = xs[:1] + np.array([0.0, 300.0, 0.0, 0.0]), Us[:1]
    rs = RefWindow(rs.xy[:1] + np.array([0.0, 300.0]), rs.yaw[:1], rs.v[:1])
    ref = RefWindow(*(np.concatenate([getattr(r, f) for r in (ra, rb, rs)]) for f in ("xy", "yaw", "v")))
    groups = (np.array([0, 1]), np.array([2, 3]), np.array([4]))
    return PlanningProblem(np.concatenate([xa, xb, xs]), np.concatenate([Ua, Ub, Us]), ref, groups)


def _config(**planner):
    return apply_overrides(ExperimentConfig(), {"planner": planner})


def test_admm_planner_solves_groups_and_plans_singletons_alone():
    c = _config(name="admm")
    planner = make_planner(c.planner, c.vehicle)
    problem = _two_groups_and_a_single()
    result = planner.plan(problem)
    assert result.group_sizes == (2, 2, 1) and result.info["status"] == ["converged", "converged"]
    assert result.info["coupled_pairs"] == 2  # one pair in each group of two
    for g in problem.groups[:2]:
        assert pair_values(result.X[g], np.array([[0, 1]]))[:, 1:].min() >= 0.0
        assert not boxes_touch(result.X[g])  # l >= 0 alone lets boxes touch (up to l = 0.160)
    alone = make_planner(_config(name="independent").planner, c.vehicle)
    single = alone.plan(
        dataclasses.replace(
            problem, x0=problem.x0[4:], U0=problem.U0[4:], ref=problem.ref.take(np.array([4])), groups=()
        )
    )
    assert np.allclose(result.X[4], single.X[0])  # a singleton is the independent planner


def _batched_and_pooled(problem: PlanningProblem):
    """The ADMM planner's plans of ``problem`` in one batch and in a pool of two workers."""
    c = _config(name="admm")
    batched = make_planner(c.planner, c.vehicle).plan(problem)
    pooled_planner = make_planner(_config(name="admm", parallel="process", workers=2).planner, c.vehicle)
    try:
        pooled = pooled_planner.plan(problem)
    finally:
        pooled_planner.close()
    assert np.allclose(batched.X, pooled.X) and np.allclose(batched.U, pooled.U)
    return batched, pooled


def test_process_pool_gives_the_batched_answer():
    batched, pooled = _batched_and_pooled(_two_groups_and_a_single())
    assert batched.info["coupled_pairs"] == pooled.info["coupled_pairs"] == 2


def _three_groups() -> PlanningProblem:
    parts = []
    for k, name in enumerate(("crossing", "following", "head_on")):
        x, U, r = SCENARIOS[name]
        shift = np.array([400.0 * k, 0.0])
        parts.append((x + np.array([*shift, 0.0, 0.0]), U, RefWindow(r.xy + shift, r.yaw, r.v)))
    ref = RefWindow(*(np.concatenate([getattr(p[2], f) for p in parts]) for f in ("xy", "yaw", "v")))
    groups = tuple(np.arange(2 * k, 2 * k + 2) for k in range(3))
    return PlanningProblem(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), ref, groups)


def test_process_pool_shares_of_groups_give_the_batched_answer():
    batched, pooled = _batched_and_pooled(_three_groups())  # one worker solves two groups in one batch
    assert batched.info["status"] == pooled.info["status"] and batched.info["coupled_pairs"] == 3


def test_shares_balance_the_work():
    from lmmcodrive.plan.cooperative import _shares

    assert _shares([10, 2, 2, 3, 9], 2) == [[0], [1, 2, 3, 4]]  # work 100 against 81 + 9 + 4 + 4
    assert _shares([2, 2], 4) == [[0], [1]]
    assert sorted(k for share in _shares([5, 4, 3, 2, 2, 2], 3) for k in share) == list(range(6))


def test_centralized_planner_through_the_protocol():
    x0, U0, ref = SCENARIOS["crossing"]
    c = _config(name="centralized")
    result = make_planner(c.planner, c.vehicle).plan(PlanningProblem(x0, U0, ref, (np.array([0, 1]),)))
    assert result.info["status"] == ["Solve_Succeeded"] and result.info["failed_solves"] == 0
    # what is executed is the exact rollout of IPOPT's inputs, which hold the configured margin
    assert np.array_equal(result.X, rollout(x0, result.U, vehicle_params(c.vehicle)))
    assert pair_values(result.X, np.array([[0, 1]]))[:, 1:].min() >= c.planner.collision_margin - 1e-6


def test_a_failed_ipopt_solve_is_counted_and_replaced_by_a_checked_plan():
    """IPOPT stopped at 2 iterations (``Maximum_Iterations_Exceeded``) is not executed: the group gets the ADMM's
    plan, an exact rollout within the input bounds that keeps the pair apart."""
    from lmmcodrive.plan.cooperative import CentralizedPlanner

    x0, U0, ref = SCENARIOS["crossing"]
    c = _config(name="centralized")
    planner = CentralizedPlanner(c.planner, c.vehicle, max_iter=2)
    result = planner.plan(PlanningProblem(x0, U0, ref, (np.array([0, 1]),)))
    assert result.info["status"] == ["fallback:Maximum_Iterations_Exceeded"] and result.info["failed_solves"] == 1
    p = vehicle_params(c.vehicle)
    assert np.array_equal(result.X, rollout(x0, result.U, p))
    assert (result.U >= p.u_lower).all() and (result.U <= p.u_upper).all()
    assert pair_values(result.X, np.array([[0, 1]]))[:, 1:].min() >= 0.0
    assert not boxes_touch(result.X)


@pytest.mark.parametrize("episode", [1, 2])
def test_a_full_town10hd_episode_with_admm_and_manhattan_grouping_has_no_collision(episode):
    """10 CAVs, DF dispatch, DESIGN's demand, every default (ADMM with braking tails, Manhattan grouping, junction
    gate, typed coupling). Asserted: no collision, every request delivered, and cars were coupled, both jointly
    (groups of two or more) and one-way (followers), in episodes 1 and 2, about 15 s each. Episodes 3 and 4 and the
    other towns are measured by ``benchmarks/towns.py`` instead (docs/performance.md, "Towns")."""
    from lmmcodrive.experiment.episode import run_episode
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.schedule import make_dispatcher
    from tests.support import shared_map

    config = apply_overrides(
        ExperimentConfig(), {"map": {"name": str(shared_map("Town10HD"))}, "planner": {"name": "admm"}}
    )
    assert config.fleet.vehicles == 10 and config.planner.grouping == "manhattan"
    scenario = build_scenario(config)
    planner = make_planner(config.planner, config.vehicle)
    result = run_episode(scenario, config, make_dispatcher("df"), planner, episode)
    m = result.metrics
    assert m["collisions"] == 0
    assert m["served"] == m["requests"]  # and nobody waits for ever: every request is delivered
    assert max(r["max_group"] for r in result.rounds) >= 2  # the grouping did join cars
    assert sum(r["follow_pairs"] for r in result.rounds) > 0 and sum(r["joint_pairs"] for r in result.rounds) > 0


def test_braking_tails_cannot_brake_harder_than_the_car():
    config = _config(name="admm", tail_decel=6.0)
    with pytest.raises(ConfigError, match=r"planner\.tail_decel"):
        make_planner(config.planner, config.vehicle)
    make_planner(_config(name="admm", tail_decel=6.0, tail_time=0.0).planner, config.vehicle)  # no tails: unused


DATA = Path(__file__).parent / "data"


def _lane_change_group() -> PlanningProblem:
    """Town10HD, DF, episode 3, the MPC round at 310 s (the group of cars 0, 2, 7 and 9, as the world handed it to
    the planner): car 7 (row 2) changes lanes into the lane of car 0 (row 0) while car 0 is alongside, 2.75 m
    apart at 9-10 m/s. Before the retry this round's plan was accepted with ``l = -0.035`` and the two collided at
    310.9 s."""
    d = np.load(DATA / "town10hd_df3_lane_change.npz")
    ref = RefWindow(**{k.removeprefix("ref_"): d[k] for k in d.files if k.startswith("ref_")})
    return PlanningProblem(d["x0"], d["U0"], ref, (np.arange(len(d["x0"])),))


def test_a_plan_whose_footprints_touch_is_solved_again_and_the_cars_kept_apart():
    problem = _lane_change_group()
    c = ExperimentConfig()
    orient = problem.ref.orient
    first = make_planner(dataclasses.replace(c.planner, retry_offset=0.0), c.vehicle).plan(problem)
    assert boxes_touch(first.X) and footprints_touch(first.X, orient, c.vehicle)  # what the episode executed
    assert closest_pair(first.X, orient, ADMMPlanner(c.planner, c.vehicle).model) == (0, 2)
    planner = make_planner(c.planner, c.vehicle)
    result = planner.plan(problem)
    assert result.info["retries"] == 1 and result.info["status"][0].startswith("retried:")
    assert not boxes_touch(result.X) and not footprints_touch(result.X, orient, c.vehicle)
    assert closest_pair_value(result.X, orient, planner.model) > closest_pair_value(first.X, orient, planner.model)
    X, _ = rollout_applied(problem.x0, result.U, vehicle_params(c.vehicle))
    assert np.allclose(X, result.X)  # a plan the cars can drive: the rollout of its own inputs


def test_a_touching_pair_is_solved_again_on_its_own_against_the_other_plans():
    """The lane-change round without its retry: the pair that touches (rows 0 and 2) solved as a group of two, the
    other two cars' plans fixed, is parted; the others keep their plans, and the new plans are drivable."""
    problem = _lane_change_group()
    c = ExperimentConfig()
    orient = problem.ref.orient
    first = make_planner(dataclasses.replace(c.planner, retry_offset=0.0), c.vehicle).plan(problem)
    assert touching_pairs(first.X, orient, c.vehicle).tolist() == [[0, 2]]
    planner = ADMMPlanner(c.planner, c.vehicle)
    none = admm.Obstacles.none(problem.U0.shape[1], len(planner.settings.tail_taus))
    X, U, repaired = planner._repair_pairs(problem, np.arange(4), first.X, first.U, none)
    assert repaired == 1 and not len(touching_pairs(X, orient, c.vehicle))
    assert np.array_equal(X[[1, 3]], first.X[[1, 3]]) and np.array_equal(U[[1, 3]], first.U[[1, 3]])
    assert np.allclose(rollout_applied(problem.x0, U, vehicle_params(c.vehicle))[0], X, atol=1e-6)
    assert planner._repair_pairs(problem, np.arange(4), X, U, none)[2] == 0  # nothing touches: nothing to do


def test_plans_that_keep_their_footprints_apart_are_not_solved_again():
    c = _config(name="admm")
    result = make_planner(c.planner, c.vehicle).plan(_two_groups_and_a_single())
    assert not boxes_touch(result.X[:2]) and not boxes_touch(result.X[2:4])
    assert result.info["retries"] == 0 and not any(s.startswith("retr") for s in result.info["status"])


def test_footprints_touch_is_the_worlds_box_check_and_mirrors_a_reversing_car():
    rng = np.random.default_rng(3)
    v = ExperimentConfig().vehicle
    seen = set()
    for _ in range(300):
        X = np.zeros((3, 4, 4))
        X[..., :2] = rng.uniform(0.0, 9.0, (3, 4, 2))
        X[..., 2] = rng.uniform(-np.pi, np.pi, (3, 4))
        touch = footprints_touch(X, np.ones(3), v)
        assert touch == boxes_touch(X)
        seen.add(touch)
        flipped = X.copy()  # car 1 reversing: the world's flipped state, heading + pi, its box behind the axle
        flipped[1, :, 2] += np.pi
        assert footprints_touch(flipped, np.array([1.0, -1.0, 1.0]), v) == touch
    assert seen == {True, False}


def test_touching_pairs_are_the_pairs_whose_boxes_meet_in_the_order_they_first_do():
    v = ExperimentConfig().vehicle
    X = np.zeros((3, 6, 4))
    X[:, :, 0] = np.array([0.0, 30.0, 60.0])[:, None]
    X[2, 4:, 0] = 33.0  # car 2 meets car 1 at step 4
    X[0, 2:, 0] = 28.0  # car 0 meets car 1 at step 2
    assert touching_pairs(X, np.ones(3), v).tolist() == [[0, 1], [1, 2]]
    assert touching_pairs(X, np.ones(3), v, steps=3).tolist() == [[0, 1]]
    assert touching_pairs(X[:, :2], np.ones(3), v).shape == (0, 2)


def test_a_plan_still_touching_after_the_retry_brakes_the_car_that_runs_into_the_other():
    """A car at 8 m/s planned on at its speed into a car standing 12 m ahead: braking at full force it stops 1 m
    short; braking the standing car changes nothing, so the one that runs into it brakes. Where braking either car
    leaves it touching (both already overlap), the plan is kept as it was."""
    c = ExperimentConfig()
    x0, U0, ref = scenario([(0.0, 0.0), (12.0, 0.0)], [(1, 0), (1, 0)], [8.0, 0.0])
    problem = PlanningProblem(x0, U0, ref, (np.array([0, 1]),))
    planner = ADMMPlanner(c.planner, c.vehicle)
    params = vehicle_params(c.vehicle)
    X, U = rollout_applied(x0, U0, params)
    assert len(touching_pairs(X, np.ones(2), c.vehicle))
    Xb, Ub, braked = planner._yield_by_braking(problem, np.array([0, 1]), X, U)
    assert braked == 1 and np.all(Ub[0, :, 1] <= 0.0) and np.allclose(Ub[1], U[1])
    assert not len(touching_pairs(Xb, np.ones(2), c.vehicle))
    assert np.allclose(rollout_applied(x0, Ub, params)[0], Xb)  # a plan the cars can drive
    close = PlanningProblem(x0 + np.array([8.0, 0.0, 0.0, 0.0]) * [[1], [0]], U0, ref, (np.array([0, 1]),))
    Xc, _ = rollout_applied(close.x0, U0, params)
    Xk, _, braked = planner._yield_by_braking(close, np.array([0, 1]), Xc, U)
    assert braked == 0 and np.array_equal(Xk, Xc)


def test_planner_safe_stop_brakes_the_car_that_runs_into_another_and_the_one_it_then_meets():
    """``planner.safe_stop``: a car at 8 m/s planned on at its speed into a car standing 12 m ahead, and a car at
    8 m/s 7 m behind it planned on too. Executed as planned the first two collide; braking the one that runs into
    the standing car parts them but hands the third a collision, so that one brakes as well, and nothing touches in
    the executed steps or in a stop after them. The standing car keeps its plan; a round whose plans touch nowhere
    and leave every car room to stop is left as it was."""
    from lmmcodrive.plan.problem import PlanResult

    c = _config(name="admm", safe_stop=True)
    x0, U0, ref = scenario([(24.0, 0.0), (12.0, 0.0), (5.0, 0.0)], [(1, 0)] * 3, [0.0, 8.0, 8.0])
    problem = PlanningProblem(x0, U0, ref, (np.array([0]), np.array([1]), np.array([2])))
    planner = ADMMPlanner(c.planner, c.vehicle)
    params = vehicle_params(c.vehicle)
    X, U = rollout_applied(x0, U0, params)
    executed = c.planner.execute
    assert touching_pairs(X, ref.orient, c.vehicle, steps=executed).tolist() == [[0, 1]]  # the case is one
    planned = PlanResult(X, U, 0, 0.0, (1, 1, 1))
    got = planner._safe_stop(problem, planned)
    assert got.info["safe_stop_braked"] == 2 and not len(touching_pairs(got.X, ref.orient, c.vehicle, steps=executed))
    assert np.array_equal(got.U[0], U[0]) and np.all(got.U[1:, :, 1] < 0.0)
    assert np.allclose(rollout_applied(x0, got.U, params)[0], got.X)  # plans the cars can drive
    assert np.all(got.X[1:, -1, 3] < 1.0) and got.X[0, -1, 0] - got.X[1, -1, 0] > c.vehicle.length
    U_first = U.copy()
    U_first[1] = got.U[1]
    X_first = rollout_applied(x0, U_first, params)[0]
    assert touching_pairs(X_first, ref.orient, c.vehicle, steps=executed).tolist() == [[1, 2]]  # the handed-on one
    apart = np.array([30.0, 0.0, -30.0])[:, None, None] * np.array([1.0, 0.0, 0.0, 0.0])  # first ahead, last back
    far = dataclasses.replace(planned, X=X + apart)
    assert planner._safe_stop(problem, far) is far  # nothing touches: the round as it was


def _left_turn(radius: float = 8.0):
    """A route turning left on a quarter circle of ``radius`` from heading east at the origin, then straight on
    north for 60 m."""
    from lmmcodrive.maps.network import LanePoint
    from lmmcodrive.routing import _make_route

    angle = np.linspace(0.0, np.pi / 2, 40)
    arc = np.stack((radius * np.sin(angle), radius - radius * np.cos(angle)), 1)
    xy = np.concatenate((arc, [[radius, radius + d] for d in range(1, 61)]))
    here = LanePoint(0, 0.0, 0.0, 0.0, 0.0)
    return _make_route(xy, (0,), here, here)


def test_a_stop_along_the_path_steers_with_its_curvature_where_braking_takes_the_car():
    """``path_stop_steering``: on the turn the steering of its radius, on the straight after it none, and from a
    state near the turn's end it straightens where braking reaches the straight; a function of the state and the
    path, the same for a window of the same route that starts further on."""
    from lmmcodrive.plan.cooperative import path_stop_steering
    from lmmcodrive.plan.reference import make_window

    v = vehicle_params(ExperimentConfig().vehicle)
    turn = _left_turn()
    speeds = np.full(len(turn.xy), 8.0)
    on_arc = int(np.argmin(abs(turn.s - 2.0)))
    window = make_window(turn, speeds, 0, 0, 45)
    state = np.array([[*turn.xy[on_arc], turn.yaw[on_arc], 2.0]])  # 2 m/s: a stop of 0.4 m, on the arc
    assert np.allclose(path_stop_steering(state, window, 5, v), np.arctan(v.wheelbase / 8.0), atol=0.01)
    straight_on = int(np.argmin(abs(turn.s - 20.0)))
    state = np.array([[*turn.xy[straight_on], turn.yaw[straight_on], 8.0]])
    assert np.allclose(path_stop_steering(state, make_window(turn, speeds, 10, 0, 45), 20, v), 0.0, atol=1e-9)
    near_end = int(np.argmin(abs(turn.s - 10.0)))  # 2.6 m before the straight at 8 m/s: straightens within it
    state = np.array([[*turn.xy[near_end], turn.yaw[near_end], 8.0]])
    steer = path_stop_steering(state, window, 20, v)[0]
    assert steer[0] > 0.25 and np.all(np.diff(steer) <= 1e-12) and np.all(steer[6:] == 0.0)
    assert np.array_equal(steer, path_stop_steering(state, make_window(turn, speeds, 5, 0, 45), 20, v)[0])


def test_planner_safe_stop_stops_a_car_along_its_path_not_on_the_arc_of_its_last_steering():
    """A car at 8 m/s finishing a left turn of 8 m radius: the round leaves it at the turn's end with its wheel
    still turned (its plan keeps the turn's steering), beside a car standing 3.6 m to its left, facing it (waiting
    to turn into the junction the first one leaves). Its stop after the round steers along its path, which runs
    straight on: nothing touches and the round is kept (with the turn's steering held, its stop would curve into
    the standing car, and it was braked at the junction's exit). Standing 13 m ahead on its path instead, the car
    waiting is in the way of that stop: it brakes now."""
    from lmmcodrive.plan.problem import PlanResult
    from lmmcodrive.plan.reference import make_window, stack_windows
    from tests.plan.scenarios import straight

    c = _config(name="admm", safe_stop=True)
    v, R, T, executed = c.vehicle, 8.0, c.planner.horizon, c.planner.execute
    turn = _left_turn(R)
    k = int(np.argmin(abs(turn.s - 5.0)))  # 5 m into the turn: the round ends where the path straightens
    window = make_window(turn, np.full(len(turn.xy), 8.0), k, 0, 45)
    planner = ADMMPlanner(c.planner, c.vehicle)
    for other, braked in (((R - 3.6, R + 5.0), 0), ((R, R + 13.0), 1)):
        ref = stack_windows([window, make_window(straight(other, (0, -1)), np.full(81, 10.0), 0, 0, 45)])
        x0 = np.array([[*turn.xy[k], turn.yaw[k], 8.0], [*other, -np.pi / 2, 0.0]])
        U = np.zeros((2, T, 2))
        U[0, :, 0] = np.arctan(v.wheelbase / R)
        X, U = rollout_applied(x0, U, vehicle_params(v))
        assert not len(touching_pairs(X, ref.orient, v, steps=executed))  # the round itself touches nothing
        assert abs(X[0, executed, 2] - np.pi / 2) < 0.05  # it leaves the car heading north, its wheel turned
        planned = PlanResult(X, U, 0, 0.0, (1, 1))
        got = planner._safe_stop(PlanningProblem(x0, U, ref, (np.array([0]), np.array([1]))), planned)
        if not braked:
            assert got is planned
        else:
            assert got.info["safe_stop_braked"] == 1 and np.all(got.U[0, :, 1] < 0.0)
            assert not len(touching_pairs(got.X, ref.orient, v))


def test_planner_safe_stop_brakes_a_car_that_the_round_would_leave_unable_to_stop_behind_a_standing_one():
    """A car at 8 m/s planned on at its speed, 18 m behind a standing car: the round leaves it 10 m behind at 8
    m/s, too close to stop (6.4 m at 5 m/s^2 and a car's length), though nothing touches in the executed steps;
    with ``planner.safe_stop`` it brakes now and stops behind; without, its plan is kept (through the planner)."""
    from lmmcodrive.plan.problem import PlanResult

    x0, U0, ref = scenario([(30.0, 0.0), (12.0, 0.0)], [(1, 0)] * 2, [0.0, 8.0])
    problem = PlanningProblem(x0, U0, ref, (np.array([0]), np.array([1])))
    c = _config(name="admm", safe_stop=True)
    X, U = rollout_applied(x0, U0, vehicle_params(c.vehicle))
    assert not len(touching_pairs(X, ref.orient, c.vehicle, steps=c.planner.execute))
    got = ADMMPlanner(c.planner, c.vehicle)._safe_stop(problem, PlanResult(X, U, 0, 0.0, (1, 1)))
    assert got.info["safe_stop_braked"] == 1 and np.all(got.U[1, :, 1] < 0.0) and np.array_equal(got.U[0], U[0])
    assert got.X[0, -1, 0] - got.X[1, -1, 0] > c.vehicle.length
    # through the planner: each car planned alone (no coupling links them), then the check
    plain = make_planner(_config(name="admm").planner, c.vehicle).plan(problem)
    checked = make_planner(c.planner, c.vehicle).plan(problem)
    assert "safe_stop_braked" not in plain.info and plain.X[1, -1, 3] > 5.0
    assert checked.info["safe_stop_braked"] == 1 and checked.X[1, -1, 3] < 1.0


def test_a_stop_line_stops_a_car_the_reference_would_drive_on():
    """``PlanningProblem.stops``: a car held 6 m ahead at 6 m/s (room to stop at 3 m/s^2) keeps its rear axle
    behind the line although its reference asks for 6 m/s throughout; without the stop it drives on. A standing
    car placed at the stop line's pose is what keeps it (``Obstacles.with_standing``), solved through the ADMM."""
    from lmmcodrive.plan.collision import EllipseModel, stand_off

    c = _config(name="admm")
    planner = make_planner(c.planner, c.vehicle)
    T, W = c.planner.horizon, c.planner.window_size
    xy = np.column_stack((np.arange(W) - 5.0, np.zeros(W)))
    ref = RefWindow(xy[None], np.zeros((1, W)), np.full((1, W), 6.0))
    x0, U0 = np.array([[0.0, 0.0, 0.0, 6.0]]), np.zeros((1, T, 2))
    line = 6.0
    gap = stand_off(EllipseModel(eps=c.planner.collision_margin))
    held = PlanningProblem(x0, U0, ref, stops=np.array([[0, line + gap, 0.0, 0.0]]))
    X = planner.plan(held).X
    assert X[0, :, 0].max() <= line + 0.1 and X[0, -1, 3] < 3.0  # braking, its tail able to stop behind
    free = planner.plan(PlanningProblem(x0, U0, ref)).X
    assert free[0, -1, 0] > line + 2.0


def test_cars_planned_apart_whose_executed_plans_touch_are_parted():
    """Two cars reaching a crossing together, in groups of their own (a pair the coupling called independent):
    each planned alone they would touch in the steps the world executes; the planner parts them (the pair solved
    as a group of two, or one braking), and a round where nothing touches across groups is left as it was."""
    c = ExperimentConfig()
    x0, U0, ref = scenario([(-9.0, -1.75), (1.75, -9.0)], [(1, 0), (0, 1)], [8, 8])
    apart = PlanningProblem(x0, U0, ref, (np.array([0]), np.array([1])))
    executed = c.planner.execute
    alone = make_planner(_config(name="independent").planner, c.vehicle).plan(apart)
    assert len(touching_pairs(alone.X, ref.orient, c.vehicle, steps=executed))  # the case is one
    result = make_planner(c.planner, c.vehicle).plan(apart)
    assert not len(touching_pairs(result.X, ref.orient, c.vehicle, steps=executed))
    assert result.info["parted_across"] + result.info["braked_across"] >= 1
    assert np.allclose(rollout_applied(x0, result.U, vehicle_params(c.vehicle))[0], result.X, atol=1e-6)
    far = PlanningProblem(*scenario([(-60.0, -1.75), (1.75, -60.0)], [(1, 0), (0, 1)], [8, 8]), apart.groups)
    assert "parted_across" not in make_planner(c.planner, c.vehicle).plan(far).info


def _line(xs, vs, accel, T=15):
    """Cars on the x axis heading +x at ``xs`` with speeds ``vs``, planned at constant ``accel`` each."""
    from lmmcodrive.plan.dynamics import VehicleParams, rollout_applied

    p = VehicleParams()
    x0 = np.array([[x, 0.0, 0.0, v] for x, v in zip(xs, vs, strict=True)])
    U = np.zeros((len(xs), T, 2))
    U[:, :, 1] = np.asarray(accel, dtype=float)[:, None]
    X, U = rollout_applied(x0, U, p)
    return p, x0, X, U


def _short(X, inline, execute, room, p):
    from lmmcodrive.plan.cooperative import _stopping_shortfall, _travelled

    way, f, lead = _travelled(X, execute), inline[:, 0].astype(int), inline[:, 1].astype(int)
    v = X[:, execute, 3]
    return _stopping_shortfall(inline[:, 2], way[f], v[f], way[lead], v[lead], -p.accel_min, room)


def test_a_follower_is_capped_to_keep_its_stopping_room_and_no_more():
    from lmmcodrive.plan.cooperative import keep_stopping_room

    # the follower accelerates 20 m behind a leader braking hard: at the next round it could not stop behind it
    p, x0, X, U = _line([0.0, 20.0], [10.0, 8.0], [1.0, -4.0])
    inline = np.array([[0.0, 1.0, 20.0]])
    assert _short(X, inline, 10, 6.11, p)[0] > 0.5
    Xc, Uc, capped = keep_stopping_room(x0, X, U, inline, p, 10, 6.11)
    assert capped == 1 and _short(Xc, inline, 10, 6.11, p)[0] <= 1e-6
    assert np.array_equal(Xc[1], X[1]) and np.array_equal(Uc[:, :, 0], U[:, :, 0])  # the leader and steering kept
    assert Uc[0, :, 1].max() < 1.0 and Uc[0, :, 1].min() > p.accel_min  # capped, not made to brake at full force
    assert _short(Xc, inline, 10, 6.11, p)[0] > -0.2  # the largest cap that holds (to the grid's refinement)
    # with room to spare nothing changes
    p, x0, X, U = _line([0.0, 40.0], [10.0, 10.0], [0.0, 0.0])
    Xs, Us, capped = keep_stopping_room(x0, X, U, np.array([[0.0, 1.0, 40.0]]), p, 10, 6.11)
    assert capped == 0 and Xs is X and Us is U


def test_a_capped_car_gets_its_own_follower_capped_and_where_no_cap_is_enough_a_car_brakes_at_full_force():
    from lmmcodrive.plan.cooperative import keep_stopping_room

    # car 1 accelerates towards a standing car 2 20 m ahead; car 0 follows car 1 at 8 m, as fast and as keen
    p, x0, X, U = _line([-8.0, 0.0, 20.0], [10.0, 10.0, 0.0], [2.0, 2.0, 0.0])
    inline = np.array([[0.0, 1.0, 8.0], [1.0, 2.0, 20.0]])
    assert _short(X, inline, 10, 6.11, p)[0] <= 0.0 < _short(X, inline, 10, 6.11, p)[1]  # car 0 fine, as planned
    Xc, _, capped = keep_stopping_room(x0, X, U, inline, p, 10, 6.11)
    assert capped == 2 and np.all(_short(Xc, inline, 10, 6.11, p) <= 1e-6)  # car 0 held to what car 1 now does
    # car 1 8 m behind the standing car at 10 m/s: short already, no cap is enough; it brakes at full force
    p, x0, X, U = _line([-20.0, 0.0, 8.0], [10.0, 10.0, 0.0], [0.0, 0.0, 0.0])
    Xb, Ub, capped = keep_stopping_room(x0, X, U, np.array([[1.0, 2.0, 8.0]]), p, 10, 6.11)
    assert capped == 1 and Ub[1, 0, 1] == p.accel_min and np.all(Xb[1, 1:, 3] < X[1, 1:, 3])


def test_planner_stopping_room_caps_a_follower_planned_alone_that_would_be_left_short():
    # a car at 10 m/s planned alone (no one-way coupling), 22 m behind a car standing in its lane
    x0, U0, ref = scenario([(0, 0), (22, 0)], [(1, 0)] * 2, [10, 0], v_ref=[10.0, 0.0])
    problem = PlanningProblem(x0, U0, ref, groups=(np.array([0]), np.array([1])), inline=np.array([[0.0, 1.0, 22.0]]))
    short = {}
    for on in (False, True):
        c = _config(name="admm", stopping_room=on)
        planner = make_planner(c.planner, c.vehicle)
        res = planner.plan(problem)
        X = res.X
        way = np.linalg.norm(np.diff(X[0, :11, :2], axis=0), axis=1).sum()
        short[on] = planner.stopping_room + X[0, 10, 3] ** 2 / (2.0 * -c.vehicle.accel_min) - (22.0 - way)
        assert ("stopping_room_capped" in res.info) is on
    assert short[False] > 0.5 and short[True] <= 1e-6  # planned alone it keeps its speed; capped, it can stop


def test_planner_stopping_room_leaves_a_joint_groups_plan_as_it_is():
    x0, U0, ref = scenario([(0, 0), (22, 0)], [(1, 0)] * 2, [10, 0], v_ref=[10.0, 0.0])
    problem = PlanningProblem(x0, U0, ref, groups=(np.array([0, 1]),), inline=np.array([[0.0, 1.0, 22.0]]))
    plans = {}
    for on in (False, True):
        c = _config(name="admm", stopping_room=on)
        res = make_planner(c.planner, c.vehicle).plan(problem)
        plans[on] = res.X
        assert res.info.get("stopping_room_capped", 0) == 0
    assert np.array_equal(plans[False], plans[True])  # the pair was planned together: its partner counts on it


def test_planner_stopping_room_joint_caps_a_joint_groups_follower_and_plans_its_partner_again():
    # car 0 at 10 m/s, 22 m behind car 1 standing in its lane (another group); car 2 follows car 0 12 m behind,
    # as fast, jointly with it: capped alone, car 0 would leave car 2 planned as if it drove on
    x0, U0, ref = scenario([(0, 0), (22, 0), (-12, 0)], [(1, 0)] * 3, [10, 0, 10], v_ref=[10.0, 0.0, 10.0])
    inline = np.array([[0.0, 1.0, 22.0], [2.0, 0.0, 12.0]])
    problem = PlanningProblem(x0, U0, ref, groups=(np.array([0, 2]), np.array([1])), inline=inline)
    runs = {}
    for on in (False, True):
        c = _config(name="admm", stopping_room_joint=on)
        planner = make_planner(c.planner, c.vehicle)
        res = planner.plan(problem)
        way = np.linalg.norm(np.diff(res.X[:, :11, :2], axis=1), axis=-1).sum(axis=1)
        brake = -c.vehicle.accel_min
        short = planner.stopping_room + res.X[0, 10, 3] ** 2 / (2.0 * brake) - (22.0 - way[0])
        runs[on] = (res, short)
    (plain, short_plain), (joint, short_joint) = runs[False], runs[True]
    assert short_plain > 0.5 and short_joint <= 1e-6  # in its group it kept its speed; now it can stop
    assert joint.info["stopping_room_joint"] == 1  # and its partner was planned again, behind the capped car
    assert not np.array_equal(joint.U[2], plain.U[2]) and joint.X[2, 10, 3] < plain.X[2, 10, 3]
    assert not footprints_touch(joint.X, np.ones(3), _config().vehicle)
    # off (the default), the joint group keeps its plan, as planner.stopping_room alone does
    assert "stopping_room_joint" not in plain.info
    # a follower slower than planner.stopping_room_joint_speed keeps its group's plan as well
    c = _config(name="admm", stopping_room_joint=True, stopping_room_joint_speed=12.0)
    slow = make_planner(c.planner, c.vehicle).plan(problem)
    assert np.array_equal(slow.X, plain.X) and slow.info["stopping_room_capped"] == 0
