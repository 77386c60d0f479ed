"""The memory store: eviction and pinning, persistence, a writer killed mid-loop, cosine top-K, export/import."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from lmmcodrive.errors import ConfigError
from lmmcodrive.lmm.memory import MemoryRecord, MemoryStore


def _rec(k, kind="schedule", emb=None, pinned=False, origin="lmm", embedder="e1"):
    emb = np.eye(8, dtype=np.float32)[k % 8] if emb is None else emb
    return MemoryRecord(kind=kind, origin=origin, prompt=f"p{k}", response=f"r{k}", embedding=emb, embedder=embedder,
                        pinned=pinned, decision={"k": k})  # fmt: skip


def test_the_oldest_unpinned_records_are_evicted_first(tmp_path):
    store = MemoryStore(tmp_path / "m.sqlite", capacity=4)
    ids = [store.add(_rec(k, pinned=(k == 0))) for k in range(7)]
    kept = sorted(r.id for r in store.records())
    assert kept == [ids[0], ids[4], ids[5], ids[6]]  # 0 is pinned; 1, 2, 3 went first
    assert len(store) == 4


def test_records_persist_across_processes(tmp_path):
    path = tmp_path / "m.sqlite"
    store = MemoryStore(path)
    rid = store.add(_rec(3, kind="group"))
    store.set_outcome(rid, {"collisions": 0, "min_distance": 7.5})
    store.close()
    code = f"from lmmcodrive.lmm.memory import MemoryStore; r = MemoryStore({str(path)!r}).get({rid}); print(r.outcome)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "{'collisions': 0, 'min_distance': 7.5}"


def test_a_writer_killed_mid_loop_leaves_every_committed_record(tmp_path):
    path = tmp_path / "m.sqlite"
    script = textwrap.dedent(f"""
        import numpy as np
        from lmmcodrive.lmm.memory import MemoryRecord, MemoryStore
        store = MemoryStore({str(path)!r}, capacity=10**6)
        k = 0
        while True:
            rid = store.add(MemoryRecord(kind="schedule", origin="lmm", prompt="x" * 5000, image=b"y" * 50000,
                                         embedding=np.ones(2048, np.float32), embedder="e1"))
            print(rid, flush=True)
            k += 1
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    committed = []
    try:
        while len(committed) < 40:
            line = proc.stdout.readline()
            assert line, "the writer stopped on its own"
            committed.append(int(line))
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    store = MemoryStore(path, readonly=True)
    have = {r.id for r in store.records()}
    assert set(committed) <= have and len(have) >= len(committed)
    assert all(r.prompt == "x" * 5000 for r in store.records(limit=5))


def test_top_k_finds_a_stored_embedding_itself_first_and_ignores_other_embedders(tmp_path):
    rng = np.random.default_rng(0)
    store = MemoryStore(tmp_path / "m.sqlite")
    embs = rng.normal(size=(50, 32)).astype(np.float32)
    ids = [store.add(_rec(k, emb=embs[k])) for k in range(50)]
    store.add(_rec(99, emb=embs[7], embedder="other"))  # same vector, another embedder
    store.add(_rec(98, emb=embs[7], kind="group"))  # same vector, another kind
    hits = store.top_k(embs[7] * 3.0, "schedule", "e1", 3)
    assert hits[0][0] == ids[7] and hits[0][1] == pytest.approx(1.0, abs=1e-5)
    assert len(hits) == 3 and hits[0][1] >= hits[1][1] >= hits[2][1]
    assert store.top_k(embs[7], "schedule", "nobody", 3) == []
    assert store.top_k(np.ones(5), "schedule", "e1", 3) == []  # another size: never mixed


def test_an_empty_memory_retrieves_nothing_without_error(tmp_path):
    store = MemoryStore(tmp_path / "m.sqlite")
    assert store.top_k(np.ones(8), "schedule", "e1", 2) == []
    assert store.stats()["records"] == 0


def test_the_matrix_sees_records_another_process_added(tmp_path):
    path = tmp_path / "m.sqlite"
    reader = MemoryStore(path)
    reader.add(_rec(1))
    assert len(reader.matrix("schedule", "e1")[0]) == 1
    other = MemoryStore(path)
    other.add(_rec(2))
    assert len(reader.matrix("schedule", "e1")[0]) == 2


def test_lessons_attach_to_their_records_and_export_import_keeps_them(tmp_path):
    store = MemoryStore(tmp_path / "m.sqlite")
    a = store.add(_rec(1))
    lesson = store.add_lesson(MemoryRecord(kind="schedule", origin="lesson", response="slow down", links=[a]))
    assert store.get(a).lesson == "slow down" and store.get(lesson).pinned
    assert store.matrix("schedule", "e1")[0].tolist() == [a]  # lessons are not retrieved as examples
    store.export(tmp_path / "out.sqlite")
    other = MemoryStore(tmp_path / "other.sqlite")
    assert other.import_from(tmp_path / "out.sqlite") == 2
    imported = other.records(newest_first=False)
    assert imported[0].lesson == "slow down" and imported[1].links == [imported[0].id]


def test_a_file_that_is_not_a_memory_is_one_line(tmp_path):
    bad = tmp_path / "bad.sqlite"
    bad.write_text("not a database")
    with pytest.raises(ConfigError, match="not a readable memory"):
        MemoryStore(bad)
    with pytest.raises(ConfigError, match="no memory there"):
        MemoryStore(tmp_path / "none.sqlite", readonly=True)


def _write_many(path, worker, n):
    store = MemoryStore(path, capacity=10**6)
    for k in range(n):
        store.add(MemoryRecord("group", "lmm", prompt=f"{worker}:{k}", embedding=np.ones(4, np.float32), embedder="e"))
    store.close()


def test_several_processes_write_one_memory_at_once(tmp_path):
    import multiprocessing as mp

    path = tmp_path / "m.sqlite"
    MemoryStore(path).close()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_write_many, args=(path, w, 40)) for w in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    store = MemoryStore(path, readonly=True)
    assert sorted(r.prompt for r in store.records()) == sorted(f"{w}:{k}" for w in range(3) for k in range(40))


def test_the_matrix_follows_this_connections_inserts_and_evictions(tmp_path):
    path = tmp_path / "m.sqlite"
    store = MemoryStore(path, capacity=3)
    store.add(_rec(0))
    store.matrix("schedule", "e1")  # cached from here on
    ids = [store.add(_rec(k)) for k in range(1, 5)]
    cached_ids, cached = store.matrix("schedule", "e1")
    fresh_ids, fresh = MemoryStore(path, readonly=True).matrix("schedule", "e1")
    assert cached_ids.tolist() == fresh_ids.tolist() == ids[1:]
    assert np.allclose(cached, fresh)
    assert store.top_k(np.eye(8)[4], "schedule", "e1", 1)[0][0] == ids[3]


def test_import_is_idempotent_and_a_memory_into_itself_adds_nothing(tmp_path):
    store = MemoryStore(tmp_path / "m.sqlite")
    a = store.add(_rec(1))
    store.add(_rec(2))
    store.add_lesson(MemoryRecord(kind="schedule", origin="lesson", response="slow down", links=[a]))
    store.export(tmp_path / "out.sqlite")
    other = MemoryStore(tmp_path / "other.sqlite")
    assert other.import_from(tmp_path / "out.sqlite") == 3
    assert other.import_from(tmp_path / "out.sqlite") == 0  # the same export twice: nothing new
    assert len(other) == 3
    assert store.import_from(tmp_path / "m.sqlite") == 0 and len(store) == 3  # a memory into itself
    store.set_outcome(a, {"waits": {"1": 4.0}})  # an outcome filled in later does not make a record new
    store.export(tmp_path / "later.sqlite")
    assert other.import_from(tmp_path / "later.sqlite") == 0


def test_export_as_json_lines_round_trips_and_other_extensions_are_refused(tmp_path):
    store = MemoryStore(tmp_path / "m.sqlite")
    a = store.add(MemoryRecord(kind="group", origin="lmm", prompt="p", image=b"\x89PNG..", decision=[[0, 1]],
                               embedding=np.arange(4, dtype=np.float32), embedder="e"))  # fmt: skip
    store.add_lesson(MemoryRecord(kind="group", origin="lesson", response="keep apart", links=[a]))
    assert store.export(tmp_path / "m.jsonl") == 2
    lines = (tmp_path / "m.jsonl").read_text().splitlines()
    assert len(lines) == 2 and all(line.startswith("{") for line in lines)
    other = MemoryStore(tmp_path / "other.sqlite")
    assert other.import_from(tmp_path / "m.jsonl") == 2 and other.import_from(tmp_path / "m.jsonl") == 0
    back = other.records(newest_first=False)
    assert back[0].image == b"\x89PNG.." and back[0].decision == [[0, 1]] and back[0].lesson == "keep apart"
    assert back[0].embedding.tolist() == [0.0, 1.0, 2.0, 3.0] and back[1].links == [back[0].id]
    with pytest.raises(ConfigError, match=r"write a memory file \(.sqlite, .sqlite3, .db\) or JSON lines"):
        store.export(tmp_path / "m.txt")
    assert not (tmp_path / "m.txt").exists()
    (tmp_path / "bad.jsonl").write_text('{"kind": "group", "origin": "lmm"}\n{"kind": "nope"}\n')
    with pytest.raises(ConfigError, match="line 2 is not a memory record"):
        other.import_from(tmp_path / "bad.jsonl")
    assert len(other) == 2  # nothing of a bad file is imported


def test_memory_list_fits_80_columns_and_has_json(tmp_path):
    store = MemoryStore(tmp_path / "m.sqlite")
    for k in range(3):
        rec = _rec(k, kind=("schedule", "group")[k % 2])
        rec.episode, rec.outcome = f"seed-ep10{k}", {"collisions": 0, "min_distance": 7.25}
        rec.lesson = "a long lesson about slowing down before the junction " * 3
        store.add(rec)
    store.close()
    env = {**os.environ, "COLUMNS": "80", "TERM": "xterm"}
    out = subprocess.run([sys.executable, "-m", "lmmcodrive", "memory", "list", "--memory", str(tmp_path / "m.sqlite")],
                         capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert max(len(line) for line in lines[1:]) <= 80  # the first line names the file, whole
    rows = [line for line in lines if line.lstrip()[:1].isdigit()]
    assert len(rows) == 3 and " schedule " in rows[0] and " group " in rows[1]  # kinds whole, a line per record
    assert "0 collisions, closest" in rows[0] and rows[0].endswith("\u2026")  # the long lesson is cut to fit
    js = subprocess.run([sys.executable, "-m", "lmmcodrive", "memory", "list", "--json", "--memory",
                         str(tmp_path / "m.sqlite")], capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
    import json

    records = [json.loads(line) for line in js.stdout.splitlines()]
    assert [r["kind"] for r in records] == ["schedule", "group", "schedule"]
    assert records[0]["outcome"]["collisions"] == 0
