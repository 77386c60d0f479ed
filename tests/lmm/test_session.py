"""One episode's conversation with the model: repair, fallback reasons, circuit breaker, spend guard, cache,
replay, and the ``lmm.jsonl`` lines, against a real HTTP server."""

from __future__ import annotations

import json

import pytest

from lmmcodrive.config import LMMConfig
from lmmcodrive.errors import ReplayMiss
from lmmcodrive.lmm.cache import AnswerCache
from lmmcodrive.lmm.client import LMMClient
from lmmcodrive.lmm.parse import AnswerError, extract_json
from lmmcodrive.lmm.prompts import load_template
from lmmcodrive.lmm.session import LMMSession, Prompt, RunBudget
from tests.lmm.server import error


def _prompt(text="How many?"):
    return Prompt("schedule", load_template("check"), "system text", text, images=[(b"\x89PNG", "k1")])


def _decode(text):
    value = extract_json(text).get("vehicles")
    if not isinstance(value, int):
        raise AnswerError("invalid", f"vehicles must be an integer, got {value!r}")
    if value == 0:
        raise AnswerError("empty", "zero vehicles")
    return value


def _session(server, tmp_path, budget=None, cache=True, **lmm):
    config = LMMConfig(base_url=server.url if server else None, model="scripted", **lmm)
    client = LMMClient(server.url, "scripted", retries=lmm.get("retries", 0), sleep=lambda s: None) if server else None
    store = AnswerCache(tmp_path / "cache.sqlite") if cache else None
    budget = budget or RunBudget(config.max_calls, config.max_tokens)
    return LMMSession(config, client, store, budget, "lmm-ep1", tmp_path / "lmm.jsonl")


def _lines(tmp_path):
    return [json.loads(x) for x in (tmp_path / "lmm.jsonl").read_text().splitlines()]


def test_a_valid_answer_is_the_decision_and_one_log_line(serve, tmp_path):
    server = serve(lambda b, n: 'Here you go: {"vehicles": 3}')
    s = _session(server, tmp_path)
    out = s.ask(_prompt(), 12.5, _decode)
    s.close()
    assert (out.decision, out.fallback, out.calls) == (3, None, 1)
    (line,) = _lines(tmp_path)
    assert line["kind"] == "schedule" and line["time"] == 12.5 and line["decision"] == 3
    assert line["template"] == "check" and line["template_version"] == 1 and line["model"] == "scripted"
    assert line["response"] == 'Here you go: {"vehicles": 3}' and line["replayed"] is False
    assert line["prompt_tokens"] > 0 and line["latency"] > 0 and line["fallback"] is None
    assert s.metrics()["lmm_calls"] == 1 and s.metrics()["lmm_fallbacks"] == 0


def test_an_invalid_answer_gets_one_repair_turn_quoting_the_error(serve, tmp_path):
    server = serve(lambda b, n: '{"vehicles": "three"}' if n == 0 else '{"vehicles": 3}')
    s = _session(server, tmp_path)
    out = s.ask(_prompt(), 0.0, _decode)
    assert out.decision == 3 and out.calls == 2
    repair = server.requests[1]["messages"]
    assert repair[-2] == {"role": "assistant", "content": '{"vehicles": "three"}'}
    assert "vehicles must be an integer, got 'three'" in repair[-1]["content"]
    first, second = _lines(tmp_path)
    assert first["errors"] and first["fallback"] is None and second["kind"] == "repair" and second["decision"] == 3


@pytest.mark.parametrize(
    ("answers", "reason"),
    [
        (["not json", "still not json"], "no_json"),
        (['{"vehicles": "x"}', '{"vehicles": "y"}'], "invalid"),
        (["", ""], "no_content"),
    ],
)
def test_a_failed_repair_falls_back_under_the_repairs_reason(serve, tmp_path, answers, reason):
    server = serve(lambda b, n: answers[n])
    s = _session(server, tmp_path)
    out = s.ask(_prompt(), 0.0, _decode)
    assert out.decision is None and out.fallback == reason
    m = s.metrics()
    assert m["lmm_fallbacks"] == 1 and m[f"lmm_fallback_{reason}"] == 1 and m["lmm_calls"] == 2
    assert _lines(tmp_path)[-1]["fallback"] == reason


def test_an_empty_decision_falls_back_without_repair(serve, tmp_path):
    server = serve(lambda b, n: '{"vehicles": 0}')
    s = _session(server, tmp_path)
    assert s.ask(_prompt(), 0.0, _decode).fallback == "empty"
    assert len(server.requests) == 1 and s.metrics()["lmm_fallback_empty"] == 1


def test_consecutive_failures_open_the_circuit_breaker_for_the_cooldown(serve, tmp_path, caplog):
    server = serve(lambda b, n: error(500, "down"))
    s = _session(server, tmp_path, max_failures=3, cooldown=60.0)
    reasons = [s.ask(_prompt(f"q{k}"), t, _decode).fallback for k, t in enumerate([0, 10, 20, 30, 70, 80, 90, 100])]
    # three failed calls open it at t = 20 until 80; the call at 80 fails, and two more open it again
    assert reasons == ["call_failed"] * 3 + ["circuit_open"] * 2 + ["call_failed"] * 3
    assert len(server.requests) == 6
    assert sum("not calling the model" in r.getMessage() for r in caplog.records) == 1  # said once
    m = s.metrics()
    assert m["lmm_fallback_call_failed"] == 6 and m["lmm_fallback_circuit_open"] == 2


def test_the_spend_guard_stops_calls_across_the_episodes_of_a_run(serve, tmp_path):
    server = serve(lambda b, n: '{"vehicles": 3}')
    budget = RunBudget(max_calls=2, max_tokens=10**9)
    a = _session(server, tmp_path, budget=budget, cache=False)
    b = _session(server, tmp_path, budget=budget, cache=False)
    assert a.ask(_prompt("1"), 0, _decode).decision == 3
    assert b.ask(_prompt("2"), 0, _decode).decision == 3
    assert b.ask(_prompt("3"), 10, _decode).fallback == "budget"
    assert len(server.requests) == 2 and budget.calls == 2 and b.metrics()["lmm_fallback_budget"] == 1


def test_record_then_replay_gives_the_same_answers_without_the_network(serve, tmp_path):
    server = serve(lambda b, n: f'{{"vehicles": {n + 1}}}')
    rec = _session(server, tmp_path)
    first = [rec.ask(_prompt(q), t, _decode).decision for q, t in (("a", 0), ("b", 10))]
    rec.close()
    again = _session(server, tmp_path)  # record mode reads through: no new request
    assert again.ask(_prompt("a"), 0, _decode).decision == first[0] and len(server.requests) == 2
    replay = LMMSession(
        LMMConfig(cache_mode="replay", model="scripted"),
        None,
        AnswerCache(tmp_path / "cache.sqlite"),
        RunBudget(0, 0),
        "lmm-ep1",
        tmp_path / "replay.jsonl",
    )
    out = [replay.ask(_prompt(q), t, _decode) for q, t in (("a", 0), ("b", 10))]
    assert [o.decision for o in out] == first and len(server.requests) == 2
    assert replay.metrics()["lmm_replayed"] == 2
    with pytest.raises(ReplayMiss, match=r"lmm-ep1 at t = 20.0 s \(schedule decision\)"):
        replay.ask(_prompt("never asked"), 20.0, _decode)


def test_another_model_on_the_same_cache_file_asks_its_own_question(serve, tmp_path):
    """Answers are cached per model: a second session with another model name on the same cache file sends the
    question again and replays nothing (two models never share answers)."""
    server = serve(lambda b, n: f'{{"vehicles": {n + 1}}}')
    first = _session(server, tmp_path)
    assert first.ask(_prompt("a"), 0, _decode).decision == 1
    first.close()
    config = LMMConfig(base_url=server.url, model="another-model")
    client = LMMClient(server.url, "another-model", retries=0, sleep=lambda s: None)
    other = LMMSession(config, client, AnswerCache(tmp_path / "cache.sqlite"), RunBudget(10, 10**6), "lmm-ep1")
    assert other.ask(_prompt("a"), 0, _decode).decision == 2
    assert len(server.requests) == 2 and server.requests[1]["model"] == "another-model"
    assert other.metrics()["lmm_replayed"] == 0
    again = _session(server, tmp_path)  # the first model's answer is still there for it
    assert again.ask(_prompt("a"), 0, _decode).decision == 1 and len(server.requests) == 2


def test_the_key_depends_on_the_image_data_not_on_png_bytes(serve, tmp_path):
    server = serve(lambda b, n: '{"vehicles": 3}')
    s = _session(server, tmp_path)
    p1 = _prompt()
    p2 = _prompt()
    p2.images = [(b"other bytes, same data", "k1")]
    s.ask(p1, 0, _decode)
    s.ask(p2, 0, _decode)
    assert len(server.requests) == 1  # same image key: a hit
    p3 = _prompt()
    p3.images = [(b"\x89PNG", "k2")]
    s.ask(p3, 0, _decode)
    assert len(server.requests) == 2
