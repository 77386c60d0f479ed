"""Test support: CARLA's maps from ../shared/maps, and small OpenDRIVE texts for error cases."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_MAPS = Path(os.environ.get("LMMCODRIVE_TEST_MAPS", REPO.parent / "shared" / "maps"))


def shared_map(name: str) -> Path:
    """Path of a CARLA map from ../shared/maps, or skip the test saying why."""
    path = SHARED_MAPS / f"{name}.xodr"
    if not path.is_file():
        pytest.skip(f"{path} not present (CARLA's maps live in ../shared/maps; set LMMCODRIVE_TEST_MAPS)")
    return path


def _write(odr) -> str:
    root = odr.get_element()
    return ET.tostring(root, encoding="unicode")


def single_road(length: float = 50.0, lane_type: str | None = None) -> str:
    """One straight two-way road: no cycle, so its strongly connected component is one short lane."""
    from scenariogeneration import xodr

    odr = xodr.OpenDrive("single")
    odr.add_road(xodr.create_road(xodr.Line(length), 1, 1, 1))
    odr.adjust_roads_and_lanes()
    text = _write(odr)
    if lane_type is not None:
        text = text.replace('type="driving"', f'type="{lane_type}"')
    return text


def constant_spiral_road() -> str:
    """A loop-free road whose middle geometry is a spiral with equal start and end curvature."""
    from scenariogeneration import xodr

    odr = xodr.OpenDrive("spiral")
    odr.add_road(xodr.create_road([xodr.Line(10), xodr.Spiral(-5e-10, -5e-10, 10), xodr.Line(10)], 1, 1, 1))
    odr.adjust_roads_and_lanes()
    return _write(odr)


#: case -> (file text or None for a missing file, text the error message must contain)
BAD_MAPS = {
    "missing": (None, "no such map file"),
    "not_xml": ("this is not < xml", "not XML"),
    "not_opendrive": ("<?xml version='1.0'?><osm version='0.6'><node id='1'/></osm>", "not <OpenDRIVE>"),
    "no_roads": ("<OpenDRIVE><header revMajor='1' revMinor='4'/></OpenDRIVE>", "no <road>"),
    "no_driving_lanes": (single_road(lane_type="sidewalk"), "no driving lanes"),
    "component_too_small": (single_road(), "strongly connected"),
}


def small_config(**sections):
    """A fast experiment config: 4 vehicles, requests for 20 s, 90 s cap; ``sections`` override per section,
    e.g. ``small_config(fleet={"vehicles": 2})``."""
    from lmmcodrive.config import ExperimentConfig, apply_overrides

    base = {
        "fleet": {"vehicles": 4},
        "demand": {"initial_requests": 4, "duration": 20.0, "wave_max": 2},
        "episode": {"episodes": [1], "time_cap": 90.0},
    }
    for name, values in sections.items():
        base.setdefault(name, {}).update(values)
    return apply_overrides(ExperimentConfig(), base)


def released_world(config, seed: int):
    """A ``World`` on ``config``'s map with the demand of ``seed`` and its first requests released (nothing
    assigned yet)."""
    import numpy as np

    from lmmcodrive.config import WorldConfig
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.sim.demand import generate_requests
    from lmmcodrive.sim.world import World

    sc = build_scenario(config)
    rng = np.random.default_rng(seed)
    requests = generate_requests(sc.points, sc.distances, rng, config.demand)
    world = World(sc.network, sc.router, WorldConfig.of(config), requests, rng, sc.points)
    world.release_requests()
    return world


def four_way_approaches(network, lane: str = "kerb"):
    """For one four-way junction of the built-in town: per incoming arm, a start 20 m before the junction and a goal
    20 m past it straight across, on the arm's kerb lane (``lane="kerb"``) or the lane next to the opposite
    direction (``"inner"``: on a junction of a two-lane and a four-lane road the four straight paths then cross on
    a square 3.5 m across)."""
    from lmmcodrive.geometry import wrap_to_pi

    segs = network.segments
    by_junction: dict[int, list] = {}
    for seg in segs:
        if seg.is_junction:
            continue
        for c in seg.successors:
            if segs[c].is_junction:
                by_junction.setdefault(segs[c].junction_id, []).append((seg, segs[c]))
    for pairs in by_junction.values():
        incoming: dict = {}
        for seg, _ in pairs:
            if lane == "kerb" and not seg.is_rightmost:
                continue
            best = incoming.get(seg.lane_id.road)
            if best is None or abs(seg.lane_id.lane) < abs(best.lane_id.lane):
                incoming[seg.lane_id.road] = seg
        if len(incoming) != 4:
            continue
        trips = []
        for seg in incoming.values():
            straight = min(
                (c for s, c in pairs if s is seg), key=lambda c: abs(float(wrap_to_pi(c.yaw[-1] - c.yaw[0])))
            )
            exit_lane = segs[straight.successors[0]]
            trips.append((seg.point_at(seg.length - 20.0), exit_lane.point_at(20.0)))
        return trips
    raise AssertionError("the built-in town has no four-way junction")
