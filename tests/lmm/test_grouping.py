"""LMM graph evolution against a real HTTP server: the partition from the answer, unknown ids, the Manhattan
fallback, calls every k rounds, the hybrid, and answers that arrive after their latency."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lmmcodrive.config import apply_overrides
from lmmcodrive.experiment.groupings import make_grouping
from lmmcodrive.lmm.cache import AnswerCache
from lmmcodrive.lmm.client import LMMClient
from lmmcodrive.lmm.grouping import LMMGrouping, decode_groups
from lmmcodrive.lmm.parse import AnswerError
from lmmcodrive.lmm.session import LMMSession, RunBudget
from lmmcodrive.plan.grouping import ConditionalManhattan
from tests.lmm.server import Reply, error
from tests.support import released_world, small_config


@pytest.fixture(scope="module")
def world():
    return released_world(small_config(fleet={"vehicles": 6}), 3)


def _grouping(server, tmp_path, hybrid=False, **lmm):
    config = apply_overrides(small_config(fleet={"vehicles": 6}), {"lmm": {"base_url": server.url, **lmm}})
    client = LMMClient(server.url, config.lmm.model, retries=0, sleep=lambda s: None)
    session = LMMSession(
        config.lmm, client, AnswerCache(tmp_path / "c.sqlite"), RunBudget(100, 10**9), "ep", tmp_path / "l.jsonl"
    )
    return LMMGrouping(session, config, hybrid=hybrid), session


def _at(snapshot, time):
    return dataclasses.replace(snapshot, time=time)


def test_decode_groups_drops_and_counts_unknown_ids():
    lists, unknown = decode_groups('{"groups": [["V0", "V2", "V9"], ["V7"], [3, "v4"]]}', [0, 1, 2, 3, 4])
    assert lists == [[0, 2], [3, 4]] and unknown == 2
    with pytest.raises(AnswerError):
        decode_groups('{"groups": "V1 and V2"}', [0, 1, 2])


def test_the_models_lists_make_the_partition_and_the_prompt_shows_the_horizon(serve, tmp_path, world):
    server = serve(lambda b, n: json.dumps({"reasoning": "", "groups": [["V0", "V3"], ["V1", "V5", "V42"]]}))
    grouping, session = _grouping(server, tmp_path)
    result = grouping.partition(world.grouping_snapshot())
    assert sorted(map(sorted, (g.tolist() for g in result.id_groups if len(g) > 1))) == [[0, 3], [1, 5]]
    assert session.metrics()["lmm_unknown_ids"] == 1
    text = server.requests[0]["messages"][1]["content"][0]["text"]
    assert "planning horizon is 1.5 s" in text and "path ahead ends at" in text


def test_an_unusable_answer_lets_manhattan_decide(serve, tmp_path, world):
    server = serve(lambda b, n: error(500, "down"))
    grouping, session = _grouping(server, tmp_path)
    snap = world.grouping_snapshot()
    result = grouping.partition(snap)
    assert np.array_equal(result.adjacency, ConditionalManhattan(0.1, 15).partition(snap).adjacency)
    assert session.metrics()["lmm_fallback_call_failed"] == 1


def test_calls_every_k_rounds_reuse_the_last_answer(serve, tmp_path, world):
    server = serve(lambda b, n: json.dumps({"reasoning": "", "groups": [["V0", "V1"]]}))
    grouping, session = _grouping(server, tmp_path, group_every=3)
    snap = world.grouping_snapshot()
    results = [grouping.partition(_at(snap, t)) for t in (0.0, 1.0, 2.0, 3.0, 4.0)]
    assert session.metrics()["lmm_calls"] == 2  # rounds 0 and 3 (the second one a cache hit: same scene)
    for r in results:
        assert r.labels[0] == r.labels[1]


def test_the_hybrid_keeps_every_manhattan_link_and_adds_the_models(serve, tmp_path, world):
    server = serve(lambda b, n: json.dumps({"reasoning": "", "groups": [["V0", "V5"]]}))
    grouping, _ = _grouping(server, tmp_path, hybrid=True)
    snap = world.grouping_snapshot()
    result = grouping.partition(snap)
    base = ConditionalManhattan(0.1, 15).partition(snap).adjacency
    assert np.all(result.adjacency[base]) and result.adjacency[0, 5] and result.adjacency[5, 0]


def test_with_simulated_latency_the_answer_applies_after_it_and_one_call_is_in_flight(serve, tmp_path, world):
    server = serve(lambda b, n: Reply(content=json.dumps({"reasoning": "", "groups": [["V0", "V4"]]}), delay=0.3))
    grouping, session = _grouping(server, tmp_path, latency="simulated", group_every=1)
    snap = world.grouping_snapshot()
    first = grouping.partition(_at(snap, 10.0))  # asked at t = 10; the answer takes >= 0.3 s
    # until the answer arrives, the previous decision holds: here none yet, so Manhattan's
    assert np.array_equal(first.adjacency, ConditionalManhattan(0.1, 15).partition(snap).adjacency)
    later = grouping.partition(_at(snap, 11.0))
    assert later.labels[0] == later.labels[4]
    assert session.metrics()["lmm_calls"] == 2 and session.metrics()["lmm_skipped_busy"] == 0


def test_model_groupings_are_registered_and_need_a_session():
    import lmmcodrive.lmm  # noqa: F401

    with pytest.raises(Exception, match="asks a model"):
        make_grouping("lmm", 0.1, 15)
