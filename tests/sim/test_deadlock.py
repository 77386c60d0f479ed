"""Deadlock detection: knots of stalled cars keep their identity across rounds and are timed."""

from __future__ import annotations

import numpy as np

from lmmcodrive.sim.deadlock import DeadlockRule, DeadlockTracker


def _run(tracker, frames):
    for t, (centres, speed, left) in enumerate(frames, start=1):
        tracker.update(float(t), np.asarray(centres, float), np.asarray(speed, float), np.asarray(left, float))


def test_a_knot_of_four_is_one_deadlock_while_cars_join_and_leave():
    tracker = DeadlockTracker(DeadlockRule(min_duration=10.0))
    knot = [[0, 0], [6, 0], [0, 6], [6, 6]]
    far = [[200, 0]]
    frames = []
    for t in range(1, 41):
        speed = [0.0, 0.0, 0.0, 0.0, 8.0]
        if 15 <= t < 25:
            speed[0] = 3.0  # one car creeps out and back: the others keep the knot alive
        frames.append((knot + far, speed, [50.0] * 5))
    _run(tracker, frames)
    s = tracker.summary(40.0)
    assert s["deadlocks"] == 1 and s["deadlocks_open"] == 1 and s["deadlock_max_s"] == 39.0
    assert tracker.open[0].members == frozenset({0, 1, 2, 3})


def test_knot_clears_and_short_stops_do_not_count():
    tracker = DeadlockTracker(DeadlockRule(min_duration=10.0))
    pos = [[0, 0], [5, 0]]
    frames = [(pos, [0.0, 0.0], [30.0, 30.0])] * 12 + [(pos, [4.0, 4.0], [30.0, 30.0])] * 3
    frames += [(pos, [0.0, 0.0], [30.0, 30.0])] * 4 + [(pos, [4.0, 4.0], [30.0, 30.0])]
    _run(tracker, frames)
    s = tracker.summary(20.0)
    assert s["deadlocks"] == 1 and s["deadlocks_open"] == 0 and s["deadlock_max_s"] == 11.0


def test_arrived_or_parked_cars_are_not_stalled():
    tracker = DeadlockTracker(DeadlockRule(min_duration=1.0))
    _run(tracker, [([[0, 0], [3, 0]], [0.0, 0.0], [2.0, np.nan])] * 5)
    assert tracker.summary(5.0)["deadlocks"] == 0


def test_by_default_a_knot_counts_once_it_has_lasted_10_s():
    """The default rule (``DeadlockRule()``): two cars standing nose to nose 9 s are no deadlock, 10 s are one."""
    for seconds, count in ((9, 0), (10, 1)):
        tracker = DeadlockTracker()
        pos = [[0, 0], [5, 0]]
        frames = [(pos, [0.0, 0.0], [30.0, 30.0])] * (seconds + 1) + [(pos, [4.0, 4.0], [30.0, 30.0])]
        _run(tracker, frames)
        assert tracker.summary(float(seconds + 2))["deadlocks"] == count, seconds


def test_stalled_cars_on_a_bridge_and_under_it_are_two_knots():
    tracker = DeadlockTracker(DeadlockRule(min_duration=1.0))
    centres = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 4.0], [5.0, 4.0]])  # all within reach in x, y
    height = np.array([0.0, 0.0, 11.0, 11.0])
    for t in range(1, 4):
        tracker.update(float(t), centres, np.zeros(4), np.full(4, 50.0), height)
    assert sorted(sorted(k.members) for k in tracker.open) == [[0, 1], [2, 3]]
    one = DeadlockTracker(DeadlockRule(min_duration=1.0))
    one.update(1.0, centres, np.zeros(4), np.full(4, 50.0))
    assert [sorted(k.members) for k in one.open] == [[0, 1, 2, 3]]
