"""Episode metrics (DESIGN §4) as a pure function of what the world recorded.

Task completion time T_tc = drop-off - request time [s], over delivered requests: mean T_atc, standard deviation
T_stc (population, ddof = 0) and maximum T_mtc. Wait = pick-up - request time [s]. NaN where nothing was delivered.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from lmmcodrive.sim.records import CollisionLog, RequestRecord


def _stat(values: np.ndarray, fn) -> float:
    return float(fn(values)) if len(values) else math.nan


def summarize(
    records: Sequence[RequestRecord],
    odometer: np.ndarray,
    empty_odometer: np.ndarray,
    collisions: CollisionLog,
    planner_times: Sequence[float],
    dt: float,
    sim_time: float,
) -> dict[str, float]:
    """Per-episode metrics: task completion, wait, service, distance, safety and planner timing."""
    delivered = [r for r in records if not math.isnan(r.dropoff_time)]
    picked = [r for r in records if not math.isnan(r.pickup_time)]
    tc = np.array([r.dropoff_time - r.time for r in delivered])
    wait = np.array([r.pickup_time - r.time for r in picked])
    times = np.asarray(planner_times, dtype=float) * 1000.0
    return {
        "T_atc": _stat(tc, np.mean),
        "T_stc": _stat(tc, np.std),
        "T_mtc": _stat(tc, np.max),
        "wait_mean": _stat(wait, np.mean),
        "wait_p50": _stat(wait, lambda w: np.percentile(w, 50)),
        "wait_p90": _stat(wait, lambda w: np.percentile(w, 90)),
        "wait_max": _stat(wait, np.max),
        "requests": len(records),
        "served": len(delivered),
        "unserved": len(records) - len(delivered),
        "vehicle_km": float(np.sum(odometer)) / 1000.0,
        "empty_km": float(np.sum(empty_odometer)) / 1000.0,
        "collisions": len(collisions.events),
        "collision_time_s": collisions.overlap_steps * dt,
        "min_distance_m": collisions.min_distance,
        "planner_ms_median": _stat(times, np.median),
        "planner_ms_p90": _stat(times, lambda x: np.percentile(x, 90)),
        "planner_ms_max": _stat(times, np.max),
        "rounds": len(times),
        "sim_time_s": sim_time,
    }
