"""Deadlock resolution: a four-car knot forms in a junction, and clears when one car backs off (``sim.backoff``)."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.sim.backoff import BackoffRule, Footprints, choose, room_behind

OFFSET, LENGTH, WIDTH = 1.2, 4.8, 2.0


def _pose_with_nose_at(nose: tuple[float, float], yaw: float) -> list[float]:
    """Rear-axle state of a stopped car whose front bumper's middle is at ``nose``."""
    return [nose[0] - 3.6 * np.cos(yaw), nose[1] - 3.6 * np.sin(yaw), yaw, 0.0]


def _pinwheel(gap: float = 1.5) -> np.ndarray:
    """Four stopped cars on the straight paths x = +-1.75 (north, south) and y = +-1.75 (west, east) of a junction,
    each with its nose ``gap`` metres short of the side of the next: none can move forwards."""
    edge = 0.75 - gap  # the next car's side is at 0.75 from the junction's centre line
    return np.array(
        [
            _pose_with_nose_at((1.75, edge), np.pi / 2),  # north, stopped by the west-going car's side
            _pose_with_nose_at((-edge, 1.75), np.pi),  # west, stopped by the south-going car
            _pose_with_nose_at((-1.75, -edge), -np.pi / 2),  # south, stopped by the east-going car
            _pose_with_nose_at((edge, -1.75), 0.0),  # east, stopped by the north-going car
        ]
    )


def _paths(x: np.ndarray, rule: BackoffRule) -> dict:
    d = np.arange(rule.step, rule.look + 1e-9, rule.step)
    return {
        i: (x[i, :2] + d[:, None] * np.array([np.cos(x[i, 2]), np.sin(x[i, 2])]), np.full(len(d), x[i, 2]))
        for i in range(len(x))
    }


def _boxes(x: np.ndarray) -> Footprints:
    centres = x[:, :2] + OFFSET * np.column_stack((np.cos(x[:, 2]), np.sin(x[:, 2])))
    return Footprints(centres, x[:, 2], LENGTH, WIDTH)


def test_a_car_of_a_pinwheel_with_room_behind_backs_off():
    rule = BackoffRule()
    x = _pinwheel()
    picked = choose([0, 1, 2, 3], x, _paths(x, rule), _boxes(x), OFFSET, rule, lambda xy: True)
    assert picked is not None
    car, distance = picked
    assert car == 3 and distance == rule.distance  # all alike: the later car yields, as far as allowed


def test_no_room_behind_or_off_the_road_means_no_back_off():
    rule = BackoffRule()
    x = _pinwheel()
    # a car queued 1 m behind each car of the knot: nobody can back off
    behind = np.array([[*(p[:2] - (LENGTH + 1.0) * np.array([np.cos(p[2]), np.sin(p[2])])), p[2], 0.0] for p in x])
    everyone = np.concatenate([x, behind])
    boxes = _boxes(everyone)
    assert room_behind(0, everyone[0, :3], boxes, OFFSET, rule, lambda xy: True) < rule.min_distance
    assert choose([0, 1, 2, 3], everyone, _paths(everyone, rule), boxes, OFFSET, rule, lambda xy: True) is None
    # and with the road ending 1 m behind every car, neither
    on_road = lambda xy: np.min(np.linalg.norm(x[:, :2] - xy, axis=1)) <= 1.0  # noqa: E731
    assert choose([0, 1, 2, 3], x, _paths(x, rule), _boxes(x), OFFSET, rule, on_road) is None


def test_a_car_queued_behind_a_car_in_the_way_backs_off_first():
    """Two cars nose to nose, each with a car standing 1 m behind it: neither can back off, so one of the cars
    behind does (making room for the next back-off)."""
    rule = BackoffRule()
    a = [0.0, 0.0, 0.0, 0.0]  # east, its nose at x = 3.6
    b = [*_pose_with_nose_at((5.1, 0.0), np.pi)[:2], np.pi, 0.0]  # west, nose 1.5 m from a's
    c = [-(LENGTH + 1.0), 0.0, 0.0, 0.0]  # behind a
    d = [b[0] + LENGTH + 1.0, 0.0, np.pi, 0.0]  # behind b
    x = np.array([a, b, c, d])
    paths, boxes = _paths(x, rule), _boxes(x)
    assert room_behind(0, x[0, :3], boxes, OFFSET, rule, lambda xy: True) < rule.min_distance + rule.clearance
    picked = choose([0, 1, 2, 3], x, paths, boxes, OFFSET, rule, lambda xy: True)
    assert picked == (3, rule.distance)  # a car behind (the later of the two alike), as far as allowed
    assert choose([0, 1], x[:2], _paths(x[:2], rule), _boxes(x[:2]), OFFSET, rule, lambda xy: True)[0] == 1


def test_cars_that_stand_in_nobodys_way_do_not_back_off():
    """Two cars stalled one behind the other (the one ahead stands for another reason): the one behind is
    blocked but in nobody's way; the one ahead is in its way but is not blocked: no back-off."""
    rule = BackoffRule()
    x = np.array([[0.0, 0.0, 0.0, 0.0], [-(LENGTH + 1.0), 0.0, 0.0, 0.0]])
    assert choose([0, 1], x, _paths(x, rule), _boxes(x), OFFSET, rule, lambda xy: True) is None


def _knot_world(backoff: bool):
    """Four cars in a pinwheel knot in a junction of the built-in town: each on its straight path across, stopped
    with its nose 2.5 m short of the path of the next car, which stands across it; the ADMM brings them to rest
    with every pair at the margin, a knot no car can leave forwards."""
    from lmmcodrive.config import WorldConfig
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.sim.world import World
    from tests.support import four_way_approaches, small_config

    config = small_config(fleet={"vehicles": 4, "backoff": backoff})
    scenario = build_scenario(config)
    world = World(
        scenario.network, scenario.router, WorldConfig.of(config), [], np.random.default_rng(0), scenario.points
    )
    trips = four_way_approaches(scenario.network, lane="inner")
    for i, (start, goal) in enumerate(trips):
        world.x[i] = [start.x, start.y, start.yaw, 0.0]
        world._set_route(i, goal, 8.0)
    routes = [world.routes[i] for i in range(4)]
    crossings = []
    for i in range(4):
        far = max(s for j in range(4) if j != i for s in _crossings(routes[i].xy, routes[j].xy))
        r = routes[i]
        s = far - (1.0 + 2.5) - 3.6  # the rear axle: nose 2.5 m short of the side of the car across its path
        yaw = np.interp(s, r.s, np.unwrap(r.yaw))
        world.x[i] = [np.interp(s, r.s, r.xy[:, 0]), np.interp(s, r.s, r.xy[:, 1]), yaw, 0.0]
        world.progress[i] = int(np.searchsorted(r.s, s))
        crossings.append(r.xy[int(np.searchsorted(r.s, far))])
    return config, world, np.array(crossings)


def _crossings(a: np.ndarray, b: np.ndarray) -> list[float]:
    """Arc lengths along polyline ``a`` where it crosses polyline ``b``."""
    sa = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(a, axis=0), axis=1))])
    out = []
    for k in range(len(a) - 1):
        p, r = a[k], a[k + 1] - a[k]
        q, s = b[:-1], b[1:] - b[:-1]
        den = r[0] * s[:, 1] - r[1] * s[:, 0]
        ok = np.abs(den) > 1e-12
        t = np.where(ok, ((q - p)[:, 0] * s[:, 1] - (q - p)[:, 1] * s[:, 0]) / np.where(ok, den, 1.0), -1.0)
        u = np.where(ok, ((q - p)[:, 0] * r[1] - (q - p)[:, 1] * r[0]) / np.where(ok, den, 1.0), -1.0)
        hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
        out += [sa[k] + float(tk) * float(np.linalg.norm(r)) for tk in t[hit]]
    return out


def _drive(config, world, crossings, rounds: int):
    from lmmcodrive.experiment.groupings import make_grouping
    from lmmcodrive.plan.planner import make_planner

    planner = make_planner(config.planner, config.vehicle)
    grouping = make_grouping("manhattan", config.vehicle.dt, config.planner.horizon, config.planner.grouping_margin)
    passed = np.zeros(4, dtype=bool)
    reversed_ = np.zeros(4, dtype=bool)
    for _ in range(rounds):
        problem = world.planning_problem()
        groups = grouping.partition(world.grouping_snapshot()).groups
        world.execute(planner.plan(type(problem)(problem.x0, problem.U0, problem.ref, groups)))
        reversed_ |= world.x[:4, 3] < -0.5
        # past the crossing at which it was stopped: its rear axle beyond it along its heading
        heading = np.column_stack((np.cos(world.x[:4, 2]), np.sin(world.x[:4, 2])))
        passed |= np.sum((world.x[:4, :2] - crossings) * heading, axis=1) > 3.0
    return passed, reversed_


@pytest.mark.parametrize("backoff", [False, True])
def test_a_four_car_knot_in_a_junction_clears_when_one_car_backs_off(town, backoff):
    config, world, crossings = _knot_world(backoff)
    passed, reversed_ = _drive(config, world, crossings, 45)
    assert world.collisions.events == []
    summary = world.deadlocks.summary(world.time)
    assert summary["deadlocks"] == 1  # the knot formed, and lasted at least 10 s
    if not backoff:  # a real knot: without the back-off it stands to the end
        assert not passed.any() and not reversed_.any()
        assert summary["deadlocks_open"] == 1 and summary["deadlock_max_s"] >= 40.0
        return
    assert world.backoffs == 1 and reversed_.sum() == 1  # one car reversed
    assert passed.all()  # and every car got across
    assert summary["deadlocks_open"] == 0 and summary["deadlock_max_s"] < 30.0


def test_a_lone_car_astray_of_its_path_backs_off_for_a_run_up():
    """A car standing alone, nothing in its way, is no knot to back out of, unless it stands off its path where
    no connector reaches its route (``World._astray``): then it backs off, if it has room behind."""
    rule = BackoffRule()
    x = np.array([[0.0, 0.0, 1.0, 0.2]])  # creeping at 0.2 m/s
    args = (x, _paths(x, rule), _boxes(x), OFFSET, rule, lambda xy: True)
    assert choose([0], *args) is None  # on its way: it only waits
    assert choose([0], *args, astray=frozenset({0})) == (0, rule.distance)
    fast = x.copy()
    fast[0, 3] = 1.0  # still driving
    assert choose([0], fast, *args[1:], astray=frozenset({0})) is None
    wall = np.array([[-(LENGTH + 0.5) * np.cos(1.0), -(LENGTH + 0.5) * np.sin(1.0), 1.0, 0.0]])  # 0.5 m behind
    both = np.concatenate([x, wall])
    assert choose([0], both, _paths(both, rule), _boxes(both), OFFSET, rule, lambda xy: True, frozenset({0})) is None


def test_hits_tests_only_the_pairs_within_reach_and_answers_as_every_pair_does():
    """``Footprints.hits`` sends only pose-car pairs within two half-diagonals to the box test: the same answer as
    the box test of every pose against every car, on random fleets, sweeps and margins (touching boxes
    included)."""
    from lmmcodrive.geometry import boxes_overlap

    rng = np.random.default_rng(2)
    answers = []
    for _ in range(2000):
        n, m = int(rng.integers(1, 30)), int(rng.integers(0, 12))
        boxes = Footprints(rng.normal(0.0, 8.0, (n, 2)), rng.uniform(-np.pi, np.pi, n), LENGTH, WIDTH)
        centres, yaw = rng.normal(0.0, 8.0, (m, 2)), rng.uniform(-np.pi, np.pi, m)
        if m and rng.random() < 0.3:  # a pose whose box just touches a car's, side to side
            centres[0] = boxes.centres[0] + WIDTH * np.array([-np.sin(boxes.yaw[0]), np.cos(boxes.yaw[0])])
            yaw[0] = boxes.yaw[0]
        margin, skip = float(rng.choice([0.0, 0.3])), int(rng.integers(0, n))
        a, b = np.repeat(np.arange(m), n), np.tile(np.arange(n), m)
        want = boxes_overlap(centres[a], yaw[a], boxes.centres[b], boxes.yaw[b], LENGTH + margin, WIDTH + margin)
        want = want.reshape(m, n).any(axis=0)
        want[skip] = False
        got = boxes.hits(centres, yaw, skip, margin)
        assert np.array_equal(got, want)
        answers.append(want.any())
    assert 0 < sum(answers) < len(answers)
