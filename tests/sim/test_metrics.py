"""Metrics against a hand-computed episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmmcodrive.sim.metrics import summarize
from lmmcodrive.sim.records import CollisionLog, RequestRecord


def rec(i, t, pickup, drop):
    return RequestRecord(i, t, 0, 0, 1, 1, 100.0, vehicle=0, assign_time=t, pickup_time=pickup, dropoff_time=drop)


def test_hand_computed_episode():
    records = [
        rec(0, 0.0, 10.0, 40.0),
        rec(1, 10.0, 35.0, 70.0),
        rec(2, 20.0, 25.0, math.nan),
        rec(3, 30.0, math.nan, math.nan),
    ]
    log = CollisionLog(events=[(1.0, 0, 1), (5.0, 1, 2)], overlap_steps=7, min_distance=0.4)
    m = summarize(records, np.array([1000.0, 500.0]), np.array([300.0, 200.0]), log, [0.01, 0.03, 0.02], 0.1, 80.0)
    assert m["T_atc"] == pytest.approx(50.0)  # T_tc = 40, 60
    assert m["T_stc"] == pytest.approx(10.0)  # population standard deviation
    assert m["T_mtc"] == pytest.approx(60.0)
    assert m["wait_mean"] == pytest.approx(40.0 / 3)  # waits 10, 25, 5
    assert m["wait_p50"] == pytest.approx(10.0) and m["wait_p90"] == pytest.approx(22.0)
    assert m["wait_max"] == 25.0
    assert (m["requests"], m["served"], m["unserved"]) == (4, 2, 2)
    assert m["vehicle_km"] == pytest.approx(1.5) and m["empty_km"] == pytest.approx(0.5)
    assert m["collisions"] == 2 and m["collision_time_s"] == pytest.approx(0.7) and m["min_distance_m"] == 0.4
    assert m["planner_ms_median"] == pytest.approx(20.0) and m["rounds"] == 3 and m["sim_time_s"] == 80.0


def test_nothing_delivered_is_nan_not_zero():
    m = summarize([rec(0, 0.0, math.nan, math.nan)], np.zeros(1), np.zeros(1), CollisionLog(), [], 0.1, 10.0)
    assert math.isnan(m["T_atc"]) and math.isnan(m["wait_mean"]) and m["unserved"] == 1
