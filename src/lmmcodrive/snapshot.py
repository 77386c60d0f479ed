"""Immutable views of the world handed to decision makers, renderers and LMM prompts.

Every T_s the world builds a ``DispatchSnapshot`` (DESIGN §5): the free vehicles, the pending requests in order of
arrival, and route distances from each free vehicle to each request's pick-up point (``inf`` where no route).
Every MPC round a grouping (graph evolution, DESIGN §9) gets a ``GroupingSnapshot``: the vehicles that plan this
round, their states, and the whole scene on demand. A ``WorldSnapshot`` is the whole scene at one instant, for the
BEV renderer and the supplementary text.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from lmmcodrive.maps.network import RoadNetwork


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
        scene: builds the ``WorldSnapshot`` of the whole scene with these distances (for the BEV and text an LMM
            dispatcher needs); called only by dispatchers that want it. None where there is no world.
    """

    time: float
    vehicle_ids: np.ndarray
    vehicle_xy: np.ndarray
    request_ids: np.ndarray
    request_times: np.ndarray
    request_xy: np.ndarray
    distance: np.ndarray
    scene: Callable[[], WorldSnapshot] | None = None


@dataclass(frozen=True)
class GroupingSnapshot:
    """What a grouping sees each MPC round.

    Attributes:
        time: simulation time [s].
        vehicle_ids: ids of the vehicles that plan this round ``(N,)``, in the planning problem's row order.
        x: their states ``(N, 4)`` (rear axle x, y [m], yaw [rad], speed [m/s]).
        scene: builds the ``WorldSnapshot`` of the whole scene (for a BEV and text, as an LMM grouping needs);
            called only by groupings that want it (building it projects every vehicle onto its lane, about
            1 ms per vehicle). None where there is no world (a grouping called on bare states).
    """

    time: float
    vehicle_ids: np.ndarray
    x: np.ndarray
    scene: Callable[[], WorldSnapshot] | None = None

    @classmethod
    def of_states(cls, x: np.ndarray, time: float = 0.0) -> GroupingSnapshot:
        """A snapshot of bare states ``(N, 4)``, the vehicles numbered 0..N-1."""
        x = np.asarray(x, dtype=float)
        return cls(time, np.arange(len(x)), x)


#: Vehicle states as they appear in snapshots, text and images.
STATUS_NAMES = ("free", "assigned", "occupied")


@dataclass(frozen=True, eq=False)
class WorldSnapshot:
    """The scene at one instant.

    Attributes:
        network: the road network (static; the renderer caches its layers per network).
        time: simulation time [s].
        vehicle_ids: ``(N,)``; x: states ``(N, 4)`` (rear axle x, y [m], yaw [rad], speed [m/s]).
        status: ``(N,)`` codes into ``STATUS_NAMES``.
        target_xy: ``(N, 2)`` pick-up point of assigned vehicles, NaN otherwise [m].
        destination_xy: ``(N, 2)`` drop-off point of occupied vehicles, NaN otherwise [m].
        lanes: ``(N, 3)`` (road, section, lane) each vehicle drives in.
        request_ids, request_xy ``(R, 2)``, request_wait ``(R,)`` [s]: the pending requests, oldest first.
        planned_xy: ``(N, T+1, 2)`` planned positions, or None.
        groups: ``(N,)`` group label per vehicle (graph evolution), or None.
        free_distance: ``(F, R)`` route distance [m] from each free vehicle (in ``vehicle_ids`` order) to each
            request's pick-up point, or None.
        vehicle_length, vehicle_width, center_offset: footprint [m], centred ``center_offset`` ahead of the axle.
    """

    network: RoadNetwork
    time: float
    vehicle_ids: np.ndarray
    x: np.ndarray
    status: np.ndarray
    target_xy: np.ndarray
    destination_xy: np.ndarray
    lanes: np.ndarray
    request_ids: np.ndarray
    request_xy: np.ndarray
    request_wait: np.ndarray
    planned_xy: np.ndarray | None = None
    groups: np.ndarray | None = None
    free_distance: np.ndarray | None = None
    vehicle_length: float = 4.8
    vehicle_width: float = 2.0
    center_offset: float = 1.2

    @property
    def centres(self) -> np.ndarray:
        """Footprint centres ``(N, 2)`` [m]."""
        return self.x[:, :2] + self.center_offset * np.column_stack((np.cos(self.x[:, 2]), np.sin(self.x[:, 2])))
