"""Immutable views of the world handed to decision makers (dispatchers now; BEV renderers and LMMs next).

Every T_s the world builds a ``DispatchSnapshot`` (DESIGN §5): the free vehicles, the pending requests in order of
arrival, and route distances from each free vehicle to each request's pick-up point (``inf`` where no route).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class DispatchSnapshot:
    """What a dispatcher sees.

    Attributes:
        time: simulation time [s].
        vehicle_ids: ids of the free vehicles ``(V,)``.
        vehicle_xy: their positions ``(V, 2)`` [m].
        request_ids: ids of the pending requests ``(R,)``, oldest first.
        request_times: their request times ``(R,)`` [s].
        request_xy: their pick-up points ``(R, 2)`` [m].
        distance: route distance from vehicle to pick-up ``(V, R)`` [m], ``inf`` where unreachable.
        extras: room for richer dispatchers (e.g. the BEV image and text of an LMM dispatcher).
    """

    time: float
    vehicle_ids: np.ndarray
    vehicle_xy: np.ndarray
    request_ids: np.ndarray
    request_times: np.ndarray
    request_xy: np.ndarray
    distance: np.ndarray
    extras: dict = field(default_factory=dict)
