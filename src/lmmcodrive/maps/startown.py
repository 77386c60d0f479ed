"""A non-grid generated town (with the ``scenariogeneration`` writer, as ``maps.town``): a star and a ring.

A junction of ``arms`` spokes sits at the centre; each spoke runs out to a three-arm junction on a ring of radius
``radius``, and ring roads join neighbouring outer junctions. At an outer junction the spoke meets the two ring
roads at sharp angles (54 degrees with five arms: ``90 - 180 / arms``), a Y-junction. Each spoke has two lanes per
direction at the centre and one at the ring (``LaneDef``: the outer lane of each direction opens or ends along the
spoke), so lanes there are entered or left only by lane changes. Every road is two-way; the town is strongly
connected. The output is deterministic. Used by ``benchmarks/towns.py --generated`` and the tests, never by
default.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from lmmcodrive.maps.town import finish_xodr


@dataclass(frozen=True)
class StarTownSpec:
    """Parameters of the star town.

    Attributes:
        arms: spokes of the centre junction (5 or 6 make the point: more arms than a grid has).
        radius: distance from the centre to the outer junctions [m].
        junction_radius: distance from a junction's centre to where its roads begin [m].
        lane_width: width of every lane [m].
        taper: length over which a spoke's second lane opens or ends [m].
    """

    arms: int = 5
    radius: float = 170.0
    junction_radius: float = 20.0
    lane_width: float = 3.5
    taper: float = 40.0


@functools.lru_cache(maxsize=4)
def generate_star_town(spec: StarTownSpec = StarTownSpec()) -> str:
    """OpenDRIVE text of the star town described by ``spec`` (deterministic: same spec, same bytes)."""
    from scenariogeneration import xodr

    if spec.arms < 3:
        raise ValueError("the star town needs at least 3 arms")
    n, r, jr = spec.arms, spec.radius, spec.junction_radius
    odr = xodr.OpenDrive("startown", geo_reference="+proj=tmerc +lat_0=0 +lon_0=0 +units=m")
    angle = [2 * math.pi * k / n + math.pi / 2 for k in range(n)]
    centres = [(r * math.cos(a), r * math.sin(a)) for a in angle]
    arms: dict[int, list] = {k: [] for k in range(-1, n)}  # junction -> [(road, direction angle, contact)]
    roads = []

    def add(road, a: int, a_angle: float, b: int, b_angle: float) -> None:
        roads.append(road)
        arms[a].append((road, a_angle, "predecessor"))
        arms[b].append((road, b_angle, "successor"))

    spoke = r - 2 * jr
    half = 0.5 * spoke
    for k in range(n):  # centre (junction -1) -> outer k: two lanes per direction at the centre, one at the ring
        # counts along s (centre to ring), for both directions; the outer lane (2) of each opens or ends
        taper = [xodr.LaneDef(half - 0.5 * spec.taper, half + 0.5 * spec.taper, 2, 1, 2)]
        road = xodr.create_road(xodr.Line(spoke), len(roads) + 1, left_lanes=taper, right_lanes=list(taper),
                                lane_width=spec.lane_width)  # fmt: skip
        add(road, -1, angle[k], k, angle[k] + math.pi)
    for k in range(n):  # ring road outer k -> outer k + 1
        m = (k + 1) % n
        (xa, ya), (xb, yb) = centres[k], centres[m]
        heading = math.atan2(yb - ya, xb - xa)
        length = math.hypot(xb - xa, yb - ya) - 2 * jr
        road = xodr.create_road(xodr.Line(length), len(roads) + 1, 1, 1, lane_width=spec.lane_width)
        add(road, k, heading, m, heading + math.pi)
    for index, (site, lst) in enumerate(sorted(arms.items())):
        jid = 1000 + index
        creator = xodr.CommonJunctionCreator(jid, f"junction_{site}", startnum=10 * jid)
        for road, direction, contact in lst:
            # local frame of the junction: the road begins jr along ``direction`` and points away from the centre
            creator.add_incoming_road_cartesian_geometry(
                road, jr * math.cos(direction), jr * math.sin(direction), direction + math.pi, contact
            )
        for a in range(len(lst)):
            for b in range(a + 1, len(lst)):
                creator.add_connection(lst[a][0].id, lst[b][0].id)
        odr.add_junction_creator(creator)
    for road in roads:
        odr.add_road(road)
    return finish_xodr(odr)
