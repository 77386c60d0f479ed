"""Load OpenDRIVE maps through CARLA's map engine (``carla.Map(name, xodr_text)``, no server needed).

This module and ``town.py`` are the only places that import carla. Everything leaves here as plain project data
(``RoadNetwork``, ``LaneSegment``): the CARLA frame (left-handed, y down, yaw in degrees clockwise) is converted to
the project frame (right-handed, x east, y north, yaw in radians counter-clockwise) by ``_pose``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import networkx as nx
import numpy as np

from lmmcodrive.errors import MapError
from lmmcodrive.geometry import arc_length
from lmmcodrive.maps.network import LaneId, LaneSegment, Marking, RoadNetwork

log = logging.getLogger(__name__)

#: A component shorter than this cannot serve trips [m].
MIN_COMPONENT_LENGTH = 500.0
#: Lane changes are allowed between segments at least this long [m]: room for a transition of up to 25 m (CARLA's
#: agent) plus a few metres (Lanelet2 asks for about 10 m of lane at the least).
LANE_CHANGE_MIN_LENGTH = 30.0

_NEVER_CROSS = {"Solid", "SolidSolid", "Curb", "Grass"}


def read_xodr(path: str | Path) -> str:
    """Read an ``.xodr`` file as text; ``MapError`` naming the file if it is missing or unreadable."""
    path = Path(path)
    if path.is_dir():
        raise MapError(f"{path}: a directory, not a map file (name an .xodr file, or set LMMCODRIVE_MAPS to it)")
    if not path.is_file():
        raise MapError(f"{path}: no such map file")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise MapError(f"{path}: not a text file (an OpenDRIVE map is XML text)") from None
    except OSError as exc:
        raise MapError(f"{path}: cannot read map file ({exc.strerror or exc})") from None


def validate_xodr(text: str, source: str) -> None:
    """Check that ``text`` is XML whose root is ``<OpenDRIVE>`` with at least one ``<road>``.

    carla.Map accepts any XML silently and returns an empty map, so the check happens here.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise MapError(f"{source}: not XML ({exc})") from exc
    if root.tag != "OpenDRIVE":
        raise MapError(f"{source}: XML root is <{root.tag}>, not <OpenDRIVE>; is this an OpenDRIVE map?")
    if root.find("road") is None:
        raise MapError(f"{source}: OpenDRIVE file has no <road> elements")


@contextlib.contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """Capture what carla's C++ core writes to file descriptor 2 and hand it to logging instead."""
    lines: list[str] = []
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = os.dup(2)
        os.dup2(tmp.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            lines.extend(tmp.read().decode("utf-8", "replace").splitlines())
            for line in lines:
                log.debug("carla: %s", line)


def _carla_map(text: str, name: str, source: str):
    import carla  # the map engine; imported lazily so that importing lmmcodrive stays cheap

    with _captured_stderr() as messages:
        try:
            cmap = carla.Map(name, text)
        except RuntimeError as exc:
            detail = next((m for m in messages if m.startswith("ERROR")), str(exc))
            raise MapError(f"{source}: carla cannot build a map from it ({detail})") from exc
    return cmap


def _pose(wp) -> tuple[float, float, float]:
    loc, rot = wp.transform.location, wp.transform.rotation
    return loc.x, -loc.y, -np.deg2rad(rot.yaw)


def _key(wp) -> LaneId:
    return LaneId(int(wp.road_id), int(wp.section_id), int(wp.lane_id))


def _trace(start, step: float) -> list:
    """Waypoints from ``start`` to the end of its lane segment, about ``step`` [m] apart.

    ``next_until_lane_end`` follows a lane across lane-section boundaries into its successor in the next section
    (Town04: a 52 m lane ran on into the 2 m lane after it, which is a segment of its own, so routes went over those
    2 m twice, backwards once). Only the waypoints of the start's own (road, section, lane) are kept.
    """
    key = _key(start)
    try:
        return [start, *(wp for wp in start.next_until_lane_end(step) if _key(wp) == key)]
    except RuntimeError:  # carla's "distance > 0.0" where the lane narrows to nothing in a later section
        pass
    out, wp = [start], start
    for _ in range(100_000):  # step by step within the segment (a guard, not a limit any map reaches)
        try:
            ahead = [w for w in wp.next(step) if _key(w) == key]
        except RuntimeError:
            break
        if not ahead or ahead[0].s == wp.s:
            break
        wp = ahead[0]
        out.append(wp)
    return out


def _neighbour(wp, side: str, keys: dict[LaneId, int]) -> tuple[int, bool]:
    """(index of the same-direction driving lane on ``side`` or -1, whether changing into it is permitted)."""
    other = wp.get_left_lane() if side == "left" else wp.get_right_lane()
    if other is None or str(other.lane_type) != "Driving" or (other.lane_id > 0) != (wp.lane_id > 0):
        return -1, False
    index = keys.get(_key(other), -1)
    marking = wp.left_lane_marking if side == "left" else wp.right_lane_marking
    allowed = str(wp.lane_change) in ("Both", "Left" if side == "left" else "Right")
    return index, index >= 0 and allowed and str(marking.type) not in _NEVER_CROSS


def _segment(index: int, wps: list, successors: tuple[int, ...], keys: dict[LaneId, int]) -> LaneSegment:
    pose = np.array([_pose(w) for w in wps])
    if not np.isfinite(pose).all():
        lane = _key(wps[0])
        raise MapError(
            f"road {lane.road} lane {lane.lane}: the map engine returned non-finite coordinates "
            "(a spiral whose start and end curvature are equal can cause this)"
        )
    keep = np.concatenate(([True], np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1) > 1e-3))
    if keep.sum() == 1 and len(wps) > 1:
        keep[-1] = True  # a lane of (nearly) zero length keeps both ends
    wps = [w for w, k in zip(wps, keep, strict=True) if k]
    pose = pose[keep]
    xy = pose[:, :2]
    mid = wps[len(wps) // 2]
    left, left_ok = _neighbour(mid, "left", keys)
    right, right_ok = _neighbour(mid, "right", keys)
    return LaneSegment(
        index=index,
        lane_id=_key(wps[0]),
        xy=xy,
        yaw=np.unwrap(pose[:, 2]),
        s=arc_length(xy),
        width=np.array([w.lane_width for w in wps]),
        left=Marking(str(mid.left_lane_marking.type), str(mid.left_lane_marking.color)),
        right=Marking(str(mid.right_lane_marking.type), str(mid.right_lane_marking.color)),
        is_junction=bool(mid.is_junction),
        junction_id=int(mid.junction_id) if mid.is_junction else -1,
        successors=successors,
        left_neighbour=left if left_ok else -1,
        right_neighbour=right if right_ok else -1,
        is_rightmost=right < 0,
        z=np.array([w.transform.location.z for w in wps]),
    )


def lane_graph(segments: tuple[LaneSegment, ...]) -> nx.DiGraph:
    """The lane graph: ``follow`` edges ``u -> v`` (weight ``length(u)`` [m]) where ``v`` continues ``u``, and
    ``change`` edges to the left and right neighbour where a lane change is permitted (the marking is crossable and
    the map allows it), outside junctions, between segments at least ``LANE_CHANGE_MIN_LENGTH`` long. A change edge
    keeps the progress along the road: its weight is ``routing.lane_change_cost``, set by the router."""
    graph = nx.DiGraph()
    graph.add_nodes_from(range(len(segments)))
    for seg in segments:
        graph.add_edges_from((seg.index, j, {"weight": seg.length, "kind": "follow"}) for j in seg.successors)
    for seg in segments:
        for j in (seg.left_neighbour, seg.right_neighbour):
            if j < 0 or seg.is_junction or graph.has_edge(seg.index, j):
                continue
            other = segments[j]
            if not other.is_junction and min(seg.length, other.length) >= LANE_CHANGE_MIN_LENGTH:
                graph.add_edge(seg.index, j, weight=0.0, kind="change")
    return graph


def network_from_xodr(
    text: str,
    name: str,
    source: str,
    *,
    step: float = 1.0,
    min_component_length: float = MIN_COMPONENT_LENGTH,
) -> RoadNetwork:
    """Build a ``RoadNetwork`` from OpenDRIVE text.

    Args:
        text: the OpenDRIVE XML.
        name: map name; source: where it came from (used in error messages).
        step: centreline sampling step [m].
        min_component_length: smallest acceptable strongly connected component [m].
    """
    validate_xodr(text, source)
    cmap = _carla_map(text, name, source)
    topology = cmap.get_topology()
    starts: dict[LaneId, object] = {}
    for a, b in topology:
        starts.setdefault(_key(a), a)
        starts.setdefault(_key(b), b)
    if not starts:
        driving = sum(1 for lane in ET.fromstring(text).iter("lane") if lane.get("type") == "driving")
        if driving:
            raise MapError(
                f"{source}: its {driving} driving lane{'s' if driving > 1 else ''} continue into no other lane "
                "(the lane graph is empty: roads need links, or junctions, between them to be driven)"
            )
        raise MapError(f'{source}: the map has no driving lanes (no <lane type="driving">)')
    keys = {k: i for i, k in enumerate(starts)}
    succ: dict[int, list[int]] = {i: [] for i in keys.values()}
    for a, b in topology:
        if keys[_key(b)] not in succ[keys[_key(a)]]:
            succ[keys[_key(a)]].append(keys[_key(b)])
    try:
        segments = tuple(_segment(keys[k], _trace(wp, step), tuple(succ[keys[k]]), keys) for k, wp in starts.items())
    except MapError as exc:
        raise MapError(f"{source}: {exc}") from None
    graph = lane_graph(segments)
    component = frozenset(max(nx.strongly_connected_components(graph), key=len))
    follow = graph.edge_subgraph([(u, v) for u, v, k in graph.edges(data="kind") if k == "follow"])
    in_lane = max(nx.strongly_connected_components(follow), key=len) if follow.number_of_edges() else set()
    network = RoadNetwork(
        name=name,
        source=source,
        segments=segments,
        graph=graph,
        component=component,
        component_without_changes=frozenset(in_lane),
    )
    if not network.component_length >= min_component_length:
        raise MapError(
            f"{source}: largest strongly connected part of the lane graph is only "
            f"{network.component_length:.0f} m of lanes ({len(component)} segments); "
            f"at least {min_component_length:.0f} m are needed to serve trips"
        )
    log.info("loaded %s: %s", source, network.summary())
    return network
