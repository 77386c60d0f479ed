"""Memory in the loop, through the CLI, against the scripted server: an LMM episode writes records with outcomes,
a collision (the uncoordinated planner makes one early) triggers a reflection, the next episode's prompts carry the
retrieved examples and the lesson, and a replay is identical while the live memory has grown."""

from __future__ import annotations

import json

import pytest

from lmmcodrive.cli import main
from lmmcodrive.lmm.memory import MemoryStore
from tests.lmm.server import reading_model

pytestmark = pytest.mark.slow


def _compare(tmp_path, name, episode, *extra):
    out = tmp_path / name
    config = tmp_path / "ungated.yaml"  # no junction or lane-change gate: the collision comes early
    config.write_text("fleet: {junction_gate: false, lane_change_gate: false}\n")
    args = ["compare", "--methods", "lmm", "--planner", "independent", "--episodes", str(episode),
            "--duration", "30", "--time-cap", "30", "--out", str(out), "--lmm-cache", str(tmp_path / "cache.sqlite"),
            "--memory", str(tmp_path / "memory.sqlite"), "--config", str(config), *extra]  # fmt: skip
    return main(args), out


def _lines(out, episode):
    return [json.loads(x) for x in (out / "episodes" / f"lmm-ep{episode}" / "lmm.jsonl").read_text().splitlines()]


def test_records_reflection_retrieval_and_an_identical_replay(serve, tmp_path):
    server = serve(reading_model)
    rc, first = _compare(tmp_path, "first", 1, "--lmm-base-url", server.url)
    assert rc == 0
    metrics = json.loads((first / "episodes" / "lmm-ep1" / "metrics.json").read_text())
    assert metrics["collisions"] >= 1 and metrics["lmm_lessons"] >= 1
    lines = _lines(first, 1)
    assert any(x["kind"] == "reflect" and x["decision"] for x in lines)
    store = MemoryStore(tmp_path / "memory.sqlite", readonly=True)
    decisions = [r for r in store.records(newest_first=False) if r.origin == "lmm"]
    lessons = [r for r in store.records() if r.origin == "lesson"]
    assert len(lessons) == metrics["lmm_lessons"]
    assert decisions and all(r.outcome is not None and "waits" in r.outcome for r in decisions)
    assert lessons and lessons[0].pinned and set(lessons[0].links) <= {r.id for r in decisions}
    assert any("keep crossing vehicles in one group earlier" in (r.lesson or "") for r in decisions)
    assert [x["memory_id"] for x in lines if x["kind"] == "schedule"] == [r.id for r in decisions]
    store.close()

    # the next episode retrieves them: its prompts carry the examples, their outcomes and the lesson
    asked = len(server.requests)
    rc, second = _compare(tmp_path, "second", 2, "--lmm-base-url", server.url)
    assert rc == 0
    schedule = [x for x in _lines(second, 2) if x["kind"] == "schedule"]
    assert schedule and all(x["retrieved"] for x in schedule)
    bodies = [json.dumps(b) for b in server.requests[asked:]]
    assert any("A past schedule decision from memory" in b and "What followed it" in b for b in bodies)
    assert any("Lesson learned from it: keep crossing vehicles in one group earlier" in b for b in bodies)

    # the live memory grows (a third episode), and the replay of the second is still identical, with no request
    _compare(tmp_path, "third", 3, "--lmm-base-url", server.url)
    asked = len(server.requests)
    rc, again = _compare(tmp_path, "again", 2, "--lmm-cache-mode", "replay")
    assert rc == 0 and len(server.requests) == asked
    assert [(x["kind"], x["time"], x["decision"], x["retrieved"]) for x in _lines(again, 2)] == [
        (x["kind"], x["time"], x["decision"], x["retrieved"]) for x in _lines(second, 2)
    ]
    assert (again / "table1.md").read_text() == (second / "table1.md").read_text()

    # recording episode 2 again with the grown memory retrieves other examples; a replay then gives that recording
    rc, second_b = _compare(tmp_path, "second_b", 2, "--lmm-base-url", server.url)
    assert rc == 0
    rc, again_b = _compare(tmp_path, "again_b", 2, "--lmm-cache-mode", "replay")
    assert rc == 0
    assert [(x["kind"], x["time"], x["retrieved"]) for x in _lines(again_b, 2)] == [
        (x["kind"], x["time"], x["retrieved"]) for x in _lines(second_b, 2)
    ]


def test_memory_commands_seed_list_show_export_import_clear(tmp_path, capsys):
    mem = str(tmp_path / "m.sqlite")
    assert main(["memory", "seed", "--memory", mem, "--episodes", "101", "--every", "30"]) == 0
    assert "seeded" in capsys.readouterr().out
    store = MemoryStore(mem, readonly=True)
    records = store.records()
    assert records and all(r.origin == "seeded" and r.pinned and r.embedder for r in records)
    assert {r.kind for r in records} == {"schedule", "group"} and all(r.episode == "seed-ep101" for r in records)
    assert any(r.outcome for r in records)
    first = records[-1].id
    store.close()
    assert main(["memory", "list", "--memory", mem, "--limit", "3"]) == 0
    assert main(["memory", "show", str(first), "--memory", mem, "--out", str(tmp_path)]) == 0
    shown = capsys.readouterr().out
    assert "[prompt]" in shown and (tmp_path / f"record-{first}.png").read_bytes().startswith(b"\x89PNG")
    assert main(["memory", "export", str(tmp_path / "x.sqlite"), "--memory", mem]) == 0
    other = str(tmp_path / "other.sqlite")
    assert main(["memory", "import", str(tmp_path / "x.sqlite"), "--memory", other]) == 0
    assert len(MemoryStore(other, readonly=True)) == len(records)
    assert main(["memory", "clear", "--memory", other]) == 2  # needs --yes
    assert main(["memory", "clear", "--memory", other, "--yes"]) == 0
    assert len(MemoryStore(other, readonly=True)) == 0
    assert main(["memory", "stats", "--memory", mem]) == 0
    assert main(["memory", "show", "99999", "--memory", mem]) == 2
    assert main(["memory", "list", "--memory", str(tmp_path / "none.sqlite")]) == 2
