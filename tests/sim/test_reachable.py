"""Lanes entered only by lane changes: points are placed where routes can reach and leave them, and a trip that
cannot be routed is counted and given up while the run goes on."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.cli import main
from lmmcodrive.config import WorldConfig, apply_overrides
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.maps.town import TownSpec, generate_town
from lmmcodrive.sim.demand import Request
from lmmcodrive.sim.spawn import spawn_points
from lmmcodrive.sim.world import World
from tests.support import small_config


@pytest.fixture(scope="module")
def change_only_town(tmp_path_factory):
    """The built-in town's writer with junctions that connect only the inner lanes of the two-lane avenue: its
    kerb lanes are entered and left only by lane changes."""
    path = tmp_path_factory.mktemp("town") / "changeonly.xodr"
    path.write_text(generate_town(TownSpec(kerb_turns=False)))
    return path


def _config(path, **sections):
    return apply_overrides(small_config(**sections), {"map": {"name": str(path)}})


def _change_only(router) -> list[int]:
    g = router.graph
    return [i for i in router.component if not any(g[u][i]["kind"] == "follow" for u in g.predecessors(i))]


def test_request_points_and_starts_lie_where_routes_reach_and_leave(change_only_town):
    scenario = build_scenario(_config(change_only_town))
    router = scenario.router
    entered_by_change = _change_only(router)
    assert entered_by_change, "the town should have lanes entered only by lane changes"
    intervals = router.routable_intervals()
    for i in entered_by_change:  # a lane change arrives lane_change_length along the lane at the earliest
        assert i not in intervals or intervals[i][0] > router.lane_change_length
    assert router.routable_intervals(arrive=False)[entered_by_change[0]][0] == 5.0  # starts may lie there
    assert np.isfinite(scenario.distances).all()  # every request point reaches every other
    starts = spawn_points(scenario.network, np.random.default_rng(0), 60, 20.0, 5.8,
                          router.routable_intervals(arrive=False))  # fmt: skip
    goals = scenario.points[:5]
    for p in starts:
        assert np.isfinite(router.distances_from(p, goals)).all()
    assert router.routable_length() < scenario.network.component_length


def test_a_start_past_the_lane_change_goes_around(change_only_town):
    scenario = build_scenario(_config(change_only_town))
    router, segs = scenario.router, scenario.network.segments
    target = next(i for i in _change_only(router) if segs[i].length > 80)
    source = next(u for u in router.graph.predecessors(target) if router.graph[u][target]["kind"] == "change")
    start = segs[source].point_at(segs[source].length - 10.0)  # too far along to change in
    goal = segs[target].point_at(0.6 * segs[target].length)
    path, length = router.segment_path(start, goal)
    assert path[0] == source and path[-1] == target and length > segs[source].length
    assert router.distances_from(start, [goal])[0] == pytest.approx(length)


def test_an_unroutable_request_is_given_up_and_the_run_goes_on(change_only_town):
    config = _config(change_only_town, fleet={"vehicles": 3}, episode={"time_cap": 60.0})
    scenario = build_scenario(config)
    router, segs = scenario.router, scenario.network.segments
    lane = next(i for i in _change_only(router) if segs[i].length > 40)
    nowhere = segs[lane].point_at(2.0)  # 2 m into a lane that only a lane change enters: no route arrives there
    good = scenario.points[0]
    requests = [Request(0, 0.0, nowhere, good, 100.0), Request(1, 0.0, good, scenario.points[1], 100.0)]
    rng = np.random.default_rng(1)
    world = World(scenario.network, scenario.router, WorldConfig.of(config), requests, rng, scenario.points)
    world.release_requests()
    for v in range(3):
        if 0 in world.pending:
            world.apply_assignment({0: v})
    assert world.unreachable == [0] and world.unroutable == 3 and 0 not in world.pending
    assert all(world.routes[v] is not None for v in range(3))  # the cars keep driving
    world.apply_assignment({1: 0})
    assert world.records[1].vehicle == 0


def test_compare_and_map_run_on_the_town(change_only_town, tmp_path, capsys):
    argv = ["compare", "--map", str(change_only_town), "--methods", "df", "--episodes", "1", "--vehicles", "6"]
    assert main([*argv, "--time-cap", "120", "--out", str(tmp_path / "run"), "--no-report"]) == 0
    assert "df-ep1: served" in capsys.readouterr().out
    assert main(["map", "--map", str(change_only_town), "--trips", "10", "--out", str(tmp_path / "map")]) == 0
    out = capsys.readouterr().out
    assert "routable_lane_km" in out


def test_the_star_town_is_not_a_grid_and_drives_clean(tmp_path):
    from lmmcodrive.experiment.episode import run_episode
    from lmmcodrive.maps.startown import StarTownSpec, generate_star_town
    from lmmcodrive.plan.planner import make_planner
    from lmmcodrive.schedule import DistanceFirst

    path = tmp_path / "startown.xodr"
    path.write_text(generate_star_town(StarTownSpec()))
    config = _config(path, fleet={"vehicles": 6}, episode={"time_cap": 120.0})
    scenario = build_scenario(config)
    net, router = scenario.network, scenario.router
    arms = {}
    for seg in net.segments:  # connecting lanes of each junction, by the roads they join
        if seg.is_junction:
            arms.setdefault(seg.junction_id, set()).update(
                net.segments[p].lane_id[0] for p in net.graph.predecessors(seg.index)
            )
    assert max(len(roads) for roads in arms.values()) == 5  # the five-arm centre
    g = router.graph
    opens = [i for i in router.component if not any(g[u][i]["kind"] == "follow" for u in g.predecessors(i))]
    assert len(opens) == 5  # each spoke's second inbound lane opens along it: entered only by a lane change
    intervals = router.routable_intervals()
    assert all(i not in intervals or intervals[i][0] > router.lane_change_length for i in opens)
    assert np.isfinite(scenario.distances).all()
    result = run_episode(scenario, config, DistanceFirst(), make_planner(config.planner, config.vehicle), 1)
    assert result.metrics["collisions"] == 0 and result.metrics["served"] >= 4
    assert result.metrics["unroutable"] == 0
