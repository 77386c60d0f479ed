"""Classical dispatchers on route distances (DESIGN §5): FCFS, distance-first, and the Hungarian optimum."""

from __future__ import annotations

import numpy as np

from lmmcodrive.snapshot import DispatchSnapshot


class FCFS:
    """First come, first served: requests in order of arrival, each takes the nearest free vehicle."""

    name = "fcfs"

    def assign(self, snapshot: DispatchSnapshot) -> dict[int, int]:
        free = np.ones(len(snapshot.vehicle_ids), dtype=bool)
        out: dict[int, int] = {}
        for j in np.argsort(snapshot.request_times, kind="stable"):
            d = np.where(free, snapshot.distance[:, j], np.inf)
            if not np.isfinite(d).any():
                continue
            i = int(np.argmin(d))
            free[i] = False
            out[int(snapshot.request_ids[j])] = int(snapshot.vehicle_ids[i])
        return out


class DistanceFirst:
    """Distance first (DF): repeatedly take the globally closest (vehicle, request) pair."""

    name = "df"

    def assign(self, snapshot: DispatchSnapshot) -> dict[int, int]:
        d = snapshot.distance.astype(float).copy()
        out: dict[int, int] = {}
        while d.size and np.isfinite(d).any():
            i, j = np.unravel_index(int(np.argmin(d)), d.shape)
            out[int(snapshot.request_ids[j])] = int(snapshot.vehicle_ids[i])
            d[i, :] = np.inf
            d[:, j] = np.inf
        return out


class Hungarian:
    """Minimum total pick-up distance (``scipy.optimize.linear_sum_assignment``); serves min(V, R) requests."""

    name = "hungarian"

    def assign(self, snapshot: DispatchSnapshot) -> dict[int, int]:
        d = snapshot.distance
        if d.size == 0 or not np.isfinite(d).any():
            return {}
        big = 10.0 * (np.nanmax(d[np.isfinite(d)]) + 1.0) * max(d.shape)
        from scipy.optimize import linear_sum_assignment  # 0.1 s of scipy.optimize, paid only where it is used

        rows, cols = linear_sum_assignment(np.where(np.isfinite(d), d, big))
        return {
            int(snapshot.request_ids[j]): int(snapshot.vehicle_ids[i])
            for i, j in zip(rows, cols, strict=True)
            if np.isfinite(d[i, j])
        }
