"""Graph helpers below the planners and the simulation (both join vehicles into groups: graph evolution's groups,
the planner's coupled sets, the simulation's knots)."""

from __future__ import annotations

import numpy as np


def components(n: int, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` vertices joined by ``pairs: (P, 2)`` (union-find): their number and a label
    per vertex, numbered in order of their smallest vertex. A few microseconds for a handful of vehicles, where
    scipy's ``connected_components`` costs a third of a millisecond per call."""
    parent = list(range(n))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in np.asarray(pairs, dtype=int).reshape(-1, 2).tolist():
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    _, labels = np.unique([root(a) for a in range(n)], return_inverse=True)
    return (int(labels.max()) + 1 if n else 0), labels.astype(int)
