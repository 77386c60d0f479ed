"""The round's close pairs (the grouping's recall): a large fleet's KD-tree prefilter leaves out no pair that the
all-pairs test finds."""

from __future__ import annotations

import numpy as np
import pytest

import lmmcodrive.experiment.episode as episode


def _fleet(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x0 = np.column_stack([rng.uniform(0, 20 * np.sqrt(n), (n, 2)), rng.uniform(-3, 3, n), rng.uniform(0, 10, n)])
    X = np.repeat(x0[:, None], 16, axis=1)
    X[..., :2] += np.linspace(0.0, 1.0, 16)[None, :, None] * rng.uniform(-8, 8, (n, 1, 2))
    return X


@pytest.mark.parametrize(("n", "seed"), [(30, 1), (60, 2), (100, 3), (150, 4)])
def test_the_prefilter_finds_every_close_pair(n, seed, monkeypatch):
    X = _fleet(n, seed)
    groups = [np.arange(0, n, 2), np.arange(1, n, 4)]
    follow = np.array([[1, 3], [5, 7]])
    got = episode.close_pairs(X, groups, 10, 0.2, follow=follow)
    a, b = episode._candidate_pairs(X[:, 1:11, :2], 8.0)
    monkeypatch.setattr(episode, "_candidate_pairs", lambda paths, reach: np.triu_indices(len(paths), 1))
    want = episode.close_pairs(X, groups, 10, 0.2, follow=follow)
    assert got == want and want[0] > 0  # the fleets are dense enough to have close pairs
    assert len(a) < n * (n - 1) // 2  # and sparse enough for the filter to drop pairs
    assert (a < b).all() and np.all(np.diff(a * n + b) > 0)  # triu order


def test_closest_approach_is_the_least_distance_between_two_plans():
    from lmmcodrive.plan import kernels

    xy = _fleet(12, 5)[:, 1:11, :2]
    a, b = np.triu_indices(12, 1)
    want = np.linalg.norm(xy[a, :, None] - xy[b, None, :], axis=-1).min(axis=(1, 2))
    assert np.allclose(np.sqrt(kernels.closest_approach(np.ascontiguousarray(xy), a, b)), want, rtol=1e-12)
