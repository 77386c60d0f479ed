"""Lane-change gating: a car starts its change only into a gap; a car beside it, or closing from behind, in the
target lane makes it wait in its own lane; two cars swapping lanes do not both wait."""

from __future__ import annotations

import itertools

import numpy as np

from lmmcodrive.maps.network import LanePoint
from lmmcodrive.routing import _make_route
from lmmcodrive.sim.lanechange import ChangeRule, decide, next_change, transitions

RULE = ChangeRule()


def _changing_route(y0: float, y1: float, start: float = 20.0, length: float = 25.0):
    """A route along +x from x = 0 in the lane at ``y0``, changing to the lane at ``y1`` over ``length`` metres
    from ``start``; the corridor spans both lanes during the change."""
    x = np.arange(0.0, 120.0, 1.0)
    t = np.clip((x - start) / length, 0.0, 1.0)
    y = y0 + (3 * t**2 - 2 * t**3) * (y1 - y0)
    corridor = np.tile([-1.75, 1.75], (len(x), 1))
    during = (x >= start) & (x <= start + length)
    corridor[during] = [-1.75 - max(0.0, y0 - y1), 1.75 + max(0.0, y1 - y0)]
    p = LanePoint(0, 0.0, 0.0, y0, 0.0)
    return _make_route(np.column_stack((x, y)), (0,), p, p, corridor)


def test_a_change_is_the_run_of_route_points_whose_corridor_spans_two_lanes():
    route = _changing_route(0.0, 3.5)
    (run,) = transitions(route.corridor, RULE.wide)
    assert route.xy[run[0], 0] == 20.0 and route.xy[run[1] - 1, 0] == 45.0
    assert transitions(np.tile([-1.75, 1.75], (50, 1)), RULE.wide) == []
    # a short route that spends most of its points in its change (a stop just before the next task's lane
    # change): the change is still found (the median corridor there is two lanes wide)
    short = _changing_route(0.0, 3.5, start=2.0)
    corridor = short.corridor[:30]
    assert np.median(corridor[:, 1] - corridor[:, 0]) > 5.0
    (run,) = transitions(corridor, RULE.wide)
    assert short.xy[run[0], 0] == 2.0 and short.xy[run[1] - 1, 0] == 27.0


def _scene(others):
    """Car 0 at x = 10 in the lane y = 0, 6 m/s, about to change left into y = 3.5; ``others``: (x, y, v) of the
    other cars, heading +x."""
    xy = np.array([[10.0, 0.0], *[(x, y) for x, y, _ in others]])
    speed = np.array([6.0, *[v for _, _, v in others]])
    return xy, np.zeros(len(xy)), speed


def _straight_on(xy):
    """Each car's route: straight on along +x from where it is."""
    return lambda j, reach: xy[j] + np.outer(np.arange(1.0, reach + 1.0), [1.0, 0.0])


def _holds(route, others):
    xy, yaw, speed = _scene(others)
    c = next_change(0, route, transitions(route.corridor, RULE.wide), 10, float(speed[0]), RULE)
    assert c is not None and c.ahead == 10.0
    return decide([c], xy, yaw, speed, _straight_on(xy), RULE)


def test_a_car_waits_in_its_lane_while_the_target_lane_is_taken_and_goes_into_a_gap():
    route = _changing_route(0.0, 3.5)
    assert _holds(route, []) == {}
    assert _holds(route, [(40.0, 3.5, 5.0)]) == {0: 10.0}  # a car in the target lane beside the change
    assert _holds(route, [(15.0, 3.5, 8.0)]) == {0: 10.0}  # one closing from behind
    # the car needs 3.6 s to the change's end (35 m from 6 m/s at 2 m/s^2): one at 8 m/s covers 45 m in that and 1 s
    assert _holds(route, [(5.0, 3.5, 8.0)]) == {0: 10.0}  # 40 m from the change's end
    assert _holds(route, [(-40.0, 3.5, 8.0)]) == {}  # 85 m: far enough behind
    assert _holds(route, [(40.0, 0.0, 5.0)]) == {}  # the car ahead in its own lane is no business of the gate
    assert _holds(route, [(40.0, 7.0, 5.0)]) == {}  # nor one in the lane beyond


def test_a_car_that_has_begun_its_change_or_cannot_stop_goes():
    route = _changing_route(0.0, 3.5)
    runs = transitions(route.corridor, RULE.wide)
    assert next_change(0, route, runs, 25, 6.0, RULE) is None  # 5 m into the change: under way
    xy, yaw, speed = _scene([(40.0, 3.5, 5.0)])
    speed[0] = 12.0  # 10 m before the change at 12 m/s cannot stop at 4 m/s^2
    c = next_change(0, route, runs, 10, 12.0, RULE)
    assert decide([c], xy, yaw, speed, _straight_on(xy), RULE) == {}


def test_two_cars_swapping_lanes_do_not_both_wait():
    """Car 0 (lane y = 0, changing left) and car 1 (lane y = 3.5, changing right) close on each other's gap: the
    one nearer its change goes, the other waits."""
    rule = ChangeRule(closing=6.0)
    a, b = _changing_route(0.0, 3.5), _changing_route(3.5, 0.0)
    xy = np.array([[12.0, 0.0], [14.0, 3.5]])
    yaw, speed = np.zeros(2), np.array([5.0, 5.0])
    ca = next_change(0, a, transitions(a.corridor, rule.wide), 12, 5.0, rule)
    cb = next_change(1, b, transitions(b.corridor, rule.wide), 14, 5.0, rule)
    assert decide([ca, cb], xy, yaw, speed, _straight_on(xy), rule) == {0: 8.0}


def test_a_car_held_before_its_change_too_long_is_routed_another_way():
    """``fleet.lane_change_give_up`` (``ChangeRule.give_up``): a car standing before its lane change while a car
    stands in the target lane's gap waits that long, then is routed again to the same goal with that change costing
    ``give_up_cost`` more (here: round the block, since the blocker never moves); a car waiting less is left as it
    is, and by default it waits on."""
    from lmmcodrive.config import WorldConfig
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.sim.world import World
    from tests.support import small_config

    config = small_config(fleet={"vehicles": 2, "lane_change_give_up": 20.0})
    scenario = build_scenario(config)
    router, segs = scenario.router, scenario.network.segments
    pairs = [(u, v) for u, v, d in router.graph.edges(data=True)
             if d["kind"] == "change" and min(segs[u].length, segs[v].length) > 80.0]  # fmt: skip
    assert pairs, "the built-in town has lane changes on long roads"
    source, target = pairs[0]
    world = World(scenario.network, router, WorldConfig.of(config), [], np.random.default_rng(1), scenario.points)
    start, goal = segs[source].point_at(10.0), segs[target].point_at(75.0)
    world.x[0] = [start.x, start.y, start.yaw, 0.0]
    world._set_route(0, goal, config.planner.v_ref)
    before = world.routes[0]
    ((_, b),) = world.changes_of[0]
    block = segs[target].point_at(10.0 + before.s[b - 1])  # where the change ends, standing
    world.x[1] = [block.x, block.y, block.yaw, 0.0]
    rule = world.change_rule
    waited = 0.0
    while world.routes[0] is before and waited < rule.give_up + 5.0:
        world._gate_lane_changes(world.active)
        assert world.routes[0] is not before or 0 in world.holds  # held until it gives up
        world.time += 1.0
        waited += 1.0
    assert world.changes_given_up == 1 and rule.give_up <= waited <= rule.give_up + 1.0
    after = world.routes[0]
    assert after.goal == goal and after.length > before.length + 50.0  # round the block
    assert (source, target) not in list(itertools.pairwise(after.segments))
    default = World(scenario.network, router, WorldConfig.of(small_config(fleet={"vehicles": 2})), [],
                    np.random.default_rng(1), scenario.points)  # fmt: skip
    assert default.change_rule.give_up == 0.0
