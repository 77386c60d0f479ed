"""Graph evolution rules against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.groupings import make_grouping
from lmmcodrive.plan.grouping import AllTogether, ConditionalManhattan, Singletons, partition_from_lists
from lmmcodrive.snapshot import GroupingSnapshot


def _states(x) -> GroupingSnapshot:
    return GroupingSnapshot.of_states(x)


def test_conditional_manhattan_hand_cases():
    g = ConditionalManhattan(dt=0.1, horizon=15, margin=0.0)  # the paper's rule: reach = speed * 1.5 s
    x = np.array(
        [
            [0.0, 0.0, 0.0, 10.0],  # 0: east at 10 m/s
            [14.0, 0.0, 0.0, 2.0],  # 1: 14 m ahead, same heading: 14 < max(10, 2) * 1.5 = 15 -> linked to 0
            [10.0, 10.0, np.pi / 2, 6.0],  # 2: crossing, |d| = 20 from 0 < (10 + 6) * 1.5 = 24 -> linked to 0
            [100.0, 0.0, np.pi, 5.0],  # 3: far: alone
            [16.0, 0.1, 0.3, 10.0],  # 4: 16.1 from 0 same way (0.3 < 45 deg): 16.1 >= 15 -> not linked to 0;
            #    from 1: 2.1 < 15 -> linked to 1
        ]
    )
    r = g.partition(_states(x))
    assert r.adjacency[0, 1] and r.adjacency[0, 2] and not r.adjacency[0, 4] and r.adjacency[1, 4]
    assert not r.adjacency[3].any()
    assert sorted(map(sorted, (g.tolist() for g in r.groups))) == [[0, 1, 2, 4], [3]]
    assert r.sizes == (4, 1) and r.labels[3] != r.labels[0]


def test_heading_threshold_is_45_degrees():
    g = ConditionalManhattan(dt=0.1, horizon=15, margin=0.0)
    for angle, linked in ((np.deg2rad(44), False), (np.deg2rad(46), True)):
        x = np.array([[0.0, 0.0, 0.0, 5.0], [10.0, 0.0, angle, 5.0]])  # 10 > 5 * 1.5 but 10 < (5 + 5) * 1.5
        assert g.partition(_states(x)).adjacency[0, 1] == linked


def test_all_and_none():
    x = np.zeros((4, 4))
    assert AllTogether().partition(_states(x)).sizes == (4,)
    assert Singletons().partition(_states(x)).sizes == (1, 1, 1, 1)


def test_lists_merge_with_union_find():
    r = partition_from_lists(6, [[0, 2], [2, 5], [3, 4]])
    groups = sorted(sorted(g.tolist()) for g in r.groups)
    assert groups == [[0, 2, 5], [1], [3, 4]]


def test_lists_of_vehicle_ids_and_groups_as_ids():
    ids = [7, 3, 12, 5]  # the vehicles of rows 0..3, as an LMM would name them
    r = partition_from_lists(4, [[12, 7], [5]], vehicle_ids=ids)
    assert sorted(sorted(g.tolist()) for g in r.groups) == [[0, 2], [1], [3]]
    assert sorted(sorted(g.tolist()) for g in r.id_groups) == [[3], [5], [7, 12]]
    with pytest.raises(ValueError, match="vehicle 9 is not one of"):
        partition_from_lists(4, [[7, 9]], vehicle_ids=ids)


def test_rules_report_the_snapshot_vehicle_ids():
    x = np.array([[0.0, 0.0, 0.0, 5.0], [5.0, 0.0, 0.0, 5.0], [300.0, 0.0, 0.0, 5.0]])
    snap = GroupingSnapshot(3.0, np.array([4, 8, 9]), x)
    r = ConditionalManhattan().partition(snap)
    assert [g.tolist() for g in r.groups] == [[0, 1], [2]] and [g.tolist() for g in r.id_groups] == [[4, 8], [9]]
    assert [g.tolist() for g in AllTogether().partition(snap).id_groups] == [[4, 8, 9]]


def test_registry():
    assert make_grouping("manhattan", 0.1, 15).name == "manhattan"
    with pytest.raises(ConfigError, match="unknown grouping"):
        make_grouping("lmm-typo", 0.1, 15)


def test_margin_links_slow_close_pairs():
    x = np.array([[0.0, 0.0, 0.0, 3.0], [5.5, 0.0, 0.0, 3.0]])  # 5.5 m apart at 3 m/s: reach 4.5 m
    assert not ConditionalManhattan(margin=0.0).partition(_states(x)).adjacency[0, 1]
    assert ConditionalManhattan().partition(_states(x)).adjacency[0, 1]  # default margin 19.5 m
    far = np.array([[0.0, 0.0, 0.0, 3.0], [25.0, 0.0, 0.0, 3.0]])
    assert not ConditionalManhattan().partition(_states(far)).adjacency[0, 1]


def test_components_against_scipy_on_random_graphs():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from lmmcodrive.graphs import components

    rng = np.random.default_rng(8)
    for n in (0, 1, 5, 30, 200):
        pairs = rng.integers(0, max(n, 1), (n, 2)) if n else np.zeros((0, 2), int)
        count, labels = components(n, pairs)
        if n == 0:
            assert count == 0 and len(labels) == 0
            continue
        want_count, want = connected_components(
            coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)), directed=False
        )
        assert count == want_count and np.array_equal(labels, want)  # both number by smallest vertex


def test_groups_of_lists_each_component_largest_first():
    from lmmcodrive.graphs import components, groups_of

    rng = np.random.default_rng(9)
    for n in (1, 2, 7, 40):
        for _ in range(20):
            pairs = rng.integers(0, n, (int(rng.integers(0, n + 1)), 2))
            _, labels = components(n, pairs)
            want = sorted((np.flatnonzero(labels == g) for g in np.unique(labels)), key=lambda g: (-len(g), g[0]))
            got = groups_of(labels)
            assert len(got) == len(want) and all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    assert groups_of(np.zeros(0, dtype=int)) == ()


def test_strong_components_against_scipy_on_random_digraphs():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from lmmcodrive.graphs import strong_components

    rng = np.random.default_rng(10)
    for k in (1, 2, 5, 12, 60):
        for _ in range(30):
            m = int(rng.integers(0, 3 * k))
            src, dst = rng.integers(0, k, m), rng.integers(0, k, m)
            got = strong_components(k, src, dst)
            _, want = connected_components(coo_matrix((np.ones(m), (src, dst)), shape=(k, k)), connection="strong")
            assert np.array_equal(got[:, None] == got[None, :], want[:, None] == want[None, :])  # the same partition
