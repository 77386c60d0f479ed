"""Graph evolution (DESIGN §9): split the fleet into groups of vehicles at collision risk, every MPC round.

A grouping maps a ``GroupingSnapshot`` (the vehicles that plan this round, their states, and the whole scene on
demand for groupings that look at a BEV) to a partition of the vehicles and the adjacency matrix it came from:
``groups`` as row indices of the snapshot (and of the planning problem), ``id_groups`` as vehicle ids. Groups are
the connected components of the adjacency. Vehicles in different groups do not coordinate; any conflict a grouping
misses shows up as a collision in the simulator, which is what makes grouping quality measurable.

- ``manhattan`` (the paper's baseline): i and j are linked if ``|dx| + |dy|`` is below ``max(v_i, v_j) dt T_p``
  when their headings differ by less than 45 degrees, and below ``(v_i + v_j) dt T_p`` otherwise, plus ``margin``.
  Departure: the paper's rule has no margin. Without one, slow cars close together are never linked (at 3 m/s the
  reach is 4.5 m, less than the 4.3 m semi-axis of the constraint ellipse alone), they meet in different groups,
  and by the time they are linked their constraint is already violated. The default margin (19.5 m) is the
  farthest rear-axle distance at which the constraint can be active (``l < 0.2`` up to 8.99 m apart, times sqrt(2):
  a Manhattan distance exceeds the Euclidean by up to that factor) plus what two cars starting from rest cover in
  the horizon at 3 m/s^2 (2 x 3.4 m), which the speed-based reach leaves out; ``margin = 0`` is the paper's rule.
- ``all``: one group; ``none``: singletons (each vehicle plans alone: the independent planner).
- ``partition_from_lists`` merges lists of ids at risk (an LMM's answer) with union-find into a partition.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lmmcodrive.config import PlannerConfig
from lmmcodrive.geometry import wrap_to_pi
from lmmcodrive.graphs import components, groups_of
from lmmcodrive.snapshot import GroupingSnapshot


@dataclass(frozen=True)
class GroupingResult:
    """``labels: (N,)`` group of each vehicle, ``groups``: row-index arrays (largest first), ``adjacency: (N, N)``,
    ``vehicle_ids: (N,)`` the ids of the rows (0..N-1 unless given)."""

    labels: np.ndarray
    groups: tuple[np.ndarray, ...]
    adjacency: np.ndarray
    vehicle_ids: np.ndarray | None = None

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(g) for g in self.groups)

    @property
    def id_groups(self) -> tuple[np.ndarray, ...]:
        """The partition as arrays of vehicle ids."""
        ids = np.arange(len(self.labels)) if self.vehicle_ids is None else np.asarray(self.vehicle_ids)
        return tuple(ids[g] for g in self.groups)


def from_adjacency(adjacency: np.ndarray, vehicle_ids: np.ndarray | None = None) -> GroupingResult:
    """Connected components of a symmetric boolean adjacency matrix (rows: the vehicles ``vehicle_ids``)."""
    n = len(adjacency)
    if n == 0:
        return GroupingResult(np.zeros(0, dtype=int), (), adjacency, vehicle_ids)
    _, labels = components(n, np.argwhere(np.triu(adjacency, 1)))
    groups = groups_of(labels)
    relabel = np.empty(n, dtype=int)
    for k, g in enumerate(groups):
        relabel[g] = k
    return GroupingResult(relabel, tuple(groups), adjacency, vehicle_ids)


class Grouping(Protocol):
    name: str

    def partition(self, snapshot: GroupingSnapshot) -> GroupingResult: ...


class ConditionalManhattan:
    """The paper's conditional Manhattan-distance rule over the planning horizon ``dt * horizon`` [s]."""

    name = "manhattan"

    def __init__(self, dt: float = 0.1, horizon: int = 15, margin: float = PlannerConfig().grouping_margin) -> None:
        self.span = dt * horizon
        self.margin = margin

    def partition(self, snapshot: GroupingSnapshot) -> GroupingResult:
        """Links from the states ``snapshot.x: (N, 4)``; groups are their connected components."""
        x = snapshot.x
        d = np.abs(x[:, None, 0] - x[None, :, 0]) + np.abs(x[:, None, 1] - x[None, :, 1])
        v = np.abs(x[:, 3])
        motion = x[:, 2] + np.where(x[:, 3] < 0.0, np.pi, 0.0)  # a car backing off moves against its heading
        same_way = np.abs(wrap_to_pi(motion[:, None] - motion[None, :])) < np.pi / 4
        reach = np.where(same_way, np.maximum(v[:, None], v[None, :]), v[:, None] + v[None, :]) * self.span
        reach = reach + self.margin
        adjacency = d < reach
        np.fill_diagonal(adjacency, False)
        return from_adjacency(adjacency, snapshot.vehicle_ids)


class AllTogether:
    """One group of every vehicle."""

    name = "all"

    def partition(self, snapshot: GroupingSnapshot) -> GroupingResult:
        adjacency = ~np.eye(len(snapshot.x), dtype=bool)
        return from_adjacency(adjacency, snapshot.vehicle_ids)


class Singletons:
    """Every vehicle alone."""

    name = "none"

    def partition(self, snapshot: GroupingSnapshot) -> GroupingResult:
        n = len(snapshot.x)
        return from_adjacency(np.zeros((n, n), dtype=bool), snapshot.vehicle_ids)


def partition_from_lists(
    n: int, lists: Sequence[Sequence[int]], vehicle_ids: Sequence[int] | None = None
) -> GroupingResult:
    """Merge lists of vehicles at risk into a partition (union-find); vehicles in no list are singletons. The lists
    hold row indices 0..n-1, or vehicle ids when ``vehicle_ids`` (the id of each row) is given, as an LMM answers;
    an id that is not one of them raises ``ValueError``."""
    ids = np.arange(n) if vehicle_ids is None else np.asarray(vehicle_ids, dtype=int)
    row = {int(v): k for k, v in enumerate(ids)}
    adjacency = np.zeros((n, n), dtype=bool)
    for members in lists:
        try:
            rows = [row[int(m)] for m in members]
        except KeyError as e:
            raise ValueError(f"vehicle {e.args[0]} is not one of the vehicles being grouped") from None
        for a, b in itertools.pairwise(rows):
            adjacency[a, b] = adjacency[b, a] = True
    return from_adjacency(adjacency, ids)


#: name -> factory(dt, horizon, margin): graph evolution's rules. The LMM's groupings are ``lmm.grouping``'s; the
#: registry of both, and ``make_grouping``, are ``experiment.groupings``.
GROUPINGS = {
    "manhattan": lambda dt, horizon, margin: ConditionalManhattan(dt, horizon, margin),
    "all": lambda dt, horizon, margin: AllTogether(),
    "none": lambda dt, horizon, margin: Singletons(),
}
