"""The road network as plain project data: lane segments, their lane graph, and its strongly connected core.

Nothing here knows about carla. A ``LaneSegment`` is one lane of one lane section of one road, traced along its
driving direction; the lane graph has an edge ``u -> v`` wherever a vehicle at the end of ``u`` can continue into
``v``. Routing, sampling of spawn and request points and drawing all use these records.

Frame: right-handed, x east, y north [m]; yaw counter-clockwise from +x [rad]. (CARLA's own frame is left-handed,
y flipped; ``opendrive.py`` converts at the boundary.)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import networkx as nx
import numba as nb
import numpy as np

from lmmcodrive.errors import MapError
from lmmcodrive.jit import JIT

#: Two cars whose roads lie at least this far apart in height [m] never meet: one crosses a bridge over the other's
#: road (Town04's road 39 runs 11 m over road 47). Cars on one road, up a 15 % grade, are 1.5 m apart over 10 m.
LEVEL_APART = 3.0


class LaneId(NamedTuple):
    """OpenDRIVE identity of a lane segment: road id, lane-section index, lane id (negative = right of centre)."""

    road: int
    section: int
    lane: int


@dataclass(frozen=True)
class Marking:
    """A lane marking on one side of a lane, as the map states it (e.g. ``Solid``/``Broken``/``SolidSolid``)."""

    type: str
    color: str

    @property
    def crossable(self) -> bool:
        """True when the marking, seen from this lane, allows crossing (broken on this side)."""
        return self.type in ("Broken", "BrokenBroken", "BrokenSolid", "NONE")


class LanePoint(NamedTuple):
    """A point on a lane centreline: segment index, distance along it [m], position [m], heading [rad]."""

    segment: int
    s: float
    x: float
    y: float
    yaw: float

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])


@dataclass(frozen=True, eq=False)
class LaneSegment:
    """One driving lane segment, traced along its driving direction.

    Attributes:
        index: position in ``RoadNetwork.segments``.
        lane_id: OpenDRIVE identity.
        xy: centreline ``(K, 2)`` [m], at about the map's sampling step.
        yaw: heading ``(K,)`` [rad], unwrapped along the segment.
        s: cumulative length ``(K,)`` [m] from the segment start.
        width: lane width ``(K,)`` [m].
        left, right: markings on the left and right side (relative to the driving direction), sampled mid-segment.
        is_junction: whether the segment lies inside a junction; ``junction_id`` is -1 otherwise.
        successors: indices of the segments reachable from the end of this one.
        left_neighbour, right_neighbour: index of the adjacent same-direction driving lane a vehicle may change
            into (marking crossable and the map permits it), else -1.
        is_rightmost: no same-direction driving lane to the right: the kerb lane, where passengers wait.
        z: the centreline's height ``(K,)`` [m] (None: 0 all along): a bridge and the road under it cross in
            ``xy`` but never meet (``LEVEL_APART``).
    """

    index: int
    lane_id: LaneId
    xy: np.ndarray
    yaw: np.ndarray
    s: np.ndarray
    width: np.ndarray
    left: Marking
    right: Marking
    is_junction: bool
    junction_id: int
    successors: tuple[int, ...]
    left_neighbour: int = -1
    right_neighbour: int = -1
    is_rightmost: bool = True
    z: np.ndarray | None = None

    @property
    def length(self) -> float:
        """Length of the centreline [m]."""
        return float(self.s[-1])

    @cached_property
    def corridor(self) -> np.ndarray:
        """Lateral positions ``(K, 2)`` [m] of the right and left lane edge relative to the centreline points."""
        half = 0.5 * self.width
        return np.stack((-half, half), axis=1)

    def boundaries(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right lane edges ``(K, 2)`` each [m], relative to the driving direction."""
        normal = np.column_stack((-np.sin(self.yaw), np.cos(self.yaw))) * (0.5 * self.width)[:, None]
        return self.xy + normal, self.xy - normal

    def point_at(self, s: float) -> LanePoint:
        """The centreline point ``s`` metres from the segment start (clamped to the segment)."""
        s = min(max(float(s), 0.0), self.length)
        x = float(np.interp(s, self.s, self.xy[:, 0]))
        y = float(np.interp(s, self.s, self.xy[:, 1]))
        return LanePoint(self.index, s, x, y, float(np.interp(s, self.s, self.yaw)))


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """All driving lane segments of a map, the lane graph, and its largest strongly connected component.

    Attributes:
        name: map name (file stem or built-in name).
        source: where the map came from (a path, or ``builtin:<name>``).
        segments: every driving lane segment of the map.
        graph: ``networkx.DiGraph`` over segment indices: ``kind="follow"`` edges ``u -> v`` (``weight =
            length(u)`` [m]) where ``v`` continues ``u``, ``kind="change"`` edges to a neighbour lane (see
            ``maps.opendrive.lane_graph``).
        component: indices of the largest strongly connected component (lane changes included); everything a trip
            touches stays in it.
        component_without_changes: the largest strongly connected component of the follow edges alone.
    """

    name: str
    source: str
    segments: tuple[LaneSegment, ...]
    graph: nx.DiGraph = field(repr=False)
    component: frozenset[int]
    component_without_changes: frozenset[int] = frozenset()

    def without_lane_changes(self) -> RoadNetwork:
        """The same map with its lane-change edges removed and the component of the follow edges alone."""
        graph = self.graph.copy()
        graph.remove_edges_from([(u, v) for u, v, k in self.graph.edges(data="kind") if k == "change"])
        return dataclasses.replace(self, graph=graph, component=self.component_without_changes)

    @property
    def total_length(self) -> float:
        """Length of all driving lanes [m]."""
        return float(sum(seg.length for seg in self.segments))

    @property
    def component_length(self) -> float:
        """Length of the driving lanes in the strongly connected component [m]."""
        return float(sum(self.segments[i].length for i in self.component))

    @property
    def junction_ids(self) -> frozenset[int]:
        """Ids of the junctions that lanes pass through."""
        return frozenset(seg.junction_id for seg in self.segments if seg.is_junction)

    @cached_property
    def levelled(self) -> bool:
        """Whether its lanes lie at heights ``LEVEL_APART`` or more apart (a bridge, a ramp onto one): only then do
        the cars' heights tell pairs apart (``World.heights``)."""
        zs = [seg.z for seg in self.segments if seg.z is not None and len(seg.z)]
        if not zs:
            return False
        z = np.concatenate(zs)
        return float(z.max() - z.min()) >= LEVEL_APART

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of all centrelines [m] (computed once: every BEV frame asks)."""
        pts = np.concatenate([seg.xy for seg in self.segments])
        return (*pts.min(axis=0), *pts.max(axis=0))

    def summary(self) -> dict[str, object]:
        """Counts a user wants to see once: lanes, lengths, junctions, component size."""
        return {
            "map": self.name,
            "source": self.source,
            "lane_segments": len(self.segments),
            "links": sum(1 for _, _, k in self.graph.edges(data="kind") if k == "follow"),
            "lane_change_links": sum(1 for _, _, k in self.graph.edges(data="kind") if k == "change"),
            "component_segments": len(self.component),
            "component_segments_without_lane_changes": len(self.component_without_changes),
            "lane_km": round(self.total_length / 1000.0, 3),
            "component_lane_km": round(self.component_length / 1000.0, 3),
            "junctions": len(self.junction_ids),
        }


def _spans(network: RoadNetwork, margin: float, intervals) -> dict[int, tuple[float, float]]:
    """``{segment: (start, width)}`` of where points may lie, in segment order."""
    if intervals is None:
        return {
            i: (margin, network.segments[i].length - 2 * margin)
            for i in sorted(network.component)
            if network.segments[i].length > 2 * margin
        }
    out = {}
    for i in sorted(intervals):
        lo, hi = max(intervals[i][0], margin), min(intervals[i][1], network.segments[i].length - margin)
        if hi > lo:
            default = lo == margin and hi == network.segments[i].length - margin
            out[i] = (lo, network.segments[i].length - 2 * margin if default else hi - lo)
    return out


def sample_lane_points(
    network: RoadNetwork,
    rng: np.random.Generator,
    n: int,
    *,
    min_separation: float = 20.0,
    kerb_only: bool = True,
    margin: float = 5.0,
    max_tries: int = 20_000,
    partial: bool = False,
    intervals: dict[int, tuple[float, float]] | None = None,
) -> list[LanePoint]:
    """Draw ``n`` centreline points inside the strongly connected component, uniformly by length.

    Points avoid junctions, keep ``margin`` [m] from segment ends and ``min_separation`` [m] from each other; with
    ``kerb_only`` they lie on kerb-side lanes (roadside pick-up points). ``intervals``: where on each segment
    points may lie (``{segment: (lo, hi)}`` [m], e.g. ``Router.routable_intervals``; segments not named get
    none); default: the component, ``margin`` from the ends. Raises ``MapError`` if the map cannot hold that many
    points, unless ``partial``: then the points placed are returned.
    """

    spans = _spans(network, margin, intervals)
    pool = [
        (network.segments[i], lo, width)
        for i, (lo, width) in spans.items()
        if not network.segments[i].is_junction and (network.segments[i].is_rightmost or not kerb_only)
    ]
    if not pool:
        raise MapError(f"{network.source}: no lane outside junctions is long enough to place points on")
    usable = np.array([width for _, _, width in pool])
    # Each try draws a lane (``rng.choice`` by usable length: one uniform against the cumulative shares) and a place
    # on it (``rng.uniform``: one more), and keeps the point if it is ``min_separation`` from those kept. The tries
    # are drawn in blocks and judged in one compiled pass (``_kept_apart``): a Python loop took 45 us a try, and a
    # fleet that does not fit spends all ``max_tries`` at each separation it tries (0.9 s each at 100 CAVs on
    # Town10HD). The random stream is then left where the loop would have left it: restored and advanced by the
    # tries used, so everything drawn after is the same.
    share = usable / usable.sum()
    cdf = share.cumsum()
    cdf /= cdf[-1]  # as ``Generator.choice`` makes it
    lo = np.array([lo for _, lo, _ in pool])
    state = rng.bit_generator.state
    xy = np.empty((n, 2))
    kept = np.empty(n, dtype=np.int64)
    picks, places = np.zeros(0, dtype=np.int64), np.zeros(0)
    count, tries, block = 0, 0, 64
    while count < n and tries < max_tries:
        m = min(block, max_tries - tries)
        u = rng.random(2 * m)
        pick = cdf.searchsorted(u[0::2], side="right")
        place = lo[pick] + (0.0 + usable[pick] * u[1::2])
        cx, cy = np.empty(m), np.empty(m)
        for k in np.unique(pick):
            seg, on = pool[k][0], pick == k
            at = np.minimum(np.maximum(place[on], 0.0), seg.length)  # ``LaneSegment.point_at``'s clamp
            cx[on], cy[on] = np.interp(at, seg.s, seg.xy[:, 0]), np.interp(at, seg.s, seg.xy[:, 1])
        used, count = _kept_apart(cx, cy, float(min_separation), count, xy, kept, tries)
        picks, places = np.concatenate([picks, pick]), np.concatenate([places, place])
        tries += used
        block *= 4
    rng.bit_generator.state = state
    rng.random(2 * tries)  # the draws of the tries used, no more
    points = [pool[int(picks[t])][0].point_at(float(places[t])) for t in kept[:count]]
    if len(points) == n or partial:
        return points
    raise MapError(
        f"{network.source}: placed only {len(points)} of {n} points {min_separation:g} m apart; "
        "ask for fewer points or a smaller separation"
    )


@nb.njit(**JIT)
def _kept_apart(cx, cy, separation, count, xy, kept, first):
    """``sample_lane_points``'s test of a block of tries ``(cx, cy)`` in order, numbered from ``first``: a try is
    kept when ``np.hypot`` to every point kept so far (``xy[:count]``) is at least ``separation``, into ``xy`` and
    ``kept`` (its number); stops when ``xy`` is full, before the next try. Returns the tries used and the count."""
    n = xy.shape[0]
    for t in range(cx.shape[0]):
        if count == n:
            return t, count
        ok = True
        for m in range(count):
            if not np.hypot(cx[t] - xy[m, 0], cy[t] - xy[m, 1]) >= separation:
                ok = False
                break
        if ok:
            xy[count, 0], xy[count, 1] = cx[t], cy[t]
            kept[count] = first + t
            count += 1
    return cx.shape[0], count
