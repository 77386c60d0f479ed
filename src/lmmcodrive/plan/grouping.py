"""Graph evolution (DESIGN §9): split the fleet into groups of vehicles at collision risk, every MPC round.

A grouping maps the vehicles' states to a partition (index arrays) and the adjacency matrix it came from. Groups are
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
from lmmcodrive.errors import ConfigError
from lmmcodrive.geometry import wrap_to_pi


@dataclass(frozen=True)
class GroupingResult:
    """``labels: (N,)`` group of each vehicle, ``groups``: index arrays (largest first), ``adjacency: (N, N)``."""

    labels: np.ndarray
    groups: tuple[np.ndarray, ...]
    adjacency: np.ndarray

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(g) for g in self.groups)


def components(n: int, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` vertices joined by ``pairs: (P, 2)`` (union-find): their number and a label
    per vertex, numbered in order of their smallest vertex. A few microseconds for a handful of vehicles, where
    scipy's ``connected_components`` costs a third of a millisecond per call."""
    parent = list(range(n))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in np.asarray(pairs, dtype=int).reshape(-1, 2).tolist():
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    _, labels = np.unique([root(a) for a in range(n)], return_inverse=True)
    return (int(labels.max()) + 1 if n else 0), labels.astype(int)


def from_adjacency(adjacency: np.ndarray) -> GroupingResult:
    """Connected components of a symmetric boolean adjacency matrix."""
    n = len(adjacency)
    if n == 0:
        return GroupingResult(np.zeros(0, dtype=int), (), adjacency)
    _, labels = components(n, np.argwhere(np.triu(adjacency, 1)))
    groups = sorted((np.flatnonzero(labels == g) for g in np.unique(labels)), key=lambda g: (-len(g), g[0]))
    relabel = np.empty(n, dtype=int)
    for k, g in enumerate(groups):
        relabel[g] = k
    return GroupingResult(relabel, tuple(groups), adjacency)


class Grouping(Protocol):
    name: str

    def partition(self, x: np.ndarray) -> GroupingResult: ...


class ConditionalManhattan:
    """The paper's conditional Manhattan-distance rule over the planning horizon ``dt * horizon`` [s]."""

    name = "manhattan"

    def __init__(self, dt: float = 0.1, horizon: int = 15, margin: float = PlannerConfig().grouping_margin) -> None:
        self.span = dt * horizon
        self.margin = margin

    def partition(self, x: np.ndarray) -> GroupingResult:
        """``x: (N, 4)`` states -> groups."""
        d = np.abs(x[:, None, 0] - x[None, :, 0]) + np.abs(x[:, None, 1] - x[None, :, 1])
        v = np.maximum(x[:, 3], 0.0)
        same_way = np.abs(wrap_to_pi(x[:, None, 2] - x[None, :, 2])) < np.pi / 4
        reach = np.where(same_way, np.maximum(v[:, None], v[None, :]), v[:, None] + v[None, :]) * self.span
        reach = reach + self.margin
        adjacency = d < reach
        np.fill_diagonal(adjacency, False)
        return from_adjacency(adjacency)


class AllTogether:
    """One group of every vehicle."""

    name = "all"

    def partition(self, x: np.ndarray) -> GroupingResult:
        adjacency = ~np.eye(len(x), dtype=bool)
        return from_adjacency(adjacency)


class Singletons:
    """Every vehicle alone."""

    name = "none"

    def partition(self, x: np.ndarray) -> GroupingResult:
        return from_adjacency(np.zeros((len(x), len(x)), dtype=bool))


def partition_from_lists(n: int, lists: Sequence[Sequence[int]]) -> GroupingResult:
    """Merge lists of vehicle indices at risk into a partition (union-find); vehicles in no list are singletons."""
    adjacency = np.zeros((n, n), dtype=bool)
    for members in lists:
        members = [int(m) for m in members]
        for a, b in itertools.pairwise(members):
            adjacency[a, b] = adjacency[b, a] = True
    return from_adjacency(adjacency)


#: name -> factory(dt, horizon, margin). An LMM grouping registers here under "lmm".
GROUPINGS = {
    "manhattan": lambda dt, horizon, margin: ConditionalManhattan(dt, horizon, margin),
    "all": lambda dt, horizon, margin: AllTogether(),
    "none": lambda dt, horizon, margin: Singletons(),
}


def make_grouping(name: str, dt: float, horizon: int, margin: float = PlannerConfig().grouping_margin) -> Grouping:
    try:
        return GROUPINGS[name](dt, horizon, margin)
    except KeyError:
        raise ConfigError(f"planner.grouping: unknown grouping {name!r}; known: {', '.join(GROUPINGS)}") from None
