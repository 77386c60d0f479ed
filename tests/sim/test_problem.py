"""The round's planning problem (``sim.problem``): holds end a car's reference window and give it a stop line."""

from __future__ import annotations

import numpy as np

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.maps.network import LanePoint
from lmmcodrive.plan.collision import EllipseModel, stand_off
from lmmcodrive.routing import DEFAULT_CORRIDOR, Route
from lmmcodrive.sim.junctions import GateRule
from lmmcodrive.sim.problem import PlanView, build_problem, stop_pose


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
