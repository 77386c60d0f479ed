"""The world: the free -> assigned -> occupied -> free cycle, parking, collision accounting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmmcodrive.config import ExperimentConfig, WorldConfig, apply_overrides
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.plan.planner import IndependentPlanner, make_planner
from lmmcodrive.plan.problem import PlanResult
from lmmcodrive.schedule import DistanceFirst
from lmmcodrive.sim.demand import generate_requests
from lmmcodrive.sim.records import Status
from lmmcodrive.sim.world import World
from tests.support import small_config


def _world(config, n_requests=0, seed=1):
    scenario = build_scenario(config)
    rng = np.random.default_rng(seed)
    reqs = generate_requests(scenario.points, scenario.distances, rng, config.demand)[:n_requests]
    return scenario, World(scenario.network, scenario.router, WorldConfig.of(config), reqs, rng, scenario.points)


def test_one_request_goes_through_every_state():
    config = small_config(
        fleet={"vehicles": 1},
        demand={"initial_requests": 1, "wave_max": 0, "duration": 0.0},
        episode={"time_cap": 300.0},
    )
    scenario = build_scenario(config)
    seen = []
    result = run_episode(
        scenario,
        config,
        DistanceFirst(),
        IndependentPlanner(config.planner, config.vehicle),
        1,
        on_round=lambda w: seen.append(int(w.status[0])),
    )
    (req,) = result.requests
    assert req["assign_time"] == 0.0 and req["vehicle"] == 0
    assert 0 < req["pickup_time"] < req["dropoff_time"]
    # no faster than the speed cap allows (the radius is counted at both ends)
    radius, v_max = config.schedule.pickup_radius, config.planner.v_ref + 0.5
    assert (req["dropoff_time"] - req["pickup_time"]) * v_max >= req["trip_distance"] - 2 * radius
    states = [s for i, s in enumerate(seen) if i == 0 or s != seen[i - 1]]
    assert states == [Status.ASSIGNED, Status.OCCUPIED, Status.FREE]
    assert result.metrics["served"] == 1 and result.metrics["T_atc"] == req["dropoff_time"]


def test_pickup_happens_within_the_radius():
    config = small_config(
        fleet={"vehicles": 2},
        demand={"initial_requests": 2, "wave_max": 0, "duration": 0.0},
        episode={"time_cap": 200.0},
    )
    _scenario, world = _world(config, n_requests=2)
    world.release_requests()
    world.apply_assignment(DistanceFirst().assign(world.dispatch_snapshot()))
    planner = IndependentPlanner(config.planner, config.vehicle)
    picked = {}
    while not world.done() and len(picked) < 2:
        before, t0 = world.status.copy(), world.time
        plan = planner.plan(world.planning_problem())
        world.execute(plan)
        for i in np.flatnonzero((before == Status.ASSIGNED) & (world.status == Status.OCCUPIED)):
            rec = world.records[int(world.task[i])]
            step = round((rec.pickup_time - t0) / config.vehicle.dt)  # the step at which the pick-up was recorded
            row = int(np.flatnonzero(world.active == i)[0])
            picked[int(i)] = (plan.X[row, step, :2], plan.X[row, step - 1, :2])
    assert len(picked) == 2
    for i, (at, before) in picked.items():
        origin = world._by_id[int(world.task[i])].origin
        # within the radius at the recorded step, and not yet one step earlier
        assert math.hypot(at[0] - origin.x, at[1] - origin.y) <= config.schedule.pickup_radius
        assert math.hypot(before[0] - origin.x, before[1] - origin.y) > config.schedule.pickup_radius


def test_park_policy_moves_free_vehicles_off_the_lane():
    config = small_config(fleet={"idle_policy": "park"})
    scenario, world = _world(config)
    assert world.parked.all() and (world.x[:, 3] == 0).all() and len(world.active) == 0
    for i in range(len(world.x)):
        p = scenario.router.project(world.x[i, :2], yaw=float(world.x[i, 2]))
        assert math.hypot(world.x[i, 0] - p.x, world.x[i, 1] - p.y) >= 1.75 + 1.0  # half lane + half car


def test_overlapping_vehicles_are_one_collision_event():
    config = small_config(fleet={"vehicles": 2})
    _, world = _world(config)
    world.x[1] = world.x[0]
    world.U[:] = 0.0
    planner = IndependentPlanner(config.planner, config.vehicle)
    world.execute(planner.plan(world.planning_problem()))
    assert len(world.collisions.events) == 1  # counted when the overlap starts, not at every step
    assert world.collisions.events[0][1:] == (0, 1)
    assert world.collisions.overlap_steps >= 1 and world.collisions.min_distance < 1.0


def test_queued_cars_make_their_lanes_cost_more_to_route_through():
    """``World._congestion``: each other car slower than ``routing.congestion_speed`` adds ``congestion_cost`` to
    entering its lane segment; the car being routed never counts itself; a cost of 0 routes by length alone."""
    config = small_config(fleet={"vehicles": 4}, routing={"congestion_cost": 20.0})
    scenario, world = _world(config)
    world.x[:, 3] = [0.0, 0.5, 6.0, 1.0]  # car 2 drives on; the others are queued
    world.time += 1.0  # a new round: the cars' segments are found again
    segments = scenario.router.project_segments(world.x[:, :2], world.x[:, 2])
    extra = world._congestion(0)
    expected: dict = {}
    for car in (1, 3):
        expected[int(segments[car])] = expected.get(int(segments[car]), 0.0) + config.routing.congestion_cost
    assert extra == expected
    costless = apply_overrides(config, {"routing": {"congestion_cost": 0.0}})
    _, plain = _world(costless)
    assert plain._congestion(0) is None


def test_time_cap_ends_an_episode_with_unserved_requests():
    config = apply_overrides(small_config(), {"episode": {"time_cap": 5.0}})
    scenario = build_scenario(config)
    result = run_episode(scenario, config, DistanceFirst(), IndependentPlanner(config.planner, config.vehicle), 1)
    assert result.metrics["sim_time_s"] == 5.0 and result.metrics["unserved"] > 0


def test_default_config_is_the_paper_scenario():
    c = ExperimentConfig()
    assert c.fleet.vehicles == 10 and c.demand.request_points == 40 and c.schedule.period == 10.0
    assert c.planner.horizon == 15 and c.planner.execute == 10 and c.episode.episodes == (1, 2, 3, 4)


def _stand(world):
    """Execute one round in which every active vehicle stands where it is."""
    n, T = len(world.active), world.config.planner.horizon
    X = np.repeat(world.x[world.active][:, None], T + 1, axis=1)
    world.execute(PlanResult(X, np.zeros((n, T, 2)), 0, 0.0, (1,) * n))


def _push_off_route(world, i, offset, turn=0.5):
    route = world.routes[i]
    k = int(world.progress[i]) + 5
    yaw = float(route.yaw[k])
    world.x[i] = [route.xy[k, 0] - offset * math.sin(yaw), route.xy[k, 1] + offset * math.cos(yaw), yaw + turn, 0.0]


def test_a_vehicle_standing_off_its_path_gets_a_connector_from_its_pose():
    config = small_config(fleet={"vehicles": 1})
    _, world = _world(config)
    old = world.routes[0]
    _push_off_route(world, 0, 1.2)  # 1.2 m left of its route, 29 degrees off, at rest
    _stand(world)
    route = world.routes[0]
    assert world.rejoins == 1 and route.goal == old.goal and world.progress[0] == 0
    assert np.allclose(route.xy[0], world.x[0, :2]) and abs(route.yaw[0] - world.x[0, 2]) < 0.1
    v = config.vehicle
    assert np.abs(route.curvature).max() <= config.routing.curvature_ratio * math.tan(v.steer_max) / v.wheelbase
    # it joins the old route within 40 m and follows it from there
    joined = np.linalg.norm(old.xy[None] - route.xy[:, None], axis=-1).min(axis=1) < 1e-6
    assert joined.any() and route.s[np.argmax(joined)] <= 40.0
    # the corridor leaves the car room where it stands
    assert route.corridor[0, 0] <= -0.5 * v.width and route.corridor[0, 1] >= 0.5 * v.width
    _push_off_route(world, 0, 1.2)
    for _ in range(9):  # not again within 10 rounds
        _stand(world)
        _push_off_route(world, 0, 1.2)
    assert world.rejoins == 1
    _stand(world)
    assert world.rejoins == 2


def test_a_vehicle_no_connector_reaches_is_routed_again_from_where_it_stands():
    config = small_config(fleet={"vehicles": 1})
    _, world = _world(config)
    goal = world.routes[0].goal
    _push_off_route(world, 0, 3.0, turn=math.pi)  # 3 m off and facing backwards: no forward connector
    _stand(world)
    assert world.rejoins == 1 and world.routes[0].goal == goal and world.progress[0] == 0
    here = world.router.project(world.x[0, :2], yaw=float(world.x[0, 2]))
    assert world.routes[0].start == here  # the new route starts where the car stands, the way it points


def test_recovery_ignores_cars_close_to_their_path_and_rerouting_can_be_turned_off():
    config = small_config(fleet={"vehicles": 2})
    _, world = _world(config)
    _push_off_route(world, 0, 0.3, turn=0.1)  # a swerve within the lane
    _stand(world)
    assert world.rejoins == 0
    config = small_config(fleet={"vehicles": 2}, routing={"rejoin_distance": 0.0})
    _, world = _world(config)
    _push_off_route(world, 0, 3.0, turn=math.pi)
    _stand(world)
    assert world.rejoins == 0


def test_grouping_snapshot_matches_the_planning_problem():
    config = small_config(fleet={"vehicles": 3, "idle_policy": "park"})
    _, world = _world(config, n_requests=2)
    world.release_requests()
    world.apply_assignment(DistanceFirst().assign(world.dispatch_snapshot()))  # two unpark; one stays parked
    snap, problem = world.grouping_snapshot(), world.planning_problem()
    assert snap.vehicle_ids.tolist() == world.active.tolist() and len(snap.vehicle_ids) == 2
    assert np.array_equal(snap.x, problem.x0) and snap.time == world.time
    scene = snap.scene()  # the whole scene, built on demand
    assert len(scene.vehicle_ids) == 3 and np.array_equal(scene.x[snap.vehicle_ids], snap.x)


def _drive_through(world, moving: int, standing: int, offset: float, speed: float):
    """One round in which ``moving`` passes ``standing`` at lateral ``offset`` [m] and ``speed`` [m/s], from 20 m
    behind it; every other active car stands still. Returns the steps (1..T_e) at which their boxes overlap."""
    n, T = len(world.active), world.config.planner.horizon
    dt = world.config.vehicle.dt
    world.x[standing] = [0.0, 0.0, 0.0, 0.0]
    X = np.repeat(world.x[world.active][:, None], T + 1, axis=1)
    k = np.arange(T + 1)
    row = int(np.flatnonzero(world.active == moving)[0])
    X[row, :, 0], X[row, :, 1], X[row, :, 2], X[row, :, 3] = -20.0 + speed * dt * k, offset, 0.0, speed
    world.x[moving] = X[row, 0]
    world.execute(PlanResult(X, np.zeros((n, T, 2)), 0, 0.0, (1,) * n))
    v = world.config.vehicle
    steps = k[1 : world.config.planner.execute + 1]
    return steps[np.abs(X[row, steps, 0]) < v.length]


def test_a_contact_that_starts_and_ends_inside_a_round_is_counted():
    """A car passes through another between steps 4 and 6 of a round (the executed plan is taken as given): the
    check runs at every 0.1 s step, not once per round."""
    config = small_config(fleet={"vehicles": 3})
    _, world = _world(config)
    for i in range(3):  # the third car far away
        world.x[i] = [500.0 + 50.0 * i, 500.0, 0.0, 0.0]
    t0 = world.time
    overlapping = _drive_through(world, moving=1, standing=0, offset=1.5, speed=40.0)
    assert 0 < len(overlapping) < config.planner.execute and overlapping[0] > 1  # starts and ends mid-round
    assert len(world.collisions.events) == 1
    t, a, b = world.collisions.events[0]
    assert (a, b) == (0, 1) and t == pytest.approx(t0 + overlapping[0] * config.vehicle.dt)
    assert world.collisions.overlap_steps == len(overlapping)


@pytest.mark.parametrize(("moving", "standing"), [(2, 1), (3, 0), (3, 2)])
def test_every_pair_is_checked(moving, standing):
    config = small_config(fleet={"vehicles": 4})
    _, world = _world(config)
    for i in range(4):
        world.x[i] = [300.0 + 60.0 * i, 800.0, 0.0, 0.0]
    _drive_through(world, moving=moving, standing=standing, offset=1.0, speed=30.0)
    assert [e[1:] for e in world.collisions.events] == [(min(moving, standing), max(moving, standing))]


def test_cars_side_by_side_in_adjacent_lanes_do_not_collide():
    config = small_config(fleet={"vehicles": 2})
    _, world = _world(config)
    _drive_through(world, moving=1, standing=0, offset=3.5, speed=40.0)
    assert world.collisions.events == [] and world.collisions.min_distance == pytest.approx(3.5, abs=0.05)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["Town01", "Town02", "Town04"])
def test_a_short_episode_on_each_carla_town_moves_and_delivers(name):
    """DF, 10 CAVs, 60 s of demand, 200 s cap, every default: every car covers real distance, no collision, no
    knot, and at least half the requests are delivered by the cap on Town01 and Town02 (14 and 22 of 24 here); on
    Town04, whose trips run to kilometres, a car delivers about once in 200 s, and one delivery is asserted."""
    from tests.support import shared_map

    config = apply_overrides(
        ExperimentConfig(),
        {"map": {"name": str(shared_map(name))}, "demand": {"duration": 60.0}, "episode": {"time_cap": 200.0}},
    )
    scenario = build_scenario(config)
    odometers = []
    result = run_episode(
        scenario,
        config,
        DistanceFirst(),
        make_planner(config.planner, config.vehicle),
        1,
        on_round=lambda w: odometers.append(w.odometer.copy()),
    )
    m = result.metrics
    assert m["collisions"] == 0 and m["deadlocks"] == 0, m
    assert m["served"] >= (1 if name == "Town04" else 0.5 * m["requests"]), (m["served"], m["requests"])
    assert (odometers[-1] > 300.0).all(), odometers[-1]  # every car covered real distance


@pytest.mark.slow
def test_a_town_nobody_tuned_on_drives_with_every_default(tmp_path):
    """A town generated with other parameters than the built-in one (3.1 m lanes, 30 junctions 75 m apart, 10 m
    corners), with no setting changed: the cars move, requests are delivered, the ADMM keeps them apart and no knot
    forms. (``benchmarks/towns.py --generated`` runs whole episodes on it: every request delivered.)"""
    from lmmcodrive.maps.town import TownSpec, generate_town

    spec = TownSpec(
        columns=6, rows=5, block=75.0, junction_radius=12.0, corner_radius=10.0, lane_width=3.1, wide_row=-1
    )
    path = tmp_path / "narrowtown.xodr"
    path.write_text(generate_town(spec), encoding="utf-8")
    config = apply_overrides(
        ExperimentConfig(),
        {"map": {"name": str(path)}, "demand": {"duration": 60.0}, "episode": {"time_cap": 200.0}},
    )
    scenario = build_scenario(config)
    assert min(float(seg.width.min()) for seg in scenario.network.segments) == pytest.approx(3.1, abs=0.01)
    odometers = []
    result = run_episode(
        scenario,
        config,
        DistanceFirst(),
        make_planner(config.planner, config.vehicle),
        1,
        on_round=lambda w: odometers.append(w.odometer.copy()),
    )
    m = result.metrics
    assert m["served"] >= 0.8 * m["requests"], m  # 21 of 24: the last requests of 60 s are under way at 200 s
    assert (odometers[-1] > 300.0).all(), odometers[-1]
    assert m["collisions"] == 0 and m["deadlocks"] == 0, m


def test_a_fleet_that_does_not_fit_20_m_apart_starts_closer(town):
    """``--vehicles N`` on its own: spawn points shrink their separation to fit, never below a car length and a
    metre; where the fleet fits as asked, the points are the ones asked for; past the map's capacity one error says
    how many fit."""
    from lmmcodrive.errors import ConfigError
    from lmmcodrive.maps.network import sample_lane_points
    from lmmcodrive.sim.spawn import spawn_points

    asked = sample_lane_points(town, np.random.default_rng(3), 10, min_separation=20.0, partial=True)
    same = spawn_points(town, np.random.default_rng(3), 10, 20.0, 5.8)
    assert [(p.x, p.y) for p in same] == [(p.x, p.y) for p in asked]
    fits = len(sample_lane_points(town, np.random.default_rng(0), 400, min_separation=20.0, partial=True))
    n = fits + 60
    points = spawn_points(town, np.random.default_rng(0), n, 20.0, 5.8)
    xy = np.array([(p.x, p.y) for p in points])
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(n) * 1e9
    assert len(points) == n and gaps.min() >= 5.8 - 1e-9
    with pytest.raises(ConfigError, match=r"fleet.vehicles: 5000 vehicles do not fit on .*: \d+ fit 5.8 m apart"):
        spawn_points(town, np.random.default_rng(0), 5000, 20.0, 5.8)


def test_a_car_on_a_bridge_and_one_on_the_road_under_it_never_meet():
    """Town04's road 39 runs 11 m over road 47 (at about x = 16, y = -37): cars there cross in x, y but are not a
    collision, not a knot and not a close pair; two cars at one level in the same place are."""
    from tests.support import shared_map

    config = apply_overrides(ExperimentConfig(), {"map": {"name": str(shared_map("Town04"))}, "fleet": {"vehicles": 3}})
    _, world = _world(config)
    assert world.network.levelled
    on = {}
    for seg in world.network.segments:
        if seg.lane_id.road in (39, 47) and seg.z is not None:
            d = np.hypot(seg.xy[:, 0] - 16.0, seg.xy[:, 1] + 37.0)
            j = int(np.argmin(d))
            if d[j] < 2.0:
                on.setdefault(seg.lane_id.road, (seg, j))
    (bridge, jb), (under, ju) = on[39], on[47]
    world.x[0] = [*bridge.xy[jb], bridge.yaw[jb], 0.0]
    world.x[1] = [*under.xy[ju], under.yaw[ju], 0.0]
    world.x[2] = [500.0, 500.0, 0.0, 0.0]
    height = world.heights()
    assert height[0] == pytest.approx(bridge.z[jb]) and height[0] > 9.0 and abs(height[1]) < 1.0
    assert world.min_gap() > 100.0  # the pair crossing is not a gap
    world.U[:] = 0.0
    world.execute(IndependentPlanner(config.planner, config.vehicle).plan(world.planning_problem()))
    assert world.collisions.events == []
    world.x[2] = world.x[0]  # now a car at the bridge's level in the same place
    world.execute(IndependentPlanner(config.planner, config.vehicle).plan(world.planning_problem()))
    assert [e[1:] for e in world.collisions.events] == [(0, 2)]


def test_a_flat_town_has_no_heights_to_tell_apart():
    config = small_config(fleet={"vehicles": 2})
    _, world = _world(config)
    assert not world.network.levelled and world.planning_problem().height is None
    assert (world.heights() == 0).all()
