"""The LMM at 100 CAVs: a question stays within ``lmm.prompt_budget`` (by the scripted server's count, images
included), and every free vehicle and pending request is in it and can be assigned."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np

from lmmcodrive.config import LMMConfig
from lmmcodrive.lmm.cache import AnswerCache
from lmmcodrive.lmm.client import LMMClient
from lmmcodrive.lmm.integrator import group_prompt, schedule_prompt
from lmmcodrive.lmm.session import LMMSession, RunBudget
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.schedule.lmm import LMMDispatcher
from tests.lmm.server import estimate_prompt_tokens, question_text
from tests.support import released_world, small_config


def _fleet(n=100):
    config = small_config(fleet={"vehicles": n}, demand={"initial_requests": n, "request_points": 2 * n,
                                                         "point_separation": 3.0})  # fmt: skip
    return released_world(config, 1), config


def _session(server, tmp_path, config):
    lmm = LMMConfig(base_url=server.url, model="scripted")
    client = LMMClient(server.url, "scripted", retries=0, sleep=lambda s: None)
    budget = RunBudget(lmm.max_calls, lmm.max_tokens)
    return LMMSession(lmm, client, AnswerCache(tmp_path / "c.sqlite"), budget, "lmm-ep1", tmp_path / "lmm.jsonl")


def test_a_scheduling_question_at_100_cavs_fits_the_budget_and_any_free_vehicle_can_take_any_request(serve, tmp_path):
    world, config = _fleet()
    snapshot = world.dispatch_snapshot()
    assert len(snapshot.vehicle_ids) == 100 and len(snapshot.request_ids) == 100
    scene = world.snapshot(free_distance=snapshot.distance)
    snapshot = dataclasses.replace(snapshot, scene=lambda: scene)
    far = {}  # each request to the free vehicle farthest from it: pairs the pruned table does not list

    def farthest(body, n):
        text = question_text(body)
        free = re.findall(r"^(V\d+) free ", text, re.M)
        requests = re.findall(r"^(R\d+) \(", text, re.M)
        assert len(free) == 100 and len(requests) == 100  # every free vehicle and request is in the prompt
        order = np.argsort(-snapshot.distance, axis=0)
        used = set()
        for col, r in enumerate(snapshot.request_ids):
            v = next(int(snapshot.vehicle_ids[row]) for row in order[:, col] if row not in used)
            used.add(list(snapshot.vehicle_ids).index(v))
            far[int(r)] = v
        pairs = [{"request": f"R{r}", "vehicle": f"V{v}"} for r, v in far.items()]
        return json.dumps({"reasoning": "far", "assignments": pairs})

    server = serve(farthest)
    dispatcher = LMMDispatcher(_session(server, tmp_path, config), config)
    decision = dispatcher.assign(snapshot)
    assert decision == far and len(decision) == 100
    (body,) = server.requests
    assert estimate_prompt_tokens(body) <= LMMConfig().prompt_budget
    # the distance lines name the nearest free vehicles, not the one each request got
    assert "from its 3 nearest free vehicles" in question_text(body)


def test_the_full_text_is_kept_where_it_fits():
    world, config = _fleet(10)
    snapshot = world.dispatch_snapshot()
    prompt = schedule_prompt(world.snapshot(free_distance=snapshot.distance), config, BEVRenderer())
    assert "Driving distance [m] from each free vehicle to each pending request" in prompt.user


def test_a_grouping_question_at_100_cavs_fits_the_budget_and_lists_every_vehicle():
    world, config = _fleet()
    scene = world.snapshot(planned_xy=world.paths_ahead(1.5))
    prompt = group_prompt(scene, config, BEVRenderer())
    assert prompt.estimated_tokens() <= config.lmm.prompt_budget
    assert all(re.search(rf"^V{v}[: ]", prompt.user, re.M) for v in scene.vehicle_ids)
