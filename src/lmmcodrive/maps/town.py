"""The built-in default town, generated as OpenDRIVE by project code (with the ``scenariogeneration`` writer).

Layout: a grid of ``columns x rows`` junction sites ``block`` metres apart. The four corner sites are rounded
corners (one road with a 90-degree arc), the other border sites are T junctions and the inner sites four-way
junctions. Every road is two-way with one lane per direction, except the roads of row ``wide_row``, which have two
lanes per direction with a broken line between them and a double solid centre line; their outer lanes turn right
into, and are entered by right turns from, the one-lane roads. The default (4 x 3, 130 m blocks) has 8 junctions
(6 T, 2 four-way) and about 6.3 km of driving lanes, strongly connected. The output is deterministic.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lmmcodrive.errors import ConfigError
from lmmcodrive.files import user_cache_dir, write_text

log = logging.getLogger(__name__)

#: Name under which the built-in town is known to ``--map``.
BUILTIN_TOWN = "gridtown"

# Compass arms of a junction: unit vector of the road leaving the junction on that side.
_ARM = {"E": (1, 0), "W": (-1, 0), "N": (0, 1), "S": (0, -1)}


@dataclass(frozen=True)
class TownSpec:
    """Parameters of the generated grid town.

    Attributes:
        columns, rows: junction sites across and up (each >= 3 and >= 2).
        block: distance between neighbouring junction centres [m].
        junction_radius: distance from a junction centre to where its roads begin [m].
        corner_radius: radius of the rounded corners [m].
        lane_width: width of every lane [m].
        wide_row: index of the row whose roads have two lanes per direction (-1: none).
        kerb_turns: the outer lanes of the wide roads turn right into, and are entered by right turns from, the
            one-lane roads (false: junctions connect only their inner lanes, so an outer lane is entered and left
            only by lane changes, as turn lanes and lanes that open after a junction are on real maps).
    """

    columns: int = 4
    rows: int = 3
    block: float = 130.0
    junction_radius: float = 18.0
    corner_radius: float = 15.0
    lane_width: float = 3.5
    wide_row: int = 1
    kerb_turns: bool = True


def _mark(kind: str):
    from scenariogeneration import xodr

    types = {"solid": xodr.RoadMarkType.solid, "double": xodr.RoadMarkType.solid_solid}
    return xodr.RoadMark(types[kind], 0.15, color=xodr.RoadMarkColor.yellow)


def _road(geometry, road_id: int, lanes: int, spec: TownSpec):
    from scenariogeneration import xodr

    centre = _mark("double" if lanes > 1 else "solid")
    return xodr.create_road(geometry, road_id, lanes, lanes, center_road_mark=centre, lane_width=spec.lane_width)


def _build_roads(spec: TownSpec):
    """Create the roads; return ``{site: [(road, arm, contact)]}`` for the junction sites."""
    from scenariogeneration import xodr

    cols, rows = spec.columns, spec.rows
    corners = {(0, 0), (cols - 1, 0), (0, rows - 1), (cols - 1, rows - 1)}
    arms: dict[tuple[int, int], list] = {}
    roads = []

    def add(road, start, start_arm, end, end_arm):
        roads.append(road)
        arms.setdefault(start, []).append((road, start_arm, "predecessor"))
        arms.setdefault(end, []).append((road, end_arm, "successor"))

    straight = spec.block - 2 * spec.junction_radius
    for j in range(rows):
        lanes = 2 if j == spec.wide_row else 1
        for i in range(cols - 1):
            if {(i, j), (i + 1, j)} & corners:
                continue
            add(_road(xodr.Line(straight), len(roads) + 1, lanes, spec), (i, j), "E", (i + 1, j), "W")
    for i in range(cols):
        for j in range(rows - 1):
            if {(i, j), (i, j + 1)} & corners:
                continue
            add(_road(xodr.Line(straight), len(roads) + 1, 1, spec), (i, j), "N", (i, j + 1), "S")
    leg = spec.block - spec.junction_radius - spec.corner_radius
    for ci, cj in sorted(corners):
        dx, dy = (-1 if ci == 0 else 1), (1 if cj == 0 else -1)
        curvature = np.sign(dx * dy) / spec.corner_radius  # left turn when (dx, 0) x (0, dy) > 0
        geometry = [xodr.Line(leg), xodr.Arc(curvature, angle=np.pi / 2), xodr.Line(leg)]
        lanes = 2 if cj == spec.wide_row else 1
        start, end = (1 if ci == 0 else cols - 2, cj), (ci, 1 if cj == 0 else rows - 2)
        add(_road(geometry, len(roads) + 1, lanes, spec), start, "W" if ci == 0 else "E", end, "S" if cj == 0 else "N")
    return roads, arms


def _lanes_per_direction(road) -> int:
    return len(road.lanes.lanesections[0].rightlanes)


def _incoming(contact: str, k: int) -> int:
    """Lane id ``+-k`` that drives into the junction (right lanes drive along s, so they arrive at the end)."""
    return k if contact == "predecessor" else -k


def _junction(index: int, site, lst: list, spec: TownSpec):
    from scenariogeneration import xodr

    jid = 1000 + index
    creator = xodr.CommonJunctionCreator(jid, f"junction_{site[0]}_{site[1]}", startnum=10 * jid)
    r = spec.junction_radius
    local = {"E": (r, 0.0, np.pi), "W": (-r, 0.0, 0.0), "N": (0.0, r, -np.pi / 2), "S": (0.0, -r, np.pi / 2)}
    for road, arm, contact in lst:
        creator.add_incoming_road_cartesian_geometry(road, *local[arm], contact)
    for a in range(len(lst)):
        for b in range(a + 1, len(lst)):
            creator.add_connection(lst[a][0].id, lst[b][0].id)
    # Outer lanes of a wide road: right turns to and from the narrower roads.
    for road_a, arm_a, contact_a in lst:
        for road_b, arm_b, contact_b in lst:
            na, nb = _lanes_per_direction(road_a), _lanes_per_direction(road_b)
            if road_a is road_b or na == nb or not spec.kerb_turns:
                continue
            travel, leave = (-_ARM[arm_a][0], -_ARM[arm_a][1]), _ARM[arm_b]
            if travel[0] * leave[1] - travel[1] * leave[0] < 0:  # clockwise = right turn
                creator.add_connection(road_a.id, road_b.id, _incoming(contact_a, na), -_incoming(contact_b, nb))
    return creator


def _simplify_spirals(root: ET.Element) -> None:
    """Rewrite spirals of constant curvature as lines or arcs.

    The writer emits such spirals for straight junction connectors, and carla's map engine evaluates a spiral
    whose start and end curvature are equal as NaN.
    """
    for geometry in root.iter("geometry"):
        spiral = geometry.find("spiral")
        if spiral is None:
            continue
        k0, k1 = float(spiral.get("curvStart")), float(spiral.get("curvEnd"))
        if abs(k1 - k0) > 1e-6:
            continue
        geometry.remove(spiral)
        k = 0.5 * (k0 + k1)
        if abs(k) < 1e-6:
            ET.SubElement(geometry, "line")
        else:
            ET.SubElement(geometry, "arc", curvature=repr(k))


@functools.lru_cache(maxsize=4)
def generate_town(spec: TownSpec = TownSpec()) -> str:
    """OpenDRIVE text of the grid town described by ``spec`` (deterministic: same spec, same bytes)."""
    from scenariogeneration import xodr

    if spec.columns < 3 or spec.rows < 2:
        raise ValueError("the grid town needs at least 3 columns and 2 rows of junction sites")
    odr = xodr.OpenDrive(BUILTIN_TOWN, geo_reference="+proj=tmerc +lat_0=0 +lon_0=0 +units=m")
    roads, arms = _build_roads(spec)
    for road in roads:
        odr.add_road(road)
    for index, (site, lst) in enumerate(sorted(arms.items())):
        odr.add_junction_creator(_junction(index, site, lst, spec))
    return finish_xodr(odr)


def town_text(spec: TownSpec = TownSpec()) -> str:
    """``generate_town(spec)``, kept in the user's cache (``files.user_cache_dir() / "towns"``) after the first
    call: writing the town takes about a second (the writer's import and its road geometry), reading it back a
    millisecond, and every process of a run loads the map. The file's name is a hash of the spec, of this module's
    source and of the writer's version, so an edited generator or another ``scenariogeneration`` writes a new file.
    A cache that cannot be written is said once and the town generated in each process."""
    path = _cached_town_path(spec)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        text = ""
    if text.rstrip().endswith("</OpenDRIVE>"):  # written whole (files.write_text), never a torn file
        return text
    text = generate_town(spec)
    try:
        write_text(path, text)
    except (ConfigError, OSError) as exc:  # the town is still generated, only not kept
        if str(path) not in _UNWRITABLE:
            log.warning("the generated town is not kept in %s (%s); it is generated in each process", path, exc)
        _UNWRITABLE.add(str(path))
    return text


_UNWRITABLE: set[str] = set()  # cache files this process could not write (each said once)


def _cached_town_path(spec: TownSpec) -> Path:
    try:
        writer = importlib.metadata.version("scenariogeneration")
    except importlib.metadata.PackageNotFoundError:
        writer = "?"
    blob = repr(spec).encode() + Path(__file__).read_bytes() + writer.encode()
    return user_cache_dir() / "towns" / f"{BUILTIN_TOWN}-{hashlib.sha256(blob).hexdigest()[:20]}.xodr"


def finish_xodr(odr) -> str:
    """The OpenDRIVE text of a ``scenariogeneration`` town whose roads and junctions are all added: roads placed,
    a fixed date (same spec, same bytes), spirals carla cannot evaluate rewritten (``_simplify_spirals``)."""
    odr.adjust_roads_and_lanes()
    root = odr.get_element()
    root.find("header").set("date", "2024-01-01T00:00:00")
    _simplify_spirals(root)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode", xml_declaration=True)
