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
from lmmcodrive.snapshot import STATUS_NAMES, WorldSnapshot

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


def decision_message(snap: WorldSnapshot, nearest: int | None = None) -> str:
    """Every vehicle, every pending request, and route distances from free vehicles to requests.

    With ``nearest``, the form for a large fleet, whose full text would not fit a prompt (at 100 CAVs and 100
    requests the full table alone has 10,000 entries): each vehicle on one short line, and for each request the
    driving distances of its ``nearest`` closest free vehicles only. Every free vehicle and every request is still
    listed, and any free vehicle may still take any request."""
    if nearest is not None:
        return _compact_decision(snap, nearest)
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


def _short_vehicle_line(snap: WorldSnapshot, i: int) -> str:
    """``V3 free (12.0, -5.1) 90 deg 4.0 m/s`` and, for a busy vehicle, where it is going."""
    x, y, yaw, v = snap.x[i]
    line = f"V{int(snap.vehicle_ids[i])} {STATUS_NAMES[int(snap.status[i])]} ({x:.0f}, {y:.0f}) "
    line += f"{round(math.degrees(yaw)) % 360} deg {v:.0f} m/s"
    if np.isfinite(snap.target_xy[i]).all():
        line += f" to pick up at ({snap.target_xy[i][0]:.0f}, {snap.target_xy[i][1]:.0f})"
    if np.isfinite(snap.destination_xy[i]).all():
        line += f" to D{int(snap.vehicle_ids[i])} ({snap.destination_xy[i][0]:.0f}, {snap.destination_xy[i][1]:.0f})"
    return line


def _compact_decision(snap: WorldSnapshot, nearest: int) -> str:
    free = np.flatnonzero(snap.status == 0)
    lines = [
        f"Time {snap.time:.1f} s. A large fleet: each vehicle on one line (id, state, position, heading, speed).",
        "",
        f"Free vehicles ({len(free)}):",
    ]
    lines += [_short_vehicle_line(snap, i) for i in free]
    busy = np.flatnonzero(snap.status != 0)
    lines += ["", f"Busy vehicles ({len(busy)}), not to be assigned:"]
    lines += [_short_vehicle_line(snap, i) for i in busy] or ["none."]
    lines += ["", f"Pending requests ({len(snap.request_ids)}), position and waiting time:"]
    lines += [
        f"R{int(r)} ({xy[0]:.0f}, {xy[1]:.0f}) {w:.0f} s"
        for r, xy, w in zip(snap.request_ids, snap.request_xy, snap.request_wait, strict=True)
    ] or ["none."]
    if snap.free_distance is not None and len(free) and len(snap.request_ids):
        k = min(nearest, len(free))
        lines += ["", f"Driving distance [m] to each pending request from its {k} nearest free vehicles:"]
        d = np.where(np.isfinite(snap.free_distance), snap.free_distance, np.inf)
        for col, rid in enumerate(snap.request_ids):
            order = np.argsort(d[:, col], kind="stable")[:k]
            near = [
                f"V{int(snap.vehicle_ids[free[row]])} {d[row, col]:.0f}" for row in order if np.isfinite(d[row, col])
            ]
            lines.append(f"R{int(rid)}: " + (", ".join(near) if near else "no free vehicle can reach it"))
    return "\n".join(lines)


def grouping_message(snap: WorldSnapshot, horizon: float, compact: bool = False) -> str:
    """Every vehicle that plans this round, where its path leads within ``horizon`` [s], and the closest other
    vehicles (centre distances), for graph evolution; ``compact``: the same on one short line per vehicle (a large
    fleet), the neighbours within 30 m only."""
    lines = [f"Time {snap.time:.1f} s. Planning horizon {horizon:.1f} s.", "", f"Vehicles ({len(snap.x)}):"]
    centres = snap.centres
    for i in range(len(snap.x)):
        line = _short_vehicle_line(snap, i) if compact else _vehicle_line(snap, i)[:-1]
        if snap.planned_xy is not None and len(snap.planned_xy[i]):
            end = snap.planned_xy[i][-1]
            line += (
                f", path to ({end[0]:.0f}, {end[1]:.0f})"
                if compact
                else (f", path ahead ends at ({end[0]:.1f}, {end[1]:.1f})")
            )
        if len(snap.x) > 1:
            d = np.linalg.norm(centres - centres[i], axis=1)
            d[i] = np.inf
            near = [j for j in np.argsort(d)[:3] if np.isfinite(d[j]) and (not compact or d[j] <= 30.0)]
            if near or not compact:
                line += "; nearest: " + ", ".join(f"V{int(snap.vehicle_ids[j])} {d[j]:.0f} m" for j in near)
        lines.append(line + ("" if compact else "."))
    return "\n".join(lines)
