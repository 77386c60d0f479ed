"""Supplementary text: exactly the snapshot's vehicles and requests, distances, determinism, the system message."""

from __future__ import annotations

import re

import numpy as np

from lmmcodrive.render.text import decision_message, system_message
from lmmcodrive.schedule import DistanceFirst
from tests.support import released_world, small_config


def _world():
    return released_world(small_config(fleet={"vehicles": 5}, demand={"initial_requests": 6}), 4)


def test_text_lists_exactly_the_snapshot():
    world = _world()
    snap = world.snapshot(with_distances=True)
    text = decision_message(snap)
    vehicles = re.findall(r"^V(\d+): (free|assigned|occupied), at \(([-\d.]+), ([-\d.]+)\)", text, re.M)
    assert [int(v[0]) for v in vehicles] == list(snap.vehicle_ids)
    assert all(v[1] == "free" for v in vehicles)
    assert np.allclose([[float(v[2]), float(v[3])] for v in vehicles], snap.x[:, :2], atol=0.051)
    requests = re.findall(r"^R(\d+): at", text, re.M)
    assert [int(r) for r in requests] == list(snap.request_ids)
    # the distance table: one row per free vehicle, one column per request, values = the snapshot's
    rows = re.findall(r"^V(\d+)\s+((?:\s*\d+)+)$", text, re.M)
    assert len(rows) == 5
    table = np.array([[float(c) for c in r[1].split()] for r in rows])
    assert np.allclose(table, snap.free_distance, atol=0.5)


def _table(text):
    """The distance table of a decision text as ``({vehicle id: distances}, [request ids])``."""
    lines = text.splitlines()
    k = next(n for n, line in enumerate(lines) if line.startswith("Driving distance"))
    columns = [int(c[1:]) for c in lines[k + 1].split()]
    rows = {}
    for line in lines[k + 2 :]:
        label, *cells = line.split()
        rows[int(label[1:])] = [float(c) for c in cells]
    return rows, columns


def test_each_distance_row_is_the_distances_of_the_vehicle_it_names():
    """The model reads each row by its label: every row names a free vehicle, each free vehicle has one row, and
    the row is that vehicle's own distances (with one vehicle busy, so that rows and ids do not line up by
    accident)."""
    world = _world()
    snapshot = world.dispatch_snapshot()
    world.apply_assignment({int(snapshot.request_ids[0]): int(snapshot.vehicle_ids[2])})
    snap = world.snapshot(with_distances=True)
    free = snap.vehicle_ids[snap.status == 0]
    rows, columns = _table(decision_message(snap))
    assert sorted(rows) == sorted(int(v) for v in free) and 2 not in rows
    assert columns == [int(r) for r in snap.request_ids]
    for row, v in enumerate(free):
        assert np.allclose(rows[int(v)], snap.free_distance[row], atol=0.5), v
    # the large-fleet form names, for each request, its nearest free vehicles and their own distances
    compact = decision_message(snap, nearest=2)
    for col, r in enumerate(snap.request_ids):
        (line,) = re.findall(rf"^R{r}: (.*)$", compact, re.M)
        named = [(int(v[1:]), float(d)) for v, d in (part.split() for part in line.split(", "))]
        nearest = np.argsort(snap.free_distance[:, col], kind="stable")[:2]
        assert [v for v, _ in named] == [int(free[k]) for k in nearest]
        assert all(abs(d - snap.free_distance[list(free).index(v), col]) <= 0.5 for v, d in named)


def test_text_after_assignment_names_states_and_destinations():
    world = _world()
    world.apply_assignment(DistanceFirst().assign(world.dispatch_snapshot()))
    text = decision_message(world.snapshot())
    assert text.count(": assigned,") == 5 and "going to pick up at" in text
    assert "none." not in text or len(world.pending) == 0


def test_text_is_deterministic():
    a, b = _world(), _world()
    assert decision_message(a.snapshot(with_distances=True)) == decision_message(b.snapshot(with_distances=True))


def test_system_message_covers_environment_colours_units_and_task(town):
    text = system_message(town)
    for phrase in (
        "right-hand traffic",
        "broken line",
        "double solid",
        "green = free",
        "yellow = occupied",
        "blue = assigned",
        "Red squares",
        "metres",
        "degrees",
        "gridtown",
        "8 junctions",
        "JSON",
        "legend",
    ):
        assert phrase in text, phrase
    graph = system_message(town, variant="graph")
    assert "groups" in graph and "Red squares" not in graph
