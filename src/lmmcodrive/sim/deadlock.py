"""Deadlock detection: knots of stalled cars, followed across MPC rounds.

Cooperative planning can stop cars in a knot that never clears (cars do not reverse; nobody yields). Groups are
re-formed every round, so a knot needs an identity of its own. Each round:

- a car is *stalled* when it is slower than ``speed`` [m/s] while its route goes on for more than ``route_left``
  [m] (it has somewhere to go: not a car that has arrived, not a parked one);
- stalled cars whose footprint centres are within ``reach`` [m] of each other (transitively) form a knot;
- a knot continues a knot of the previous round that shares a car with it (the earliest such knot's identity), so
  cars may join and leave while the knot lives on.

A knot that lives for at least ``min_duration`` seconds is a deadlock; it is resolved when it dissolves (no stalled
car of it is left). The tracker reports how many there were and how long each lasted, and which are open now; the
metrics count them like collisions. A single stalled car counts as a knot of one: a car that stands for good off
its path (its own kind of deadlock) is caught by the same rule. Detection only: how the fleet resolves them is the
planner's and the world's business.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lmmcodrive.graphs import components
from lmmcodrive.maps.network import LEVEL_APART


@dataclass(frozen=True)
class DeadlockRule:
    """Thresholds: speed [m/s], route_left [m], reach [m], min_duration [s]."""

    speed: float = 0.5
    route_left: float = 5.0
    reach: float = 12.0
    min_duration: float = 10.0


@dataclass
class Knot:
    """A knot of stalled cars: identity, when it formed [s], its cars now, and the last time it was seen [s]."""

    id: int
    start: float
    members: frozenset[int]
    last: float


@dataclass
class DeadlockTracker:
    """Follows knots of stalled cars over an episode (see the module docstring)."""

    rule: DeadlockRule = field(default_factory=DeadlockRule)
    open: list[Knot] = field(default_factory=list)
    closed: list[Knot] = field(default_factory=list)
    _next_id: int = 0

    def update(self, time: float, centres: np.ndarray, speed: np.ndarray, route_left: np.ndarray, height=None) -> None:
        """One round: ``centres: (N, 2)`` [m], ``speed: (N,)`` [m/s], ``route_left: (N,)`` [m] (NaN: no route),
        ``height: (N,)`` of each car's road [m] (None: one level; cars on a bridge and under it are not near)."""
        stalled = np.flatnonzero((speed < self.rule.speed) & (np.nan_to_num(route_left) > self.rule.route_left))
        knots: list[frozenset[int]] = []
        if len(stalled):
            d = np.linalg.norm(centres[stalled, None] - centres[None, stalled], axis=-1)
            if height is not None:
                d[np.abs(height[stalled, None] - height[None, stalled]) >= LEVEL_APART] = np.inf
            a, b = np.nonzero(np.triu(d <= self.rule.reach, k=1))
            n, labels = components(len(stalled), np.column_stack((a, b)))
            knots = [frozenset(int(stalled[k]) for k in np.flatnonzero(labels == g)) for g in range(n)]
        still: list[Knot] = []
        for members in knots:
            before = sorted((k for k in self.open if k.members & members), key=lambda k: k.start)
            if before and before[0] not in still:
                knot = before[0]
                knot.members, knot.last = members, time
            else:
                knot = Knot(self._next_id, time, members, time)
                self._next_id += 1
            still.append(knot)
        self.closed += [k for k in self.open if k not in still]
        self.open = still

    def durations(self, now: float) -> list[float]:
        """How long each deadlock lasted [s] (open ones until ``now``), those at least ``min_duration`` long."""
        spans = [k.last - k.start for k in self.closed] + [now - k.start for k in self.open]
        return [s for s in spans if s >= self.rule.min_duration - 1e-9]

    def summary(self, now: float) -> dict[str, float]:
        """``deadlocks`` (count), ``deadlock_max_s``, ``deadlock_total_s`` and ``deadlocks_open`` at ``now``."""
        spans = self.durations(now)
        still = sum(1 for k in self.open if now - k.start >= self.rule.min_duration - 1e-9)
        return {
            "deadlocks": len(spans),
            "deadlock_max_s": max(spans, default=0.0),
            "deadlock_total_s": float(sum(spans)),
            "deadlocks_open": still,
        }
