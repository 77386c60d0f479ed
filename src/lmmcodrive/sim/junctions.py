"""Junction gating: a car does not enter a junction it would block.

Cooperative planning sees 1.5 s ahead (plus the braking tails); two cars whose paths cross inside a junction can
each move in far enough to block the other's way, and since cars do not reverse the knot never clears (seen on
Town02: a car turning left stopped across the path of an oncoming car that was turning too, nose to side, and eight
cars queued behind them for 440 s). Real fleets keep cars out of a junction they would block: SUMO and Autoware
do not let a car enter a junction it cannot leave, and CARLA's Traffic Manager queues unsignalised junctions by
arrival. The gate does both, each round, before the planners run:

- every car's next junction on its route is found (the run of route points whose nearest lane lies in a junction);
  a car inside a junction, or within ``approach`` metres of its entry, takes part;
- cars take the junction in the order they arrived in its approach zone (cars inside first): a car is granted
  unless its path through the junction passes within ``conflict`` metres of the path of a car granted before it
  (cars that enter from the same lane follow each other and do not conflict), or a car stands still within
  ``exit_room`` metres past its exit (it could not leave);
- a car that is not granted holds ``hold_back`` metres before the entry: its target speed brakes to 0 there. A
  car that can no longer stop before the entry at ``brake`` m/s^2 is granted (it is committed).

The gate only shapes target speeds; the planners still keep every pair apart. Its decisions are pure functions of
the cars' routes and states, and arrival times are the only state carried between rounds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class GateRule:
    """approach, conflict, exit_room, hold_back [m]; brake [m/s^2]; stand: a car slower than this [m/s] stands."""

    approach: float = 15.0
    conflict: float = 3.0
    exit_room: float = 8.0
    hold_back: float = 2.0
    brake: float = 3.0
    stand: float = 0.5


@dataclass(frozen=True)
class Crossing:
    """Car ``car``'s next junction ``junction``: its route points ``[enter, leave)`` inside it, how far ahead the
    entry is [m] (0 once inside) and the path through it ``(K, 2)`` [m]."""

    car: int
    junction: int
    enter: int
    leave: int
    ahead: float
    path: np.ndarray


def next_crossing(car: int, xy: np.ndarray, s: np.ndarray, junction: np.ndarray, progress: int, look: float):
    """The car's next junction run on its route from ``progress`` within ``look`` metres, or None."""
    if junction[progress] >= 0:  # inside one: back to where it entered
        j = int(junction[progress])
        enter = progress
        while enter > 0 and junction[enter - 1] == j:
            enter -= 1
    else:
        ahead = np.flatnonzero((junction[progress:] >= 0) & (s[progress:] - s[progress] <= look))
        if not len(ahead):
            return None
        enter = progress + int(ahead[0])
        j = int(junction[enter])
    leave = enter
    while leave < len(junction) and junction[leave] == j:
        leave += 1
    return Crossing(car, j, enter, leave, max(0.0, float(s[enter] - s[progress])), xy[enter:leave])


def _conflict(a: Crossing, b: Crossing, rule: GateRule) -> bool:
    """Whether two paths through one junction come within ``conflict`` metres; cars from the same entry lane follow
    each other and do not conflict."""
    if np.linalg.norm(a.path[0] - b.path[0]) < 1.0:
        return False
    gap = np.linalg.norm(a.path[:, None] - b.path[None], axis=-1).min()
    return bool(gap < rule.conflict)


@dataclass
class JunctionGate:
    """Grants junctions each round (see the module docstring); ``arrived[(car, junction)]`` is when a car first
    took part for that junction [s]."""

    rule: GateRule = field(default_factory=GateRule)
    arrived: dict[tuple[int, int], float] = field(default_factory=dict)

    def decide(self, time: float, crossings: list[Crossing], speed: np.ndarray, standing_xy: np.ndarray) -> dict:
        """``{car: hold distance ahead [m]}`` for the cars that must stop before their junction.

        Args:
            crossings: each taking-part car's next junction (``next_crossing``).
            speed: ``(N,)`` [m/s] of every car; standing_xy: ``(S, 2)`` positions of cars standing still [m].
        """
        rule = self.rule
        live = {(c.car, c.junction) for c in crossings}
        self.arrived = {k: t for k, t in self.arrived.items() if k in live}
        for c in crossings:
            self.arrived.setdefault((c.car, c.junction), time)
        order = sorted(crossings, key=lambda c: (c.ahead > 0, self.arrived[(c.car, c.junction)], c.ahead))
        granted: dict[int, list[Crossing]] = {}
        holds: dict[int, float] = {}
        for c in order:
            stop_at = c.ahead - rule.hold_back
            committed = c.ahead <= 0 or speed[c.car] ** 2 / (2 * rule.brake) > stop_at
            blocked = any(_conflict(c, g, rule) for g in granted.get(c.junction, []))
            if len(standing_xy):
                exit_xy = c.path[-1]
                blocked |= bool((np.linalg.norm(standing_xy - exit_xy, axis=1) < rule.exit_room).any())
            if blocked and not committed:
                holds[c.car] = max(stop_at, 0.0)
            else:
                granted.setdefault(c.junction, []).append(c)
        return holds


def held_speeds(speeds: np.ndarray, s: np.ndarray, progress: int, hold: float, brake: float) -> np.ndarray:
    """A speed profile ``(M,)`` [m/s] that stops ``hold`` metres ahead of route point ``progress``: braking at
    ``brake`` [m/s^2] into that point, 0 beyond it."""
    gap = np.maximum(s[progress] + hold - s, 0.0)
    return np.minimum(speeds, np.sqrt(2.0 * brake * gap))
