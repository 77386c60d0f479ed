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
