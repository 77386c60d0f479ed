"""Whole episodes with the model in the loop, through the CLI, against a real HTTP server: LMM scheduling and
grouping, the hybrid with simulated latency, record then replay, answers no model should give, a dead endpoint,
and the key absent from everything the run writes."""

from __future__ import annotations

import csv
import json
import socket

import pytest

from lmmcodrive.cli import main
from tests.lmm.conftest import SECRET
from tests.lmm.server import error, llama_cpp_python, llama_server, prose, reading_model, vllm_old

pytestmark = pytest.mark.slow

SHORT = ["--vehicles", "4", "--duration", "20", "--time-cap", "90", "--episodes", "1"]


def _run(tmp_path, name, *args):
    out = tmp_path / name
    rc = main(["compare", *SHORT, "--out", str(out), "--lmm-cache", str(tmp_path / "cache.sqlite"), *args])
    return rc, out


def _jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _no_secret_anywhere(*roots):
    for root in roots:
        files = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file()]
        for f in files:
            assert SECRET.encode() not in f.read_bytes(), f


def test_lmm_scheduling_and_grouping_then_an_identical_replay_without_network(serve, tmp_path, monkeypatch, capsys):
    server = serve(reading_model)
    rc, rec = _run(tmp_path, "rec", "--methods", "lmm", "--grouping", "lmm", "--lmm-base-url", server.url)
    assert rc == 0
    printed = capsys.readouterr()
    assert "at most 9 scheduling and 90 grouping calls per cell" in printed.err
    lines = _jsonl(rec / "episodes" / "lmm-ep1" / "lmm.jsonl")
    kinds = {line["kind"] for line in lines}
    assert {"schedule", "group"} <= kinds
    assert all(line["fallback"] is None for line in lines)  # the reading model always answers validly
    schedule = [line for line in lines if line["kind"] == "schedule"]
    assert schedule[0]["decision"] and schedule[0]["decision"][0]["vehicle"].startswith("V")
    metrics = json.loads((rec / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert metrics["lmm_calls"] == len(lines) and metrics["lmm_tokens"] > 0 and metrics["served"] > 0
    assert f"LMM calls {metrics['lmm_calls']}" in printed.out
    meta = json.loads((rec / "run.json").read_text())
    assert meta["lmm"]["model"] == "gpt-4o" and meta["lmm"]["endpoint_host"] == f"127.0.0.1:{server.port}"
    assert meta["lmm"]["cache"] == str(tmp_path / "cache.sqlite")
    asked = len(server.requests)

    # replay: no endpoint, no key, no request; the same table and the same decisions
    monkeypatch.delenv("OPENAI_API_KEY")
    rc, rep = _run(tmp_path, "rep", "--methods", "lmm", "--grouping", "lmm", "--lmm-cache-mode", "replay")
    assert rc == 0 and len(server.requests) == asked
    assert (rep / "table1.md").read_text() == (rec / "table1.md").read_text()
    replayed = _jsonl(rep / "episodes" / "lmm-ep1" / "lmm.jsonl")
    assert [(x["kind"], x["time"], x["decision"]) for x in replayed] == [
        (x["kind"], x["time"], x["decision"]) for x in lines
    ]
    assert all(x["replayed"] for x in replayed)
    _no_secret_anywhere(rec, rep, tmp_path / "cache.sqlite")


def test_the_hybrid_with_simulated_latency_runs_and_counts_what_it_drops(serve, tmp_path):
    server = serve(reading_model)
    cfg = tmp_path / "lmm.yaml"
    cfg.write_text("lmm:\n  latency: simulated\n  group_every: 2\n")
    rc, out = _run(
        tmp_path,
        "hyb",
        "--methods",
        "lmm,df",
        "--grouping",
        "lmm+manhattan",
        "--lmm-base-url",
        server.url,
        "--config",
        str(cfg),
    )
    assert rc == 0
    m = json.loads((out / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert m["lmm_calls"] > 0 and m["lmm_fallbacks"] == 0 and "lmm_dropped" in m
    group_lines = [x for x in _jsonl(out / "episodes" / "df-ep1" / "lmm.jsonl") if x["kind"] == "group"]
    assert len(group_lines) == 45  # every second of 90 rounds
    _no_secret_anywhere(out)


def test_answers_no_model_should_give_fall_back_to_df_and_the_episode_completes(serve, tmp_path):
    answers = ["I would send the closest car.", '{"assignments": [{"request": "R1", "vehicle": "V99"}]}']
    server = serve(lambda body, n: answers[n % 2])
    rc, out = _run(tmp_path, "bad", "--methods", "lmm", "--lmm-base-url", server.url)
    assert rc == 3  # the model decided nothing: a failed cell
    m = json.loads((out / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert m["lmm_fallbacks"] >= 1 and m["lmm_fallback_invalid"] == m["lmm_fallbacks"]  # repair answer is invalid
    assert m["served"] > 0  # DF decided instead
    lines = _jsonl(out / "episodes" / "lmm-ep1" / "lmm.jsonl")
    assert [x["kind"] for x in lines[:2]] == ["schedule", "repair"] and lines[0]["errors"] == [
        "the answer contains no complete JSON object"
    ]


def test_a_dead_endpoint_opens_the_breaker_and_the_run_finishes(tmp_path, caplog):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tmp_path / "fast.yaml"
    cfg.write_text("lmm:\n  retries: 1\n  backoff: 0.01\n  max_failures: 2\n  cooldown: 30\n")
    url = f"http://127.0.0.1:{port}/v1"
    rc, out = _run(
        tmp_path, "dead", "--methods", "lmm", "--grouping", "lmm", "--lmm-base-url", url, "--config", str(cfg)
    )
    assert rc == 3
    m = json.loads((out / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert m["lmm_fallback_call_failed"] >= 2 and m["lmm_fallback_circuit_open"] >= 1 and m["lmm_calls"] == 0
    assert sum("not calling the model" in r.getMessage() for r in caplog.records) == 1


def test_a_server_error_answer_never_stops_the_simulation(serve, tmp_path, caplog, capsys):
    caplog.set_level("INFO")
    server = serve(lambda body, n: error(500, f"overloaded (your key {SECRET})"))
    cfg = tmp_path / "fast.yaml"
    cfg.write_text("lmm:\n  retries: 1\n  backoff: 0.01\n")
    rc, out = _run(tmp_path, "err", "--methods", "lmm", "--lmm-base-url", server.url, "--config", str(cfg))
    assert rc == 3 and (out / "table1.md").is_file()
    assert any("overloaded" in r.getMessage() for r in caplog.records)  # the retry was logged ...
    assert SECRET not in caplog.text and SECRET not in "".join(capsys.readouterr())  # ... without the key
    _no_secret_anywhere(out, tmp_path / "cache.sqlite")


def test_lmm_without_an_endpoint_stops_before_any_episode(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("OPENAI_API_KEY")
    rc, out = _run(tmp_path, "none", "--methods", "df,lmm")
    assert rc == 2 and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs an endpoint" in err[0]


def test_a_key_alone_never_starts_spending(serve, tmp_path, capsys):
    server = serve(reading_model)
    monkeypatch_url = server.url  # an endpoint is known, but no method or grouping asks for the model
    rc, out = _run(tmp_path, "base", "--methods", "df", "--lmm-base-url", monkeypatch_url)
    assert rc == 0 and len(server.requests) == 0 and not (out / "episodes" / "df-ep1" / "lmm.jsonl").exists()


def test_a_replay_miss_is_one_line_naming_episode_time_and_kind(tmp_path, capsys):
    (tmp_path / "cache.sqlite").touch()
    rc, _ = _run(tmp_path, "miss", "--methods", "lmm", "--lmm-cache-mode", "replay")
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(
        "lmmcodrive: error: replay: no recorded answer for lmm-ep1 at t = 0.0 s (schedule decision)"
    )
    assert sum(line.startswith("lmmcodrive: error") for line in err) == 1


def test_lmm_check_reports_reachability_images_json_and_tokens(serve, capsys):
    server = serve(lambda body, n: '{"vehicles": 3}')
    assert main(["lmm", "check", "--lmm-base-url", server.url, "--lmm-model", "scripted"]) == 0
    rows = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert rows["reachable"] == "True" and rows["images"] == "yes" and rows["json_schema"] == "yes"
    assert rows["answer_correct"] == "True" and float(rows["latency_s"]) > 0 and int(rows["prompt_tokens"]) > 0
    body = server.requests[0]
    assert body["messages"][0]["content"][1]["image_url"]["url"].startswith("data:image/png;base64,")


def test_lmm_check_on_a_text_only_server_says_images_are_refused(serve, capsys):
    def responder(body, n):
        content = body["messages"][0]["content"]
        if isinstance(content, list):
            return error(400, "image input is not supported by this model")
        return '{"vehicles": 0}'

    server = serve(responder)
    assert main(["lmm", "check", "--lmm-base-url", server.url]) == 0
    rows = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert rows["reachable"] == "True" and rows["images"].startswith("no (") and "HTTP 400" in rows["images"]


def test_a_llama_cpp_server_without_a_projector_costs_one_try_a_call_and_says_why(serve, tmp_path, capsys):
    """llama.cpp's server refuses every image with HTTP 500 when its model has no ``--mmproj``: each call is tried
    once (not retried with backoff as a failure that might pass), the cell fails naming the reason, and ``lmm
    check`` says the images are refused and that the server answers without them."""
    server = serve(llama_server(reading_model))
    rc, out = _run(tmp_path, "noproj", "--methods", "lmm", "--lmm-base-url", server.url, "--duration", "60")
    assert rc == 3
    m = json.loads((out / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert m["lmm_schedule_by_model"] == 0 and m["lmm_fallback_call_failed"] == len(server.requests) > 0
    assert "image input is not supported" in m["lmm_first_error"]
    capsys.readouterr()
    assert main(["lmm", "check", "--lmm-base-url", server.url]) == 0
    rows = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert rows["reachable"] == "True" and rows["json_schema"] == "yes"
    assert rows["images"].startswith("no (") and "HTTP 500" in rows["images"] and "mmproj" in rows["images"]


def test_lmm_check_on_a_dead_port_exits_1(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["lmm", "check", "--lmm-base-url", f"http://127.0.0.1:{port}/v1"]) == 1
    assert f"connection refused at 127.0.0.1:{port}" in capsys.readouterr().out


def _dead_url():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}/v1"  # nothing listens once closed


def _table_rows(path):
    return {line.split(" | ")[0].strip("| "): line for line in path.read_text().splitlines()[2:]}


def test_a_run_whose_model_never_answered_is_a_failed_cell_not_an_lmm_row(serve, tmp_path, capsys):
    url = _dead_url()
    cfg = tmp_path / "fast.yaml"
    cfg.write_text("lmm:\n  retries: 0\n")
    rc, out = _run(tmp_path, "dead", "--methods", "lmm,df", "--lmm-base-url", url, "--config", str(cfg))
    printed = capsys.readouterr()
    assert rc == 3  # finished, but said so: a script notices
    port = url.split(":")[2].split("/")[0]
    assert f"lmm-ep1: failed: no answer from the model: call_failed: LMM call to 127.0.0.1:{port} failed" in (
        printed.out
    )
    assert f"connection refused at 127.0.0.1:{port}" in printed.out
    assert "df-ep1: served" in printed.out  # the other cells ran
    assert "1 of 1 cells that ask the model got no answer from it (lmm-ep1)" in printed.err
    rows = _table_rows(out / "table1.md")
    assert set(rows) == {"LMMCoDrive (model 0 %)", "DF"}
    assert "LMMCoDrive (model 0 \\%)" in (out / "table1.tex").read_text()
    assert "LMMCoDrive (model 0 %)" in (out / "report.html").read_text()
    with (out / "cells.csv").open() as f:
        cells = {r["cell"]: r for r in csv.DictReader(f)}
    assert int(cells["lmm-ep1"]["lmm_schedule_asked"]) > 0 and cells["lmm-ep1"]["lmm_schedule_by_model"] == "0"
    assert cells["df-ep1"]["lmm_schedule_asked"] == "0"

    # the server is up now: resuming runs the failed cell again (and keeps the finished DF cell)
    server = serve(llama_cpp_python(reading_model))
    df_metrics = (out / "episodes" / "df-ep1" / "metrics.json").read_text()
    config = (out / "config.yaml").read_text().replace(url, server.url)
    (out / "config.yaml").write_text(config)
    assert main(["compare", "--resume", str(out)]) == 0
    assert (out / "episodes" / "df-ep1" / "metrics.json").read_text() == df_metrics
    assert set(_table_rows(out / "table1.md")) == {"LMMCoDrive (model 100 %)", "DF"}


def test_a_model_that_answers_some_questions_is_reported_with_its_share(serve, tmp_path, capsys):
    cfg = tmp_path / "fast.yaml"
    cfg.write_text("lmm:\n  retries: 0\n  max_failures: 100\n")
    server = serve(lambda body, n: reading_model(body, n) if n % 2 == 0 else error(404, "model not loaded"))
    rc, out = _run(
        tmp_path,
        "half",
        "--methods",
        "lmm",
        "--lmm-base-url",
        server.url,
        "--config",
        str(cfg),
        "--duration",
        "60",
        "--vehicles",
        "8",
    )
    assert rc == 0  # a partial share is reported, not an error
    m = json.loads((out / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    made, asked = m["lmm_schedule_by_model"], m["lmm_schedule_asked"]
    assert 0 < made < asked
    label = next(iter(_table_rows(out / "table1.md")))
    assert label == f"LMMCoDrive (model {min(99, max(1, round(100 * made / asked)))} %)"


@pytest.mark.parametrize("server_kind", ["llama.cpp", "vllm"])
def test_servers_that_refuse_json_schema_answer_every_decision_in_json_object(serve, tmp_path, capsys, server_kind):
    wrap = llama_cpp_python if server_kind == "llama.cpp" else vllm_old
    server = serve(wrap(reading_model))
    rc, out = _run(tmp_path, "llama", "--methods", "lmm", "--grouping", "lmm", "--lmm-base-url", server.url)
    assert rc == 0
    m = json.loads((out / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert m["lmm_schedule_by_model"] == m["lmm_schedule_asked"] > 0
    assert m["lmm_group_by_model"] == m["lmm_group_asked"] > 0
    formats = [(b.get("response_format") or {}).get("type") for b in server.requests]
    assert formats[0] == "json_schema" and set(formats[1:]) == {"json_object"}  # refused once, then remembered
    assert set(_table_rows(out / "table1.md")) == {"LMMCoDrive (model 100 %, LMM grouping 100 %)"}

    capsys.readouterr()
    assert main(["lmm", "check", "--lmm-base-url", server.url]) == 0
    rows = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert rows["reachable"] == "True" and rows["formats_accepted"] == "json_object"
    assert (
        rows["formats_refused"].startswith("json_schema: ")
        and "Input should be 'text' or 'json_object'" in (rows["formats_refused"])
    )


def test_a_server_that_ignores_the_format_and_answers_prose(serve, tmp_path, capsys):
    server = serve(prose(reading_model, wrap=True))
    rc, out = _run(tmp_path, "chatty", "--methods", "lmm", "--lmm-base-url", server.url)
    assert rc == 0  # JSON in a chatty answer is still the model's decision
    m = json.loads((out / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert m["lmm_schedule_by_model"] == m["lmm_schedule_asked"] > 0

    server = serve(prose(reading_model, wrap=False))
    rc, out = _run(tmp_path, "prose", "--methods", "lmm", "--lmm-base-url", server.url)
    assert rc == 3
    assert "lmm-ep1: failed: no usable answer from the model: no_json: the answer contains no complete JSON object" in (
        capsys.readouterr().out
    )


def test_an_lmm_grouping_row_carries_the_models_share_of_groupings(serve, tmp_path):
    server = serve(reading_model)
    rc, out = _run(tmp_path, "grp", "--methods", "df", "--grouping", "lmm", "--lmm-base-url", server.url)
    assert rc == 0
    assert set(_table_rows(out / "table1.md")) == {"DF (LMM grouping 100 %)"}


def test_lmm_check_tells_an_image_the_server_dropped_from_one_it_saw(serve, capsys):
    from tests.lmm.server import Reply, completion

    def responder(body, n):  # a text-only model behind a chat template that skips image parts
        out = completion(body, '{"vehicles": 2}')
        text = [m["content"] if isinstance(m["content"], str) else "" for m in body["messages"]]
        out["usage"]["prompt_tokens"] = 5 + sum(len(t) for t in text) // 4
        return Reply(body=out)

    server = serve(responder)
    assert main(["lmm", "check", "--lmm-base-url", server.url]) == 0
    rows = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert rows["images"].startswith("accepted, not seen (the prompt counted 5 tokens with the image and ")
    assert rows["answer_correct"] == "None" and len(server.requests) == 2
