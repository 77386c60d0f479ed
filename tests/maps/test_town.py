"""The built-in town: its size, junction mix, lane layout, strong connectivity and determinism."""

from __future__ import annotations

import collections
import logging
import xml.etree.ElementTree as ET

from lmmcodrive.maps.town import TownSpec, generate_town, town_text


def test_component_is_the_whole_town(town):
    """Every driving lane of every lane section of the generated OpenDRIVE (counted in the XML: 108) is one lane
    segment, and all of them are strongly connected."""
    root = ET.fromstring(generate_town(TownSpec()))
    lanes = sum(
        1
        for section in root.iter("laneSection")
        for lane in section.iter("lane")
        if lane.get("type") == "driving" and lane.get("id") != "0"
    )
    assert len(town.component) == len(town.segments) == lanes == 108


def test_at_least_three_km_of_driving_lanes(town):
    assert town.component_length >= 3000.0
    assert 6200.0 < town.total_length < 6500.0


def test_junctions_include_four_way_and_t(town):
    arms = collections.Counter()
    root = ET.fromstring(generate_town(TownSpec()))
    for junction in root.iter("junction"):
        arms[junction.get("id")] = len({c.get("incomingRoad") for c in junction.iter("connection")})
    assert len(town.junction_ids) == len(arms) >= 6
    assert sorted(collections.Counter(arms.values()).items()) == [(3, 6), (4, 2)]


def test_two_way_roads_and_one_road_with_two_lanes_per_direction(town):
    per_road = collections.defaultdict(lambda: [0, 0])
    for seg in town.segments:
        if not seg.is_junction:
            per_road[seg.lane_id.road][seg.lane_id.lane > 0] += 1
    assert all(right >= 1 and left >= 1 for right, left in per_road.values())
    assert any(right == 2 and left == 2 for right, left in per_road.values())
    assert sum(right == left == 1 for right, left in per_road.values()) >= 10


def test_markings_of_the_wide_road(town):
    wide = [s for s in town.segments if not s.is_junction and abs(s.lane_id.lane) == 2]
    inner = [
        s
        for s in town.segments
        if not s.is_junction and abs(s.lane_id.lane) == 1 and s.lane_id.road in {w.lane_id.road for w in wide}
    ]
    assert wide and inner
    assert all(s.left.type == "Broken" and s.right.type == "Solid" for s in wide)
    assert all(s.left.type == "SolidSolid" and s.right.type == "Broken" for s in inner)
    assert all(s.left_neighbour >= 0 for s in wide)  # may change into the inner lane
    assert all(not s.is_rightmost for s in inner)


def test_generation_is_deterministic():
    first = generate_town(TownSpec())
    generate_town.cache_clear()
    assert generate_town(TownSpec()) == first


def test_no_constant_curvature_spirals_are_written():
    root = ET.fromstring(generate_town(TownSpec()))
    for spiral in root.iter("spiral"):
        assert spiral.get("curvStart") != spiral.get("curvEnd")


def test_the_town_text_is_kept_in_the_user_cache_and_read_back(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    spec = TownSpec(columns=3, rows=2)
    text = town_text(spec)
    kept = list((tmp_path / "lmmcodrive" / "towns").glob("gridtown-*.xodr"))
    assert len(kept) == 1 and kept[0].read_text(encoding="utf-8") == text == generate_town(spec)
    kept[0].write_text(text.replace("<road ", "<road data-read-back='1' ", 1), encoding="utf-8")
    assert "data-read-back" in town_text(spec)  # the second call reads the file
    assert len(list(kept[0].parent.iterdir())) == 1  # the same spec, the same file
    town_text(TownSpec(columns=3, rows=3))
    assert len(list(kept[0].parent.iterdir())) == 2  # another spec, another file


def test_a_torn_or_unwritable_town_cache_still_gives_the_town(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    spec = TownSpec(columns=3, rows=2)
    town_text(spec)
    (kept,) = (tmp_path / "lmmcodrive" / "towns").iterdir()
    kept.write_text(generate_town(spec)[:500], encoding="utf-8")  # cut short
    assert town_text(spec) == generate_town(spec)
    assert kept.read_text(encoding="utf-8") == generate_town(spec)  # written again whole
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocked))
    with caplog.at_level(logging.WARNING):
        assert town_text(spec) == generate_town(spec)
    assert "not kept" in caplog.text
