"""Junction gating: first come, first served through a junction; same-lane followers go; committed cars go."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.sim.junctions import Crossing, GateRule, JunctionGate, arrival_time, held_speeds, next_crossing


def _line(a, b, n=12):
    return np.linspace(a, b, n)


def _crossing(car, path, ahead, junction=7):
    return Crossing(car, junction, 0, len(path), ahead, np.asarray(path, float))


EAST = _line((-6.0, -1.75), (6.0, -1.75))  # west to east through the junction
NORTH = _line((1.75, -6.0), (1.75, 6.0))  # south to north: crosses EAST
WEST = _line((6.0, 1.75), (-6.0, 1.75))  # east to west, in the other lane: no conflict with EAST


def test_crossing_paths_first_come_first_served():
    gate = JunctionGate(GateRule())
    speed = np.zeros(3)
    # car 0 arrives first, car 1 a round later on a crossing path
    assert gate.decide(0.0, [_crossing(0, EAST, 10.0)], speed, np.zeros((0, 2))) == {}
    holds = gate.decide(1.0, [_crossing(0, EAST, 6.0), _crossing(1, NORTH, 9.0)], speed, np.zeros((0, 2)))
    assert holds == {1: 9.0 - GateRule().hold_back}
    # once car 0 has left the junction, car 1 goes
    assert gate.decide(5.0, [_crossing(1, NORTH, 7.0)], speed, np.zeros((0, 2))) == {}


def test_a_car_inside_goes_first_and_parallel_paths_do_not_conflict():
    gate = JunctionGate(GateRule())
    speed = np.zeros(3)
    gate.decide(0.0, [_crossing(1, NORTH, 10.0), _crossing(2, WEST, 10.0)], speed, np.zeros((0, 2)))
    holds = gate.decide(
        1.0, [_crossing(0, EAST, 0.0), _crossing(1, NORTH, 8.0), _crossing(2, WEST, 8.0)], speed, np.zeros((0, 2))
    )
    assert holds == {1: 8.0 - GateRule().hold_back}  # car 0 is inside; car 2's lane never meets car 0's


def test_followers_from_the_same_lane_and_committed_cars_are_not_held():
    gate = JunctionGate(GateRule())
    gate.decide(0.0, [_crossing(0, EAST, 3.0)], np.zeros(3), np.zeros((0, 2)))
    follower = _crossing(1, EAST, 10.0)
    assert gate.decide(1.0, [_crossing(0, EAST, 2.0), follower], np.zeros(3), np.zeros((0, 2))) == {}
    # a crossing car too fast to stop before the entry (10 m/s, 6 m to go at 3 m/s^2) is let through
    fast = np.array([0.0, 0.0, 10.0])
    assert gate.decide(2.0, [_crossing(0, EAST, 1.0), _crossing(2, NORTH, 6.0)], fast, np.zeros((0, 2))) == {}


def test_with_pass_behind_a_car_that_gets_to_the_conflict_after_the_other_has_left_it_goes():
    """Car 0 crosses at 8 m/s: its rear leaves the last point within 3 m of NORTH 11.0 m on (1.38 s, 2.88 s with
    the margin). Car 1, at 8 m/s 40 m before the entry, could have its front at NORTH's first point within 3 m of
    EAST (2.2 m into the junction) after 3.4 s at the soonest: it goes; 30 m before (2.6 s) it waits, as it does
    without the rule, and so it does behind a car that crosses at 1 m/s."""
    moving = np.array([8.0, 8.0])
    inside = _crossing(0, EAST, 0.0)
    for pass_behind, far_holds in ((False, {1: 38.0}), (True, {})):
        gate = JunctionGate(GateRule(pass_behind=pass_behind))
        assert gate.decide(0.0, [inside, _crossing(1, NORTH, 40.0)], moving, np.zeros((0, 2))) == far_holds
    gate = JunctionGate(GateRule(pass_behind=True))
    assert gate.decide(0.0, [inside, _crossing(1, NORTH, 30.0)], moving, np.zeros((0, 2))) == {1: 28.0}
    slow = np.array([1.0, 8.0])
    gate = JunctionGate(GateRule(pass_behind=True))
    assert gate.decide(0.0, [inside, _crossing(1, NORTH, 40.0)], slow, np.zeros((0, 2))) == {1: 38.0}
    # paths that never come within 3 m conflict with nothing, whatever the rule
    gate = JunctionGate(GateRule(pass_behind=True))
    assert gate.decide(0.0, [inside, _crossing(1, WEST, 5.0)], slow, np.zeros((0, 2))) == {}


def test_arrival_time_accelerates_then_cruises():
    assert arrival_time(0.0, 5.0, 3.0, 12.0) == 0.0
    assert arrival_time(6.0, 0.0, 3.0, 12.0) == pytest.approx(2.0)  # 6 = 3 t^2 / 2
    # 8 -> 12 m/s over 13.33 m in 1.33 s, then 10 m at 12 m/s
    assert arrival_time(80.0 / 6.0 + 10.0, 8.0, 3.0, 12.0) == pytest.approx(4.0 / 3.0 + 10.0 / 12.0)
    assert arrival_time(24.0, 15.0, 3.0, 12.0) == pytest.approx(2.0)  # faster than the top: the top speed


def test_a_car_whose_exit_is_blocked_waits():
    gate = JunctionGate(GateRule())
    standing = np.array([[9.0, -1.75]])  # a car stands 3 m past the exit of EAST
    assert gate.decide(0.0, [_crossing(0, EAST, 10.0)], np.zeros(1), standing) == {0: 8.0}
    # with the path past the exit: a car on it blocks; one as close beside it (waiting at the junction's other
    # entry, in the other lane) does not, nor does the car itself
    past = np.column_stack((np.arange(6.0, 15.0), np.full(9, -1.75)))
    crossing = Crossing(0, 7, 0, len(EAST), 10.0, EAST, past)
    gate = JunctionGate(GateRule())
    assert gate.decide(0.0, [crossing], np.zeros(3), standing, np.array([1])) == {0: 8.0}
    beside = np.array([[9.0, 1.75], [9.0, -1.75]])
    assert JunctionGate(GateRule()).decide(0.0, [crossing], np.zeros(3), beside, np.array([1, 0])) == {}


def test_a_standing_car_whose_body_is_on_the_path_through_the_junction_holds_a_car_that_can_still_stop():
    """Town02, 30 CAVs, DF episode 7: a car stood at its entry with its nose turned into the junction, in the lane
    an oncoming left-turner had to leave by; the turner was granted (nothing granted crossed its path, and no car
    stood past its exit), stopped inside facing that nose, and 30 cars knotted behind the two for 376 s."""
    footprint = (4.8, 2.0)
    past = np.column_stack((np.full(9, 1.75), np.arange(6.0, 15.0)))  # the way on past the exit, northwards
    crossing = Crossing(0, 7, 0, len(NORTH), 10.0, NORTH, past)
    speed = np.zeros(3)
    across = np.array([[0.5, 0.0, 0.3]])  # car 1 stands in the junction, its body over NORTH (x = 1.75)
    gate = JunctionGate(GateRule(), footprint=footprint)
    assert gate.decide(0.0, [crossing], speed, across[:, :2], np.array([1]), across[:, 2]) == {0: 8.0}
    beside = np.array([[-1.5, 0.0, np.pi / 2]])  # heading north 3.25 m to the west: 1.25 m clear of the path
    gate = JunctionGate(GateRule(), footprint=footprint)
    assert gate.decide(0.0, [crossing], speed, beside[:, :2], np.array([1]), beside[:, 2]) == {}
    # the car itself, a car that can no longer stop (10 m/s, 4 m before its entry), and a gate that knows no
    # footprint (bodies not counted) go
    assert (
        JunctionGate(GateRule(), footprint=footprint).decide(
            0.0, [crossing], speed, np.array([[1.75, -4.0]]), np.array([0]), np.array([np.pi / 2])
        )
        == {}
    )
    fast = np.array([10.0, 0.0, 0.0])
    gate = JunctionGate(GateRule(), footprint=footprint)
    near = Crossing(0, 7, 0, len(NORTH), 4.0, NORTH, past)
    assert gate.decide(0.0, [near], fast, across[:, :2], np.array([1]), across[:, 2]) == {}
    assert JunctionGate(GateRule()).decide(0.0, [crossing], speed, across[:, :2], np.array([1]), across[:, 2]) == {}


def test_the_path_obstruction_kernel_measures_from_the_rotated_box():
    from lmmcodrive.sim.junctions import _path_obstructed

    path = _line((0.0, -10.0), (0.0, 10.0), 41)  # northwards along x = 0
    for yaw in (0.0, 0.4, np.pi / 2, 2.0):
        c, s = np.cos(yaw), np.sin(yaw)
        half = 0.5 * abs(4.8 * c) + 0.5 * abs(2.0 * s)  # the box's half extent across the path (east-west)
        for gap, hit in ((0.9, True), (1.1, False)):
            box = np.array([[half + gap, 0.0, yaw]])
            assert _path_obstructed(path, box, 4.8, 2.0, 1.0) == hit, (yaw, gap)


def test_next_crossing_and_held_speeds():
    s = np.arange(40.0)
    xy = np.column_stack((s, np.zeros(40)))
    junction = np.full(40, -1)
    junction[20:28] = 3
    c = next_crossing(0, xy, s, junction, 5, look=20.0)
    assert (c.junction, c.enter, c.leave, c.ahead) == (3, 20, 28, 15.0) and len(c.path) == 8
    assert next_crossing(0, xy, s, junction, 5, look=10.0) is None
    inside = next_crossing(0, xy, s, junction, 24, look=20.0)
    assert (inside.enter, inside.ahead) == (20, 0.0)
    v = held_speeds(np.full(40, 10.0), s, 5, 13.0, 3.0)
    assert v[18] == 0.0 and v[30] == 0.0 and np.all(np.diff(v[5:19]) <= 0) and v[5] == np.sqrt(2 * 3.0 * 13.0)


def test_the_room_past_an_exit_holds_the_cars_granted_before_with_the_same_exit():
    """Two cars leave by one exit where a car stands 14 m past it: the first goes (8 m of room are there), the
    second is held, as the first will take that room; without ``share_exit`` both go."""
    past = np.column_stack((np.arange(6.0, 38.0), np.full(32, -1.75)))
    standing = np.array([[20.0, -1.75]])
    first = Crossing(0, 7, 0, len(EAST), 4.0, EAST, past)
    second = Crossing(1, 7, 0, len(EAST), 12.0, EAST, past)
    speed = np.zeros(3)
    assert JunctionGate(GateRule()).decide(0.0, [first, second], speed, standing, np.array([2])) == {1: 10.0}
    alone = GateRule(share_exit=False)
    assert JunctionGate(alone).decide(0.0, [first, second], speed, standing, np.array([2])) == {}


def _next_crossing_numpy(xy, s, junction, progress, look, exit_room):
    """The array search ``next_crossing`` ran before its compiled one: (junction, enter, leave, ahead, path, exit)."""
    first = progress
    if junction[progress] >= 0:
        j = int(junction[progress])
        enter = progress
        while enter > 0 and junction[enter - 1] == j:
            enter -= 1
        first = max(enter, progress - 2)
    else:
        ahead = np.flatnonzero((junction[progress:] >= 0) & (s[progress:] - s[progress] <= look))
        if not len(ahead):
            return None
        enter = first = progress + int(ahead[0])
        j = int(junction[enter])
    leave = enter
    while leave < len(junction) and junction[leave] == j:
        leave += 1
    past = (s >= s[leave - 1]) & (s <= s[leave - 1] + exit_room)
    return j, enter, leave, max(0.0, float(s[enter] - s[progress])), xy[first:leave], xy[past]


def test_next_crossing_is_the_array_search_on_random_routes():
    rng = np.random.default_rng(3)
    for _ in range(400):
        n = int(rng.integers(2, 120))
        s = np.concatenate([[0.0], np.cumsum(rng.choice([0.0, 0.5, 1.0, 1.3], n - 1))])  # repeated s too
        xy = rng.normal(size=(n, 2))
        junction = np.where(rng.random(n) < 0.3, rng.integers(0, 3, n), -1)
        progress, look, room = int(rng.integers(0, n)), float(rng.uniform(0, 30)), float(rng.uniform(0, 10))
        got, want = (
            next_crossing(7, xy, s, junction, progress, look, room),
            _next_crossing_numpy(xy, s, junction, progress, look, room),
        )
        if want is None:
            assert got is None
            continue
        assert (got.car, got.junction, got.enter, got.leave, got.ahead) == (7, *want[:4])
        assert np.array_equal(got.path, want[4]) and np.array_equal(got.exit_path, want[5])


@pytest.mark.parametrize("junction_pass, junction_close", [(False, None), (True, None), (False, 0.4)])
def test_four_cars_crossing_one_junction_all_get_through(town, junction_pass, junction_close):
    """Four cars reach a four-way junction of the built-in town at the same time, each going straight across (every
    path crosses two others): with the gate they go one after another (paths that do not cross together), none
    collides, none is held for good, and no knot forms; with ``fleet.junction_pass`` or ``fleet.junction_close``
    too."""
    from lmmcodrive.config import WorldConfig
    from lmmcodrive.experiment.groupings import make_grouping
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.plan.planner import make_planner
    from lmmcodrive.sim.world import World
    from tests.support import four_way_approaches, small_config

    config = small_config(fleet={"vehicles": 4, "junction_pass": junction_pass, "junction_close": junction_close})
    scenario = build_scenario(config)
    world = World(
        scenario.network, scenario.router, WorldConfig.of(config), [], np.random.default_rng(0), scenario.points
    )
    trips = four_way_approaches(scenario.network)
    for i, (start, goal) in enumerate(trips):
        world.x[i] = [start.x, start.y, start.yaw, 6.0]
        world._set_route(i, goal, 8.0)
    assert world.gate.rule.close == junction_close
    planner = make_planner(config.planner, config.vehicle)
    grouping = make_grouping("manhattan", config.vehicle.dt, config.planner.horizon, config.planner.grouping_margin)
    goals = np.array([[g.x, g.y] for _, g in trips])
    held, closest = set(), np.full(4, np.inf)
    for _ in range(30):
        problem = world.planning_problem()
        held |= set(world.holds)
        groups = grouping.partition(world.grouping_snapshot()).groups
        world.execute(planner.plan(type(problem)(problem.x0, problem.U0, problem.ref, groups)))
        closest = np.minimum(closest, np.linalg.norm(world.x[:4, :2] - goals, axis=1))
    assert held  # someone had to wait
    assert world.collisions.events == []
    assert (closest < config.schedule.pickup_radius).all(), closest  # every car got across
    assert world.deadlocks.summary(world.time)["deadlocks"] == 0


def test_the_world_applies_a_hold_the_car_stops_before_the_entry_and_waits(town):
    """Two cars reach a four-way junction of the built-in town on crossing paths, one ahead of the other: the
    gate holds the second, its target speeds fall to 0 ``hold_back`` metres before the junction's entry, and it
    stands there until the first has crossed; then it goes."""
    from lmmcodrive.config import WorldConfig
    from lmmcodrive.experiment.groupings import make_grouping
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.geometry import wrap_to_pi
    from lmmcodrive.plan.coupling import CouplingRule, couple
    from lmmcodrive.plan.planner import make_planner
    from lmmcodrive.sim.world import World
    from tests.support import four_way_approaches, small_config

    config = small_config(fleet={"vehicles": 2})
    scenario = build_scenario(config)
    trips = four_way_approaches(scenario.network)
    first = trips[0]
    second = next(t for t in trips[1:] if abs(abs(float(wrap_to_pi(t[0].yaw - first[0].yaw))) - np.pi / 2) < 0.3)
    world = World(
        scenario.network, scenario.router, WorldConfig.of(config), [], np.random.default_rng(0), scenario.points
    )
    # the first 8 m before the junction, crossing it at 3 m/s; the second 20 m before it at 7 m/s
    for i, ((start, goal), speed, ahead) in enumerate(zip((first, second), (3.0, 7.0), (12.0, 0.0), strict=True)):
        heading = np.array([np.cos(start.yaw), np.sin(start.yaw)])
        world.x[i] = [*(np.array([start.x, start.y]) + ahead * heading), start.yaw, speed]
        world._set_route(i, goal, 3.0 if i == 0 else 8.0)
    planner = make_planner(config.planner, config.vehicle)
    grouping = make_grouping("manhattan", config.vehicle.dt, config.planner.horizon, config.planner.grouping_margin)
    rule = CouplingRule.of(config.planner, config.vehicle)
    route, back = world.routes[1], config.planner.window_back
    entry = float(route.s[np.flatnonzero(world.junction_of[1] >= 0)[0]])
    held, waited, crossed = 0, 0, False
    for _ in range(25):
        problem = world.planning_problem()
        progress = int(world.progress[1])
        if 1 in world.holds:
            held += 1
            stop = float(route.s[progress]) + world.holds[1]
            window = np.clip(progress - back + np.arange(problem.ref.v.shape[1]), 0, len(route.s) - 1)
            assert stop <= entry - GateRule().hold_back + 1e-9
            assert np.all(problem.ref.v[1][route.s[window] >= stop - 1e-9] == 0.0)  # target speed 0 from there
        first_inside = world.junction_of[0][int(world.progress[0])] >= 0
        problem, _ = couple(problem, grouping.partition(world.grouping_snapshot()).groups, rule)
        world.execute(planner.plan(problem))
        here = float(route.s[int(world.progress[1])])
        if first_inside and 1 in world.holds:
            assert here <= entry  # the held car stands outside while the first is inside
            waited += abs(world.x[1, 3]) < 0.5
        crossed |= here > entry + 10.0
    assert held >= 2 and waited >= 1 and crossed and world.collisions.events == []


def test_the_compiled_path_test_is_the_numpy_one():
    """``_conflict``'s compiled test against the numpy distances it replaced, on 20,000 random pairs of paths."""
    from lmmcodrive.sim.junctions import _paths_conflict

    def numpy_conflict(a, b, conflict):
        d = np.linalg.norm(a[:, None] - b[None], axis=-1)
        if d[0].min() < 1.0 or d[:, 0].min() < 1.0:
            return False
        return bool(d.min() < conflict)

    rng = np.random.default_rng(0)
    answers = []
    for _ in range(20_000):
        a = np.cumsum(rng.normal(0.0, 1.0, (rng.integers(1, 30), 2)), axis=0) + rng.normal(0.0, 8.0, 2)
        b = np.cumsum(rng.normal(0.0, 1.0, (rng.integers(1, 30), 2)), axis=0)
        want = numpy_conflict(a, b, 3.0)
        assert _paths_conflict(a, b, 3.0) == want
        answers.append(want)
    assert 0 < sum(answers) < len(answers)


def test_the_compiled_exit_test_is_the_numpy_one():
    """``_exit_blocked``'s compiled distance test against the numpy expression it replaced, on random points and
    paths, distances at the threshold included."""
    from lmmcodrive.sim.junctions import _any_within

    rng = np.random.default_rng(1)
    answers = []
    for _ in range(20_000):
        points = rng.normal(0.0, 6.0, (rng.integers(0, 12), 2))
        path = np.cumsum(rng.normal(0.0, 1.0, (rng.integers(1, 20), 2)), axis=0)
        reach = float(rng.choice([1.5, 8.0]))
        if len(points) and rng.random() < 0.2:  # a point exactly ``reach`` from a path point: not within
            points[0] = path[0] + [reach, 0.0]
        dist = np.linalg.norm(points[:, None] - path[None], axis=-1)
        want = bool(len(points)) and bool((dist.min(axis=1) < reach).any())
        assert _any_within(points, path, reach) == want
        answers.append(want)
    assert 0 < sum(answers) < len(answers)


def test_a_car_standing_on_another_level_does_not_block():
    """A car standing on a bridge over the junction (or on the road under a junction on a bridge) is in the way
    in x, y only."""
    past = np.column_stack((np.full(9, 1.75), np.arange(6.0, 15.0)))
    crossing = Crossing(0, 7, 0, len(NORTH), 10.0, NORTH, past)
    standing = np.array([[0.5, 0.0], [1.75, 9.0]])  # across the path, and past the exit on it
    for height, holds in ((np.array([0.0, 0.0, 0.0]), {0: 8.0}), (np.array([0.0, 11.0, 11.0]), {})):
        gate = JunctionGate(GateRule(), footprint=(4.8, 2.0))
        ids, yaw = np.array([1, 2]), np.array([0.3, np.pi / 2])
        assert gate.decide(0.0, [crossing], np.zeros(3), standing, ids, yaw, height) == holds


# A T-junction on Town02 (30 CAVs, the full scenario's DF episode 1 with fleet.junction_pass and planner.safe_stop,
# 274 s): a right turn from the west arm into the south arm and a left turn out of the south arm into the west
# arm's other lane, the cars' paths as the gate had them (rounded to 0.1 m). The rear axles' paths stay 3.8 m
# apart; the gate let both cars in, they stood nose to side inside and 30 cars stood in the knot for 322 s.
RIGHT_TURN = np.array(
    [[0.0, 0.0], [1.0, -0.1], [1.9, -0.2], [2.9, -0.5], [3.8, -1.0], [4.5, -1.6], [5.1, -2.4], [5.6, -3.3],
     [5.9, -4.2], [6.0, -5.2], [6.1, -6.2], [6.1, -7.2]]
)  # fmt: skip
LEFT_TURN = np.array(
    [[10.1, -6.9], [10.0, -5.9], [9.9, -4.9], [9.8, -3.9], [9.5, -2.9], [9.2, -2.0], [8.7, -1.1], [8.2, -0.2],
     [7.6, 0.6], [7.0, 1.3], [6.2, 2.0], [5.4, 2.6], [4.5, 3.0], [3.6, 3.4], [2.7, 3.7], [1.7, 3.9], [0.7, 3.9],
     [-0.3, 3.9]]
)  # fmt: skip


def test_paths_that_bring_two_cars_closer_than_adjacent_lanes_conflict():
    """The rear axles' paths of the two turns stay 3.8 m apart (more than ``conflict``), but cars on them would
    come closer than two cars in adjacent 3.5-m lanes by the planner's collision value: with ``close`` they
    conflict; two straight lanes 3.5 m apart, either way, do not."""
    from lmmcodrive.sim.junctions import _paths_conflict

    rule = GateRule(close=0.4)  # fleet.junction_close: 0.4
    assert GateRule().close is None and rule.conflict < 3.8
    assert not _paths_conflict(RIGHT_TURN, LEFT_TURN, rule.conflict)
    assert _paths_conflict(RIGHT_TURN, LEFT_TURN, rule.conflict, rule.close)
    assert not _paths_conflict(EAST, WEST, rule.conflict, rule.close)
    assert not _paths_conflict(EAST, EAST + np.array([0.0, 3.5]), rule.conflict, rule.close)
    gate = JunctionGate(rule)
    gate.decide(0.0, [_crossing(0, LEFT_TURN, 8.0)], np.zeros(2), np.zeros((0, 2)))
    holds = gate.decide(
        1.0, [_crossing(0, LEFT_TURN, 6.0), _crossing(1, RIGHT_TURN, 12.0)], np.zeros(2), np.zeros((0, 2))
    )
    assert holds == {1: 12.0 - rule.hold_back}
    assert (
        JunctionGate(GateRule()).decide(
            1.0, [_crossing(0, LEFT_TURN, 6.0), _crossing(1, RIGHT_TURN, 12.0)], np.zeros(2), np.zeros((0, 2))
        )
        == {}
    )


def test_the_gate_measures_closeness_as_the_planner_does():
    """``_too_close``, the gate's test of two cars on two paths, is ``plan.collision.ellipse_value``'s smaller
    circle below the threshold in either order, on random poses."""
    from lmmcodrive.plan.collision import ellipse_value
    from lmmcodrive.sim.junctions import _too_close

    rng = np.random.default_rng(3)
    a = np.column_stack((rng.normal(0.0, 4.0, (500, 2)), rng.uniform(-np.pi, np.pi, 500), np.zeros(500)))
    b = np.column_stack((rng.normal(0.0, 4.0, (500, 2)), rng.uniform(-np.pi, np.pi, 500), np.zeros(500)))
    value = np.minimum(ellipse_value(a, b).min(axis=1), ellipse_value(b, a).min(axis=1))
    for close in (0.0, 0.4):
        want = value < close
        got = np.array([_too_close(a[k], b[k], close, np.empty(2), np.empty((2, 4))) for k in range(500)])
        assert np.array_equal(got, want)
        assert want.any() and not want.all()
