"""Graph helpers below the planners and the simulation (both join vehicles into groups: graph evolution's groups,
the planner's coupled sets, the simulation's knots)."""

from __future__ import annotations

import functools

import numba as nb
import numpy as np

from lmmcodrive.jit import JIT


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
    order, ends = np.argsort(labels, kind="stable"), np.cumsum(counts).tolist()
    starts = [0, *ends[:-1]]  # slices of the sorted vertices (``np.split`` costs ten times as much per group)
    return tuple(order[starts[k] : ends[k]] for k in np.argsort(-counts, kind="stable").tolist())


@functools.lru_cache(maxsize=256)
def all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``i < j`` of ``n`` vertices, ``np.triu_indices(n, 1)``, read-only and kept: that call takes 50-80 us,
    more than most of the checks it serves, and the planners ask for it several times a round."""
    a, b = np.triu_indices(n, k=1)
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


def strong_components(k: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """A label ``(k,)`` per vertex of the directed graph ``src[e] -> dst[e]`` that two vertices share when each
    reaches the other (Tarjan's algorithm; scipy's ``connected_components(connection="strong")`` costs a third of
    a millisecond a call, and the coupling asks up to three times a round)."""
    labels = np.empty(k, dtype=np.int64)
    _tarjan(np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64), labels)
    return labels


@nb.njit(**JIT)
def _out_edges(k, src, dst):
    """The edges ``src[e] -> dst[e]`` out of each of ``k`` vertices as compressed rows: ``adj[start[u]:start[u +
    1]]`` are the heads of u's edges, in edge order."""
    m = src.shape[0]
    start = np.zeros(k + 1, dtype=np.int64)
    for e in range(m):
        start[src[e] + 1] += 1
    for u in range(k):
        start[u + 1] += start[u]
    adj, fill = np.empty(m, dtype=np.int64), start[:-1].copy()
    for e in range(m):
        adj[fill[src[e]]] = dst[e]
        fill[src[e]] += 1
    return start, adj


@nb.njit(**JIT)
def _tarjan(src, dst, labels):
    k = labels.shape[0]
    start, adj = _out_edges(k, src, dst)
    index, low = np.full(k, -1, dtype=np.int64), np.zeros(k, dtype=np.int64)
    on_stack = np.zeros(k, dtype=np.bool_)
    stack, frames, next_edge = np.empty(k, dtype=np.int64), np.empty(k, dtype=np.int64), np.empty(k, dtype=np.int64)
    top, counter, comp = 0, 0, 0
    for root in range(k):
        if index[root] >= 0:
            continue
        frames[0], next_edge[0] = root, start[root]
        index[root] = low[root] = counter
        counter += 1
        stack[top] = root
        top += 1
        on_stack[root] = True
        depth = 1
        while depth > 0:  # the depth-first search, its call stack kept by hand
            v, e = frames[depth - 1], next_edge[depth - 1]
            if e < start[v + 1]:
                next_edge[depth - 1] = e + 1
                w = adj[e]
                if index[w] < 0:
                    index[w] = low[w] = counter
                    counter += 1
                    stack[top] = w
                    top += 1
                    on_stack[w] = True
                    frames[depth], next_edge[depth] = w, start[w]
                    depth += 1
                elif on_stack[w]:
                    low[v] = min(low[v], index[w])
                continue
            if low[v] == index[v]:  # v roots a component: pop it
                while True:
                    top -= 1
                    w = stack[top]
                    on_stack[w] = False
                    labels[w] = comp
                    if w == v:
                        break
                comp += 1
            depth -= 1
            if depth > 0:
                u = frames[depth - 1]
                low[u] = min(low[u], low[v])
    return comp


def longest_path_levels(k: int, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """The level ``(k,)`` of each vertex of a directed acyclic graph with edges ``before[e] -> after[e]``: 0 for a
    vertex no edge enters, else one more than the highest level before it (Kahn's order; the coupling's levels of
    groups, ``plan.coupling``). Edges on a cycle leave their vertices' levels unfinished: the caller passes none."""
    level = np.zeros(k, dtype=np.int64)
    _kahn_levels(np.asarray(before, dtype=np.int64).reshape(-1), np.asarray(after, dtype=np.int64).reshape(-1), level)
    return level


@nb.njit(**JIT)
def _kahn_levels(before, after, level):
    k = level.shape[0]
    start, adj = _out_edges(k, before, after)
    indegree = np.zeros(k, dtype=np.int64)
    for e in range(after.shape[0]):
        indegree[after[e]] += 1
    ready = np.empty(k, dtype=np.int64)
    top = 0
    for u in range(k):
        if indegree[u] == 0:
            ready[top] = u
            top += 1
    while top > 0:
        top -= 1
        u = ready[top]
        for e in range(start[u], start[u + 1]):
            w = adj[e]
            level[w] = max(level[w], level[u] + 1)
            indegree[w] -= 1
            if indegree[w] == 0:
                ready[top] = w
                top += 1


@nb.njit(**JIT)
def _heap_push(heap, size, key, item):
    """Push ``item`` into the binary heap ``heap[:size]`` of items ordered by ``(key[item], item)`` (items are
    numbered in push order, so equal keys pop first in, as a counter breaks heapq's ties)."""
    k = size
    heap[k] = item
    while k > 0:
        parent = (k - 1) // 2
        a, b = heap[k], heap[parent]
        if key[a] < key[b] or (key[a] == key[b] and a < b):
            heap[k], heap[parent] = b, a
            k = parent
        else:
            break
    return size + 1


@nb.njit(**JIT)
def _heap_pop(heap, size, key):
    """Pop the least item of ``heap[:size]`` (``_heap_push``'s order); returns it and the new size."""
    top = heap[0]
    size -= 1
    heap[0] = heap[size]
    k = 0
    while True:
        left, right, least = 2 * k + 1, 2 * k + 2, k
        for c in (left, right):
            if c < size:
                a, b = heap[c], heap[least]
                if key[a] < key[b] or (key[a] == key[b] and a < b):
                    least = c
        if least == k:
            return top, size
        heap[k], heap[least] = heap[least], heap[k]
        k = least


@nb.njit(**JIT)
def _grown(a, size):
    """``a`` with room for twice ``size`` entries (its first ``size`` kept)."""
    out = np.empty(2 * size + 16, dtype=a.dtype)
    out[:size] = a[:size]
    return out


@nb.njit(**JIT)
def astar_path(start, adj, weight, heuristic, source, target):
    """A* from vertex ``source`` to ``target`` over the compressed rows ``adj[start[u]:start[u + 1]]`` (the heads of
    u's edges) with edge weights ``weight`` (NaN: the edge is hidden) and a heuristic per vertex: the path as
    vertices (empty if there is none). networkx's ``astar_path`` step for step (its queue ordered by estimate,
    then push order; a vertex pushed again only for a strictly cheaper way; its parent fixed when it is
    expanded), so equal-cost ties are broken as networkx breaks them and the path is the one it returns."""
    n = start.shape[0] - 1
    cap = adj.shape[0] + 16
    f = np.empty(cap)  # per push: estimate, cost so far, vertex, parent (-1: none)
    g = np.empty(cap)
    vertex = np.empty(cap, dtype=np.int64)
    parent = np.empty(cap, dtype=np.int64)
    heap = np.empty(cap, dtype=np.int64)
    queued = np.zeros(n, dtype=np.bool_)
    queued_cost = np.empty(n)
    queued_h = np.empty(n)
    explored = np.full(n, -2, dtype=np.int64)  # -2: not expanded; -1: expanded as the source (no parent)
    pushes, size = 1, 0
    f[0], g[0], vertex[0], parent[0] = 0.0, 0.0, source, -1
    size = _heap_push(heap, size, f, 0)
    while size > 0:
        r, size = _heap_pop(heap, size, f)
        cur, dist = vertex[r], g[r]
        if cur == target:
            path = [cur]
            node = parent[r]
            while node != -1:
                path.append(node)
                node = explored[node]
            out = np.empty(len(path), dtype=np.int64)
            for k in range(len(path)):
                out[k] = path[len(path) - 1 - k]
            return out
        if explored[cur] != -2:
            if explored[cur] == -1:
                continue
            if queued_cost[cur] < dist:
                continue
        explored[cur] = parent[r]
        for e in range(start[cur], start[cur + 1]):
            w = weight[e]
            if w != w:
                continue
            nxt = adj[e]
            cost = dist + w
            if queued[nxt]:
                if queued_cost[nxt] <= cost:
                    continue
                h = queued_h[nxt]
            else:
                h = heuristic[nxt]
            queued[nxt], queued_cost[nxt], queued_h[nxt] = True, cost, h
            if pushes == f.shape[0]:  # a heuristic that is not consistent expands vertices again
                f, g, heap = _grown(f, pushes), _grown(g, pushes), _grown(heap, pushes)
                vertex, parent = _grown(vertex, pushes), _grown(parent, pushes)
            f[pushes], g[pushes], vertex[pushes], parent[pushes] = cost + h, cost, nxt, cur
            size = _heap_push(heap, size, f, pushes)
            pushes += 1
    return np.zeros(0, dtype=np.int64)


@nb.njit(**JIT)
def dijkstra_from(start, adj, weight, source):
    """Single-source Dijkstra over ``astar_path``'s compressed rows and weights: the distance ``(n,)`` to every
    vertex (inf: unreached) and the predecessor on its path (-1: none), networkx's ``single_source_dijkstra``
    step for step (its queue ordered by distance, then push order; a vertex's path through the vertex that last
    lowered its distance)."""
    n = start.shape[0] - 1
    cap = adj.shape[0] + 1  # each vertex is settled once, so each edge pushes at most once, after the source
    d = np.empty(cap)
    vertex = np.empty(cap, dtype=np.int64)
    heap = np.empty(cap, dtype=np.int64)
    dist = np.full(n, np.inf)
    done = np.zeros(n, dtype=np.bool_)
    seen = np.full(n, np.inf)
    was_seen = np.zeros(n, dtype=np.bool_)
    pred = np.full(n, -1, dtype=np.int64)
    seen[source], was_seen[source] = 0.0, True
    d[0], vertex[0] = 0.0, source
    pushes, size = 1, 0
    size = _heap_push(heap, size, d, 0)
    while size > 0:
        r, size = _heap_pop(heap, size, d)
        v = vertex[r]
        if done[v]:
            continue
        done[v] = True
        dist[v] = d[r]
        for e in range(start[v], start[v + 1]):
            w = weight[e]
            if w != w:
                continue
            u = adj[e]
            vu = dist[v] + w
            if done[u]:
                continue
            if not was_seen[u] or vu < seen[u]:
                seen[u], was_seen[u] = vu, True
                d[pushes], vertex[pushes] = vu, u
                size = _heap_push(heap, size, d, pushes)
                pushes += 1
                pred[u] = v
    return dist, pred
