"""Supplementary text for the LMM (DESIGN §6): a system message about the environment and the image, and a
per-decision message listing every vehicle and pending request with route distances.

Ids are written exactly as the image labels them (``V3``, ``R12``, ``D3``). Angles are given in degrees and speeds
in m/s here, at the edge; positions in metres in the map frame (x east, y north). The output is a pure function of
the snapshot: the same snapshot gives the same text.
"""

from __future__ import annotations

import math

import numpy as np

from lmmcodrive.maps.network import RoadNetwork
from lmmcodrive.sim.snapshot import STATUS_NAMES, WorldSnapshot

_MARKINGS = (
    "Lane markings: a solid line must not be crossed; a broken line may be crossed to change lanes; a double "
    "solid line separates opposite directions and must never be crossed. Yellow lines separate opposite "
    "directions, white lines separate lanes of the same direction or mark the road edge."
)


def describe_layout(network: RoadNetwork) -> str:
    """One paragraph about the map: size, lanes, junctions, extent."""
    s = network.summary()
    xmin, ymin, xmax, ymax = network.bounds
    two_lane = sum(1 for seg in network.segments if not seg.is_junction and not seg.is_rightmost)
    return (
        f"The map '{s['map']}' spans x from {xmin:.0f} to {xmax:.0f} m and y from {ymin:.0f} to {ymax:.0f} m. "
        f"It has {s['component_lane_km']:.1f} km of drivable lanes in {s['component_segments']} lane segments and "
        f"{s['junctions']} junctions; roads are two-way"
        + (", and some roads have two lanes per direction." if two_lane else ", one lane per direction.")
    )


def system_message(network: RoadNetwork, variant: str = "schedule") -> str:
    """The system message: environment, the image's colour code, units, and the task."""
    task = (
        "Task: assign pending requests to free vehicles so that passengers are picked up and delivered quickly. "
        "Only free vehicles may be assigned, each to at most one request, and each request to at most one vehicle. "
        'Answer with JSON: {"assignments": [{"request": "R<id>", "vehicle": "V<id>"}, ...]}.'
        if variant == "schedule"
        else "Task: list the groups of vehicles that may collide within the planning horizon, as JSON: "
        '{"groups": [["V<id>", ...], ...]}. Vehicles in no group plan alone.'
    )
    image = (
        "The image is a bird's-eye view with north up and east to the right. Grey areas are roads, lighter grey "
        "areas are junctions, thin blue lines are lane centrelines. Each vehicle (CAV) is a rectangle labelled "
        "V<id> with a black line pointing to its front: green = free, blue = assigned (driving to a pick-up), "
        "yellow = occupied (carrying a passenger). "
        + (
            "Red squares labelled R<id> are pending requests (passengers waiting at the kerb). A blue outlined "
            "square is the pick-up point of an assigned vehicle; a yellow diamond labelled D<id> is the "
            "destination of occupied vehicle V<id>. "
            if variant == "schedule"
            else "White lines show each vehicle's planned path and heading. "
        )
        + "A legend is drawn in the lower-left corner."
    )
    return "\n".join(
        [
            "You are the dispatcher of an autonomous mobility-on-demand fleet of cooperative autonomous vehicles.",
            "Traffic drives on the right-hand side of the road (right-hand traffic). " + _MARKINGS,
            describe_layout(network),
            image,
            "Units: positions and distances in metres, headings in degrees counter-clockwise from east, speeds in "
            "m/s, times in seconds. Distances between vehicles and requests are driving distances along the roads, "
            "which can be much longer than straight lines.",
            task,
        ]
    )


def _compass(deg: float) -> str:
    names = ["east", "north-east", "north", "north-west", "west", "south-west", "south", "south-east"]
    return names[int(((deg % 360) + 22.5) // 45) % 8]


def _vehicle_line(snap: WorldSnapshot, i: int) -> str:
    x, y, yaw, v = snap.x[i]
    deg = round(math.degrees(yaw)) % 360
    road, _, lane = (int(k) for k in snap.lanes[i])
    side = "right" if lane < 0 else "left"
    line = (
        f"V{int(snap.vehicle_ids[i])}: {STATUS_NAMES[int(snap.status[i])]}, at ({x:.1f}, {y:.1f}), heading "
        f"{deg} deg ({_compass(deg)}), speed {v:.1f} m/s, road {road} lane {lane} ({side} of the road's "
        f"reference line)"
    )
    if np.isfinite(snap.target_xy[i]).all():
        line += f", going to pick up at ({snap.target_xy[i][0]:.1f}, {snap.target_xy[i][1]:.1f})"
    if np.isfinite(snap.destination_xy[i]).all():
        line += (
            f", destination D{int(snap.vehicle_ids[i])} at ({snap.destination_xy[i][0]:.1f}, "
            f"{snap.destination_xy[i][1]:.1f})"
        )
    return line + "."


def decision_message(snap: WorldSnapshot) -> str:
    """Every vehicle, every pending request, and route distances from free vehicles to requests."""
    lines = [f"Time {snap.time:.1f} s.", "", f"Vehicles ({len(snap.x)}):"]
    lines += [_vehicle_line(snap, i) for i in range(len(snap.x))]
    lines += ["", f"Pending requests ({len(snap.request_ids)}):"]
    for rid, xy, wait in zip(snap.request_ids, snap.request_xy, snap.request_wait, strict=True):
        lines.append(f"R{int(rid)}: at ({xy[0]:.1f}, {xy[1]:.1f}), waiting {wait:.0f} s.")
    if len(snap.request_ids) == 0:
        lines.append("none.")
    free = np.flatnonzero(snap.status == 0)
    if snap.free_distance is not None and len(free) and len(snap.request_ids):
        lines += ["", "Driving distance [m] from each free vehicle to each pending request:"]
        header = "      " + " ".join(f"{'R' + str(int(r)):>7}" for r in snap.request_ids)
        lines.append(header)
        for row, i in enumerate(free):
            cells = " ".join(f"{d:7.0f}" if np.isfinite(d) else "    n/a" for d in snap.free_distance[row])
            lines.append(f"{'V' + str(int(snap.vehicle_ids[i])):<6}{cells}")
    return "\n".join(lines)


def grouping_message(snap: WorldSnapshot, horizon: float) -> str:
    """Every vehicle that plans this round, where its path leads within ``horizon`` [s], and the closest other
    vehicles (centre distances), for graph evolution."""
    lines = [f"Time {snap.time:.1f} s. Planning horizon {horizon:.1f} s.", "", f"Vehicles ({len(snap.x)}):"]
    centres = snap.centres
    for i in range(len(snap.x)):
        line = _vehicle_line(snap, i)[:-1]
        if snap.planned_xy is not None and len(snap.planned_xy[i]):
            end = snap.planned_xy[i][-1]
            line += f", path ahead ends at ({end[0]:.1f}, {end[1]:.1f})"
        if len(snap.x) > 1:
            d = np.linalg.norm(centres - centres[i], axis=1)
            d[i] = np.inf
            near = np.argsort(d)[:3]
            line += "; nearest: " + ", ".join(
                f"V{int(snap.vehicle_ids[j])} {d[j]:.0f} m" for j in near if np.isfinite(d[j])
            )
        lines.append(line + ".")
    return "\n".join(lines)
