"""Lane-change gating: a car starts a lane change only into a gap (beyond DESIGN; dense fleets).

A route changes lanes as one smoothstep transition whose corridor spans both lanes (``routing``). The path is
fixed: a car that starts the transition and must then stop stands across both lanes, and in dense traffic two or
three such cars lock each other (traced on Town10HD at 100 CAVs: most knots were cars half-way between lanes in the
queues before junctions and beside pick-ups). SUMO's and real drivers' rule is gap acceptance: the car that changes
lanes yields to the traffic in the target lane. So each round, before the planners run:

- a car's next transition on its route is found: the run of route points whose corridor is wider than
  ``wide`` times one lane's (the route's median corridor, or its last point's where narrower: a change spans two
  lanes);
- a car that has not yet started it (it is at most ``started`` metres into it) and is within ``approach`` metres of
  it (plus its braking distance) asks for the gap: the part of its path in the target lane, from the
  transition's middle to ``after`` metres past its end;
- the gap is taken if no other car stands or drives there (rear axle within ``lateral`` of it) and no car's route
  passes where the change ends within the distance that car covers before the car has driven there (from its speed,
  accelerating at ``accel``) and ``closing`` seconds more, at its own speed, plus ``margin`` metres: a car pulling
  out from a pick-up needs some 5 s for a 25 m change, and one that started while a car at 10 m/s was 17 m behind
  was caught half-way (Town10HD, DF episode 2, 135 s);
  else the car holds at the transition's start, in its own lane, unless it can no longer stop there at ``brake``
  m/s^2;
- two cars each waiting for the other's gap (a swap) do not both wait: the one further along goes.

Like the junction gate, this only holds cars (the world turns a hold into target speeds and a stop line); the
planners still keep every pair apart. Decisions are pure functions of the cars' routes and states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmmcodrive.geometry import wrap_to_pi


@dataclass(frozen=True)
class ChangeRule:
    """approach, started, after, lateral, margin [m]; closing [s]; accel, brake [m/s^2]; wide: a corridor this many
    times one lane's is a lane change (``transitions``); heading [rad]: cars within this of the path's heading are in
    its lane's direction; give_up [s], give_up_cost [m]: a car held before its change this long, standing, is routed
    again from where it is with that change costing that much more (``World._give_up_changes``; 0: never, the
    default: ``fleet.lane_change_give_up``)."""

    approach: float = 15.0
    started: float = 2.0
    after: float = 8.0
    lateral: float = 1.5
    closing: float = 1.0
    margin: float = 8.0
    accel: float = 2.0
    brake: float = 4.0
    wide: float = 1.6
    heading: float = 0.6
    give_up: float = 0.0
    give_up_cost: float = 500.0


@dataclass(frozen=True)
class Change:
    """Car ``car``'s next lane change: its route points ``[start, end)``, how far ahead the start is [m] (0 once
    there), the path in the target lane ``(K, 2)`` [m] with its headings ``(K,)`` [rad], where the change ends
    ``arrive: (2,)`` [m], in the target lane, and the change's ``length`` [m]."""

    car: int
    start: int
    end: int
    ahead: float
    target: np.ndarray
    target_yaw: np.ndarray
    arrive: np.ndarray
    length: float = 0.0


def transitions(corridor: np.ndarray, wide: float) -> list[tuple[int, int]]:
    """The lane-change transitions of a route as point runs ``[start, end)`` (corridor ``(M, 2)``: right and left
    edge offsets)."""
    width = corridor[:, 1] - corridor[:, 0]
    # one lane's width: the route's median, or its last point's where that is narrower (a route ends in a lane;
    # a short route can spend most of its points in its change, and the median is then two lanes wide)
    is_wide = width > wide * min(float(np.median(width)), float(width[-1]))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], is_wide.astype(int), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def next_change(car: int, route, runs: list[tuple[int, int]], progress: int, speed: float, rule: ChangeRule):
    """The car's next lane change that it has not started, within its approach and braking distance; or None."""
    s = route.s
    here = float(s[min(progress, len(s) - 1)])
    look = rule.approach + speed**2 / (2 * rule.brake)
    for start, end in runs:
        if here > float(s[start]) + rule.started:
            continue  # under way or behind
        if float(s[start]) - here > look:
            return None
        mid = (start + end) // 2
        stop = np.searchsorted(s, float(s[end - 1]) + rule.after, side="right")
        return Change(
            car,
            start,
            end,
            max(0.0, float(s[start]) - here),
            route.xy[mid:stop],
            route.yaw[mid:stop],
            route.xy[end - 1],
            float(s[end - 1] - s[start]),
        )
    return None


def blockers(c: Change, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, paths, rule: ChangeRule) -> set[int]:
    """The cars (rear axles ``xy: (N, 2)``, ``yaw``, ``speed``) in ``c``'s target gap or closing on it;
    ``paths(j, reach)``: the points ``(M, 2)`` of car ``j``'s route within ``reach`` metres ahead (empty: none)."""
    if not len(c.target):
        return set()
    d = np.linalg.norm(xy[:, None] - c.target[None], axis=-1)
    nearest = d.argmin(axis=1)
    aligned = np.abs(wrap_to_pi(yaw - c.target_yaw[nearest])) < rule.heading
    out = set(np.flatnonzero((d.min(axis=1) < rule.lateral) & aligned).tolist())
    # closing on the gap from behind: its route reaches where the change ends before the car has driven there
    v0 = abs(float(speed[c.car]))
    needs = (np.sqrt(v0 * v0 + 2.0 * rule.accel * (c.ahead + c.length)) - v0) / rule.accel
    reach = np.abs(speed) * (needs + rule.closing) + rule.margin
    near = np.flatnonzero(np.linalg.norm(xy - c.arrive, axis=1) < reach)
    for j in near:
        if j == c.car or j in out:
            continue
        ahead = paths(int(j), float(reach[j]))
        if len(ahead) and np.linalg.norm(ahead - c.arrive, axis=1).min() < rule.lateral:
            out.add(int(j))
    out.discard(c.car)
    return out


def decide(changes: list[Change], xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, paths, rule: ChangeRule) -> dict:
    """``{car: hold distance ahead [m]}`` for the cars that must wait before their lane change (module docstring;
    ``paths`` as in ``blockers``)."""
    blocked = {c.car: blockers(c, xy, yaw, speed, paths, rule) for c in changes}
    by_car = {c.car: c for c in changes}
    holds = {}
    for c in changes:
        waits = {j for j in blocked[c.car] if not (j in blocked and c.car in blocked[j] and _ahead(c, by_car[j]))}
        committed = speed[c.car] ** 2 / (2 * rule.brake) > c.ahead + 0.5
        if waits and not committed:
            holds[c.car] = c.ahead
    return holds


def _ahead(a: Change, b: Change) -> bool:
    """Whether ``a`` is further along than ``b`` (a swap: the car further along goes), ties by car."""
    return (a.ahead, a.car) < (b.ahead, b.car)
