"""What the world keeps of an episode, for the metrics and the snapshots: the vehicles' task states, one record per
request, the collision log, and the flipped state in which a reversing car is planned."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple

import numpy as np


class Status(IntEnum):
    FREE = 0
    ASSIGNED = 1
    OCCUPIED = 2


@dataclass
class RequestRecord:
    """What happened to one request; times [s], distances [m]; NaN until it happens."""

    id: int
    time: float
    origin_x: float
    origin_y: float
    destination_x: float
    destination_y: float
    trip_distance: float
    vehicle: int = -1
    assign_time: float = math.nan
    pickup_time: float = math.nan
    dropoff_time: float = math.nan
    pickup_distance: float = math.nan


class Collision(NamedTuple):
    """A pair of vehicles starting to overlap: when [s], and the two vehicle ids (``a < b``)."""

    time: float
    a: int
    b: int


@dataclass
class CollisionLog:
    """Collision accounting: events (a pair starts to overlap), pair-steps overlapping, minimum centre distance."""

    events: list[Collision] = field(default_factory=list)
    overlap_steps: int = 0
    min_distance: float = math.inf


def flip_states(x: np.ndarray) -> np.ndarray:
    """States ``(..., 4)`` with heading + pi and speed -v (wrapped into [-pi, pi)): a reversing car's state as the
    planner sees it, and back (the map is its own inverse)."""
    out = np.array(x, dtype=float)
    out[..., 2] = (out[..., 2] + 2.0 * np.pi) % (2.0 * np.pi) - np.pi
    out[..., 3] = -out[..., 3]
    return out
