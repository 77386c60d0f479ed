"""Dispatchers on hand-made cases: FCFS order, DF closest pair first, Hungarian optimal (brute force)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lmmcodrive.errors import ConfigError
from lmmcodrive.schedule import (
    FCFS,
    AssignmentError,
    DistanceFirst,
    Hungarian,
    make_dispatcher,
    validate_assignment,
)
from lmmcodrive.snapshot import DispatchSnapshot


def snap(distance, times=None, vehicle_ids=None, request_ids=None) -> DispatchSnapshot:
    d = np.asarray(distance, dtype=float)
    v, r = d.shape
    return DispatchSnapshot(
        time=0.0,
        vehicle_ids=np.asarray(vehicle_ids if vehicle_ids is not None else range(v)),
        vehicle_xy=np.zeros((v, 2)),
        request_ids=np.asarray(request_ids if request_ids is not None else range(r)),
        request_times=np.asarray(times if times is not None else range(r), dtype=float),
        request_xy=np.zeros((r, 2)),
        distance=d,
    )


# vehicles: rows; requests: columns
CASE = [[1.0, 2.0], [10.0, 100.0]]


def test_fcfs_serves_oldest_first_with_its_nearest_vehicle():
    # request 0 (oldest) takes vehicle 0 (nearest); request 1 is left vehicle 1
    assert FCFS().assign(snap(CASE)) == {0: 0, 1: 1}
    # if request 1 is older, it takes vehicle 0 first
    assert FCFS().assign(snap(CASE, times=[5.0, 1.0])) == {1: 0, 0: 1}


def test_df_takes_the_globally_closest_pair_first():
    d = [[5.0, 1.0], [2.0, 9.0]]
    assert DistanceFirst().assign(snap(d)) == {1: 0, 0: 1}
    d3 = [[4.0, 3.0, 1.0], [2.0, 9.0, 8.0], [7.0, 6.0, 5.0]]
    assert DistanceFirst().assign(snap(d3)) == {2: 0, 0: 1, 1: 2}


def test_df_and_fcfs_differ_where_greed_by_time_hurts():
    d = [[1.0, 0.5], [3.0, 50.0]]
    assert FCFS().assign(snap(d)) == {0: 0, 1: 1}
    assert DistanceFirst().assign(snap(d)) == {1: 0, 0: 1}


@pytest.mark.parametrize("shape", [(3, 3), (4, 2), (2, 5), (5, 5)])
def test_hungarian_is_optimal_against_brute_force(shape, rng):
    for _ in range(20):
        d = rng.uniform(1, 100, size=shape)
        got = Hungarian().assign(snap(d))
        cost = sum(d[v, r] for r, v in got.items())
        k = min(shape)
        best = min(
            sum(d[v, r] for v, r in zip(vs, rs, strict=True))
            for vs in itertools.permutations(range(shape[0]), k)
            for rs in itertools.combinations(range(shape[1]), k)
        )
        assert len(got) == k and cost == pytest.approx(best)


def test_unreachable_pairs_are_never_assigned():
    d = [[np.inf, 3.0], [np.inf, 1.0]]
    for dispatcher in (FCFS(), DistanceFirst(), Hungarian()):
        got = dispatcher.assign(snap(d))
        assert 0 not in got and got[1] == 1


def test_ids_are_the_snapshots_not_positions():
    got = DistanceFirst().assign(snap([[2.0], [1.0]], vehicle_ids=[7, 3], request_ids=[42]))
    assert got == {42: 3}


def test_empty_snapshots():
    for dispatcher in (FCFS(), DistanceFirst(), Hungarian()):
        assert dispatcher.assign(snap(np.zeros((0, 3)))) == {}
        assert dispatcher.assign(snap(np.zeros((2, 0)))) == {}


def test_validate_assignment_rejects_bad_output():
    s = snap(CASE)
    assert validate_assignment(s, {np.int64(0): np.int64(1)}) == {0: 1}
    with pytest.raises(AssignmentError, match="request 9"):
        validate_assignment(s, {9: 0})
    with pytest.raises(AssignmentError, match="vehicle 5"):
        validate_assignment(s, {0: 5})
    with pytest.raises(AssignmentError, match="twice"):
        validate_assignment(s, {0: 1, 1: 1})


def test_registry():
    assert make_dispatcher("hungarian").name == "hungarian"
    with pytest.raises(ConfigError, match="known: fcfs, df, hungarian"):
        make_dispatcher("random")
