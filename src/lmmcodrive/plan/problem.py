"""What a planner is handed and what it returns, every MPC round.

The world hands a planner a ``PlanningProblem`` every MPC round: the vehicles' actual states, a warm-start input
sequence (the previous plan shifted by the executed steps), their reference windows, and optionally a partition
into groups (for cooperative planners; graph evolution decides it). The planner returns full-horizon trajectories
(``PlanResult``); the world executes the first T_e steps of each. The planners themselves and their registry are in
``plan.planner``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from lmmcodrive.config import VehicleConfig
from lmmcodrive.maps.network import LEVEL_APART
from lmmcodrive.plan.dynamics import VehicleParams
from lmmcodrive.plan.reference import RefWindow


@dataclass(frozen=True)
class PlanningProblem:
    """One MPC round: ``x0: (N, 4)``, ``U0: (N, T, 2)``, ``ref`` windows of the N vehicles, ``groups`` (index
    arrays into 0..N-1, empty when the planner should decide or plan each vehicle alone), and ``follow: (F, 2)``,
    one-way couplings (follower row, leader row; ``plan.coupling``) for a planner that takes them, the level
    of each group (``levels: (G,)``; a group is solved after the groups of its leaders; None: all at once), and
    ``stops: (S, 4)``, stop lines: a row that must not pass a point this round (a junction or lane-change hold)
    and the pose ``(x, y, yaw)`` of a standing car just beyond it, which a planner that takes obstacles keeps the
    row clear of where the row is planned alone (``plan.cooperative``), as a traffic simulator stops a car at a
    red light behind a virtual standing leader; ``height: (N,)``, the height of each row's road [m] (None: one
    level), which tells a car on a bridge from one on the road under it (``same_level``); ``inline: (K, 3)``, the
    linked pairs of which one car is on the other's path ahead (follower row, leader row, the gap between their
    rear axles along the follower's path [m]; ``plan.coupling``), whose stopping room a planner may keep
    (``plan.cooperative.keep_stopping_room``)."""

    x0: np.ndarray
    U0: np.ndarray
    ref: RefWindow
    groups: tuple[np.ndarray, ...] = ()
    follow: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=int))
    levels: np.ndarray | None = None
    stops: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    height: np.ndarray | None = None
    inline: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


@dataclass(frozen=True)
class PlanResult:
    """Planned trajectories ``X: (N, T+1, 4)``, ``U: (N, T, 2)``; solver iterations; wall time [s]; sizes of the
    groups solved; solver-specific details."""

    X: np.ndarray
    U: np.ndarray
    iterations: int
    solve_time: float
    group_sizes: tuple[int, ...]
    info: dict = field(default_factory=dict)


class Planner(Protocol):
    """Anything with a ``name`` and ``plan(problem) -> PlanResult``."""

    name: str

    def plan(self, problem: PlanningProblem) -> PlanResult: ...

    def close(self) -> None:
        """Release what the planner holds (a process pool); a planner that holds nothing does nothing."""


def vehicle_params(config: VehicleConfig) -> VehicleParams:
    """The model parameters of a vehicle config."""
    return VehicleParams(config.dt, config.wheelbase, config.steer_max, config.accel_min, config.accel_max)


def shift_inputs(U: np.ndarray, executed: int) -> np.ndarray:
    """Warm start for the next round: drop the ``executed`` first inputs of ``U: (N, T, 2)``, repeat the last."""
    if executed >= U.shape[1]:
        return np.repeat(U[:, -1:], U.shape[1], axis=1)
    return np.concatenate([U[:, executed:], np.repeat(U[:, -1:], executed, axis=1)], axis=1)


def same_level(height: np.ndarray | None, pairs: np.ndarray) -> np.ndarray:
    """Whether the cars of each pair ``(P, 2)`` of rows drive at one level: their roads' heights (``height``,
    None: all at one) less than ``maps.network.LEVEL_APART`` apart; a pair that is not never meets."""
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    if height is None:
        return np.ones(len(pairs), dtype=bool)
    return np.abs(height[pairs[:, 0]] - height[pairs[:, 1]]) < LEVEL_APART
