"""The LMM dispatcher's prompt and answer handling: what the model is sent, how answers are checked."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from lmmcodrive.lmm.images import choose_frame, choose_frames, image_key
from lmmcodrive.lmm.integrator import schedule_prompt
from lmmcodrive.lmm.parse import AnswerError
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.schedule.lmm import decode_assignment
from tests.support import released_world, shared_map, small_config


def _world(config=None):
    config = config or small_config(fleet={"vehicles": 5}, demand={"initial_requests": 6})
    return released_world(config, 4), config


@pytest.fixture(scope="module")
def scene():
    world, config = _world()
    snapshot = world.dispatch_snapshot()
    return world, config, snapshot, world.snapshot(free_distance=snapshot.distance)


def test_the_prompt_carries_the_distance_table_the_frame_and_the_ids_of_the_image(scene):
    _, config, _, snap = scene
    prompt = schedule_prompt(snap, config, BEVRenderer())
    assert "Driving distance [m] from each free vehicle to each pending request" in prompt.user
    assert re.search(r"The image shows (the whole map|a \d+ m square)", prompt.user)
    for v in snap.vehicle_ids:
        assert f"V{v}:" in prompt.user
    for r in snap.request_ids:
        assert f"R{r}:" in prompt.user
    assert all(png.startswith(b"\x89PNG") for png, _ in prompt.images) and prompt.template.label == "schedule/v1"
    assert "right-hand traffic" in prompt.system
    # the same scene gives the same keys; a moved vehicle another
    assert [k for _, k in prompt.images] == [k for _, k in schedule_prompt(snap, config, BEVRenderer()).images]
    moved = snap.x.copy()
    moved[0, 0] += 1.0
    frame = choose_frame(snap, config.lmm.frame_margin, config.lmm.frame_min)
    other = type(snap)(**{**snap.__dict__, "x": moved})
    assert image_key(other, frame, 768, "schedule") != image_key(snap, frame, 768, "schedule")


def _answer(pairs):
    return json.dumps({"reasoning": "r", "assignments": [{"request": r, "vehicle": v} for r, v in pairs]})


def test_answers_are_accepted_with_labels_or_integers_and_may_be_partial(scene):
    _, _, snapshot, _ = scene
    r0, r1 = (int(r) for r in snapshot.request_ids[:2])
    v0, v1 = (int(v) for v in snapshot.vehicle_ids[:2])
    assert decode_assignment(_answer([(f"R{r0}", f"V{v0}"), (r1, v1)]), snapshot) == {r0: v0, r1: v1}
    assert decode_assignment("Plan: " + _answer([(f"R{r0}", f"V{v0}")]) + " done", snapshot) == {r0: v0}
    assert decode_assignment(json.dumps({"assignments": {f"R{r0}": f"V{v1}"}}), snapshot) == {r0: v1}


@pytest.mark.parametrize(
    ("pairs", "message"),
    [
        ([("R999", "V0")], "request R999 is not pending"),
        ([("R{r0}", "V99")], "vehicle V99 is not free"),
        ([("R{r0}", "V{v0}"), ("R{r1}", "V{v0}")], "is assigned twice"),
        ([("R{r0}", "V{v0}"), ("R{r0}", "V{v1}")], "request R{r0} is assigned twice"),
        ([("R{r0}", "car")], "'car' is not a V id"),
    ],
)
def test_invalid_answers_say_what_is_wrong_in_the_images_ids(scene, pairs, message):
    _, _, snapshot, _ = scene
    ids = {"r0": snapshot.request_ids[0], "r1": snapshot.request_ids[1], "v0": snapshot.vehicle_ids[0]}
    ids["v1"] = snapshot.vehicle_ids[1]
    pairs = [(r.format(**ids), v.format(**ids)) for r, v in pairs]
    with pytest.raises(AnswerError, match=re.escape(message.format(**ids))) as err:
        decode_assignment(_answer(pairs), snapshot)
    assert err.value.reason == "invalid"


def test_an_empty_answer_while_vehicles_and_requests_wait_is_its_own_reason(scene):
    _, _, snapshot, _ = scene
    with pytest.raises(AnswerError) as err:
        decode_assignment(_answer([]), snapshot)
    assert err.value.reason == "empty"
    with pytest.raises(AnswerError) as err:
        decode_assignment('{"reasoning": "no list"}', snapshot)
    assert err.value.reason == "invalid"


@pytest.mark.parametrize("name", ["Town04", "Town10HD"])
def test_on_any_town_every_image_keeps_cars_legible_and_shows_every_subject(name):
    config = small_config(map={"name": str(shared_map(name))}, fleet={"vehicles": 10}, demand={"initial_requests": 10})
    world, config = _world(config)
    snapshot = world.dispatch_snapshot()
    snap = world.snapshot(free_distance=snapshot.distance)
    c = config.lmm
    frames = choose_frames(snap, c.frame_margin, c.frame_min, "schedule", c.image_size / c.min_scale, c.max_images)
    assert 1 <= len(frames) <= c.max_images

    # every free vehicle and request is inside some image, and cars are at least 8 px long in each
    def seen(p):
        return any(np.all(np.abs(p - np.array(f.center)) <= f.side / 2) for f in frames)

    assert all(seen(p) for p in np.concatenate([snap.centres[snap.status == 0], snap.request_xy]))
    for f in frames:
        assert c.image_size / f.side * config.vehicle.length >= 8.0, f
    prompt = schedule_prompt(snap, config, BEVRenderer())
    assert len(prompt.images) == len(frames)
    if len(frames) > 1:
        assert all(f"Image {k + 1} shows" in prompt.user for k in range(len(frames)))
