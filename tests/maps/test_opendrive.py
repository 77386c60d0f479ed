"""Loading OpenDRIVE through carla: conversion to project data, the component, and every bad-input case."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.errors import MapError
from lmmcodrive.geometry import wrap_to_pi
from lmmcodrive.maps import load_map, resolve_map
from lmmcodrive.maps.opendrive import network_from_xodr
from tests.support import BAD_MAPS, constant_spiral_road, shared_map


def test_town10hd_component_and_counts(town10hd):
    """Counts as DESIGN §3 states them for Town10HD (168 lane segments, 200 links, a component of 149 without lane
    changes); with lane changes every segment is in the component."""
    assert len(town10hd.segments) == 168
    assert town10hd.summary()["links"] == 200
    assert len(town10hd.component_without_changes) == 149
    assert len(town10hd.component) == 168
    assert 4500.0 < town10hd.component_length < 6500.0


@pytest.mark.parametrize("name", ["Town10HD", "Town01", "Town02", "Town04"])
def test_segments_join_end_to_start(name):
    """Every follow link continues where its segment ends: no join jumps back (Town04's lane sections did, when a
    trace ran on into the next section) and no gap is longer than one sampling step."""
    network = load_map(shared_map(name))
    for u, v, kind in network.graph.edges(data="kind"):
        if kind != "follow":
            continue
        a, b = network.segments[u], network.segments[v]
        gap = b.xy[0] - a.xy[-1]
        assert np.linalg.norm(gap) <= 1.05, (a.lane_id, b.lane_id)
        assert gap @ np.array([np.cos(a.yaw[-1]), np.sin(a.yaw[-1])]) >= -0.05, (a.lane_id, b.lane_id)


def test_lane_change_links_only_where_permitted(town10hd):
    for u, v, kind in town10hd.graph.edges(data="kind"):
        if kind == "change":
            a, b = town10hd.segments[u], town10hd.segments[v]
            assert v in (a.left_neighbour, a.right_neighbour)
            assert not a.is_junction and not b.is_junction
            assert (a.lane_id.road, a.lane_id.section) == (b.lane_id.road, b.lane_id.section)


def test_town01_is_strongly_connected():
    network = load_map(shared_map("Town01"))
    assert len(network.component) == len(network.segments)


@pytest.mark.parametrize("fixture", ["town", "town10hd"])
def test_yaw_points_along_the_centreline(fixture, request):
    """The frame conversion is consistent: heading agrees with the direction the points advance in."""
    network = request.getfixturevalue(fixture)
    for seg in network.segments:
        if len(seg.xy) < 3:
            continue
        d = np.diff(seg.xy, axis=0)
        direction = np.arctan2(d[:, 1], d[:, 0])
        assert np.abs(wrap_to_pi(direction - seg.yaw[:-1])).max() < 0.35, seg.lane_id


def test_right_hand_traffic_in_project_frame(town):
    """Right-hand traffic: a lane's opposite-direction partner lies to its left."""
    by_road = {}
    for seg in town.segments:
        if not seg.is_junction and abs(seg.lane_id.lane) == 1:
            by_road.setdefault(seg.lane_id.road, []).append(seg)
    checked = 0
    for pair in by_road.values():
        if len(pair) != 2:
            continue
        a, b = pair
        mid = a.xy[len(a.xy) // 2]
        left = np.array([-np.sin(a.yaw[len(a.xy) // 2]), np.cos(a.yaw[len(a.xy) // 2])])
        nearest = b.xy[np.argmin(np.linalg.norm(b.xy - mid, axis=1))]
        assert np.dot(nearest - mid, left) > 0.0
        checked += 1
    assert checked >= 10


def test_segments_outside_component_exist_on_town10hd(town10hd):
    """Without lane changes 19 of Town10HD's segments (kerb lanes of multi-lane roads, and what only they reach)
    are outside the component; lane changes bring them in."""
    assert len(set(range(len(town10hd.segments))) - town10hd.component_without_changes) == 19
    assert town10hd.component == frozenset(range(len(town10hd.segments)))


@pytest.mark.parametrize("case", sorted(BAD_MAPS))
def test_bad_maps_raise_map_error_naming_the_file(case, tmp_path):
    text, needle = BAD_MAPS[case]
    path = tmp_path / f"{case}.xodr"
    if text is not None:
        path.write_text(text)
    with pytest.raises(MapError) as info:
        load_map(path)
    message = str(info.value)
    assert str(path) in message and needle in message and "\n" not in message


def test_unknown_name_without_maps_dir(monkeypatch):
    monkeypatch.delenv("LMMCODRIVE_MAPS", raising=False)
    with pytest.raises(MapError, match="LMMCODRIVE_MAPS"):
        resolve_map("Town10HD")


def test_name_lookup_in_maps_dir(monkeypatch):
    path = shared_map("Town10HD")
    monkeypatch.setenv("LMMCODRIVE_MAPS", str(path.parent))
    assert resolve_map("town10hd") == path
    with pytest.raises(MapError, match="Town10HD"):
        resolve_map("NoSuchTown")


def test_non_finite_geometry_is_an_error():
    with pytest.raises(MapError, match="non-finite"):
        network_from_xodr(constant_spiral_road(), "spiral", "spiral.xodr")


def test_lanes_keep_their_height_and_a_town_with_a_bridge_is_levelled():
    """The map engine's elevation profile: Town04's road 39 runs over road 47 (11 m up); the built-in town and
    Town10HD lie at one level."""
    town04 = load_map(str(shared_map("Town04")))
    heights = {seg.lane_id.road: seg.z for seg in town04.segments if seg.lane_id.road in (39, 47)}
    assert heights[39].max() == pytest.approx(11.0, abs=0.1) and np.abs(heights[47]).max() < 0.1
    assert all(len(seg.z) == len(seg.xy) for seg in town04.segments) and town04.levelled
    assert not load_map("gridtown").levelled and not load_map(str(shared_map("Town10HD"))).levelled
