"""Graph helpers below the planners and the simulation (both join vehicles into groups: graph evolution's groups,
the planner's coupled sets, the simulation's knots)."""

from __future__ import annotations

import functools

import numba as nb
import numpy as np

from lmmcodrive.plan.kernels.common import JIT


def components(n: int, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` vertices joined by ``pairs: (P, 2)`` (union-find): their number and a label
    per vertex, numbered in order of their smallest vertex. About a microsecond for a handful of vehicles, where
    scipy's ``connected_components`` costs a third of a millisecond per call (it runs every round, several times)."""
    labels = np.empty(n, dtype=np.int64)
    count = _union_find(np.ascontiguousarray(np.asarray(pairs, dtype=np.int64).reshape(-1, 2)), labels)
    return count, labels


@nb.njit(**JIT)
def _union_find(pairs, labels):
    n = labels.shape[0]
    parent = np.arange(n)
    for k in range(pairs.shape[0]):
        ra, rb = pairs[k, 0], pairs[k, 1]
        while parent[ra] != ra:
            parent[ra] = parent[parent[ra]]
            ra = parent[ra]
        while parent[rb] != rb:
            parent[rb] = parent[parent[rb]]
            rb = parent[rb]
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    # a component's root is its smallest vertex, met first in this scan: labels in order of smallest vertex
    count = 0
    for a in range(n):
        r = a
        while parent[r] != r:
            r = parent[r]
        if r == a:
            labels[a] = count
            count += 1
        else:
            labels[a] = labels[r]
    return count


def groups_of(labels: np.ndarray) -> tuple[np.ndarray, ...]:
    """The vertices (ascending) of each label of ``components``, the largest group first, equal sizes in order of
    their smallest vertex."""
    labels = np.asarray(labels)
    if not len(labels):
        return ()
    counts = np.bincount(labels)
    parts = np.split(np.argsort(labels, kind="stable"), np.cumsum(counts)[:-1])
    return tuple(parts[k] for k in np.argsort(-counts, kind="stable"))


@functools.lru_cache(maxsize=256)
def all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``i < j`` of ``n`` vertices, ``np.triu_indices(n, 1)``, read-only and kept: that call takes 50-80 us,
    more than most of the checks it serves, and the planners ask for it several times a round."""
    a, b = np.triu_indices(n, k=1)
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b
