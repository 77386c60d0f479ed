"""The round's planning problem (``sim.problem``): holds end a car's reference window and give it a stop line; a
car outside its room gets room to drive back into it."""

from __future__ import annotations

import dataclasses

import numpy as np

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.maps.network import LanePoint
from lmmcodrive.plan.collision import EllipseModel, stand_off
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.routing import DEFAULT_CORRIDOR, Route
from lmmcodrive.sim.junctions import GateRule
from lmmcodrive.sim.problem import START_ROOM_TURN, PlanView, build_problem, stop_pose


def _straight(n: int = 80) -> Route:
    s = np.arange(float(n))
    xy = np.column_stack((s, np.full(n, 2.0)))
    ends = LanePoint(0, 0.0, 0.0, 2.0, 0.0), LanePoint(0, s[-1], s[-1], 2.0, 0.0)
    corridor = np.broadcast_to(np.asarray(DEFAULT_CORRIDOR), (n, 2)).copy()
    return Route(xy, np.zeros(n), np.zeros(n), s, (0,), *ends, corridor)


def _view(holds: dict) -> PlanView:
    c = ExperimentConfig()
    route = _straight()
    x = np.array([[10.0, 2.0, 0.0, 5.0], [40.0, 2.0, 0.0, 5.0]])
    return PlanView(
        np.array([0, 1]),
        x,
        np.zeros((2, c.planner.horizon, 2)),
        [route, route],
        [np.full(80, 8.0), np.full(80, 8.0)],
        np.array([10, 40]),
        np.zeros(2, dtype=bool),
        holds,
    )


def test_a_hold_ends_the_window_and_places_a_standing_car_beyond_it():
    c = ExperimentConfig()
    problem = build_problem(_view({0: 6.0}), c.planner, c.vehicle, GateRule())
    gap = stand_off(EllipseModel(eps=c.planner.collision_margin))
    assert problem.stops.shape == (1, 4) and problem.stops[0, 0] == 0
    assert np.allclose(problem.stops[0, 1:], [16.0 + gap, 2.0, 0.0])
    back = c.planner.window_back
    ahead = problem.ref.xy[0, back + 6 :]  # the window's points from the hold point on: the hold point, repeated
    assert np.allclose(ahead, [16.0, 2.0]) and np.all(problem.ref.v[0, back + 6 :] == 0.0)
    assert np.all(np.diff(problem.ref.xy[1, :, 0]) == 1.0)  # the car without a hold keeps its whole window
    assert build_problem(_view({}), c.planner, c.vehicle, GateRule()).stops.shape == (0, 4)


def test_a_stop_pose_past_the_route_end_goes_straight_on():
    route = _straight(20)
    assert np.allclose(stop_pose(route, 15, 2.0, 6.0), (23.0, 2.0, 0.0))


def _off_view(lateral: float, heading: float, speed: float = 0.0) -> PlanView:
    """A car ``lateral`` metres beside its path at ``heading``, and a car standing 30 m ahead of it."""
    c = ExperimentConfig()
    route = _straight()
    x = np.array([[10.0, 2.0 + lateral, heading, speed], [40.0, 2.0, 0.0, 0.0]])
    return PlanView(
        np.array([0, 1]), x, np.zeros((2, c.planner.horizon, 2)), [route, route], [np.full(80, 8.0)] * 2,
        np.array([10, 40]), np.zeros(2, dtype=bool), {},
    )  # fmt: skip


def test_a_car_outside_its_room_heading_out_gets_room_to_turn_back_and_drives_off():
    c = ExperimentConfig()
    lane = build_problem(_off_view(0.0, 0.0), c.planner, c.vehicle, GateRule()).ref.room[0]
    inside = build_problem(_off_view(-0.5, 0.0), c.planner, c.vehicle, GateRule()).ref.room[0]
    assert np.array_equal(inside, lane)  # inside its room and parallel to its path: the lane's room
    problem = build_problem(_off_view(-1.1, -0.27), c.planner, c.vehicle, GateRule())
    room, back = problem.ref.room[0], c.planner.window_back
    kappa = START_ROOM_TURN * np.tan(c.vehicle.steer_max) / c.vehicle.wheelbase
    assert room[back, 0] <= -(1.1 + 0.27**2 / (2 * kappa)) + 1e-9  # where it stands, and its way out and back
    assert np.array_equal(room[-1], lane[-1]) and np.array_equal(room[:, 1], lane[:, 1])  # the lane's further on
    assert np.all(np.diff(room[back:, 0]) >= -1e-12)  # narrowing back along the return arc
    left = build_problem(_off_view(1.1, 0.27), c.planner, c.vehicle, GateRule()).ref.room[0]
    assert np.allclose(left[:, 1], -room[:, 0]) and np.array_equal(left[:, 0], lane[:, 0])
    moving = build_problem(_off_view(-1.1, -0.27, 2.0), c.planner, c.vehicle, GateRule()).ref.room[0]
    assert np.array_equal(moving, lane)  # a moving car steers back on its own (sim.problem.START_ROOM_SPEED)
    boxed = _off_view(-1.1, -0.27)
    boxed.x[1] = [16.0, 1.0, 0.0, 0.0]  # a car standing on its way, 6 m ahead
    assert np.array_equal(build_problem(boxed, c.planner, c.vehicle, GateRule()).ref.room[0], lane)
    beside = _off_view(-1.1, -0.27)
    beside.x[1] = [10.5, 4.1, 0.0, 0.0]  # standing beside it, its box 0.1 m from the way back into the lane
    assert np.array_equal(build_problem(beside, c.planner, c.vehicle, GateRule()).ref.room[0], lane)
    counted = dataclasses.replace(c.planner, start_room_beside=True)  # planner.start_room_beside: not in its way
    assert np.array_equal(build_problem(beside, counted, c.vehicle, GateRule()).ref.room[0], room)
    assert np.array_equal(build_problem(boxed, counted, c.vehicle, GateRule()).ref.room[0], lane)
    # planned as the follower of the car ahead (ADMM with road rows): with the lane's room alone any move
    # forwards breaks its road rows further, and the plan barely moves
    problem = dataclasses.replace(
        problem, groups=(np.array([0]), np.array([1])), follow=np.array([[0, 1]]), levels=np.array([1, 0])
    )
    narrow = dataclasses.replace(problem, ref=dataclasses.replace(problem.ref, room=problem.ref.room.copy()))
    narrow.ref.room[0] = lane
    planner = make_planner(c.planner, c.vehicle)
    try:
        wide_v, narrow_v = planner.plan(problem).X[0, -1, 3], planner.plan(narrow).X[0, -1, 3]
    finally:
        planner.close()
    assert wide_v > 1.0 and narrow_v < 0.5 * wide_v
