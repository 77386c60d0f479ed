"""The record/replay cache: keys, persistence, several processes writing at once."""

from __future__ import annotations

import multiprocessing as mp

from lmmcodrive.lmm.cache import AnswerCache, cache_key, default_cache_path


def _write(path, worker, n):
    cache = AnswerCache(path)
    for k in range(n):
        cache.put(f"{worker}-{k}", "m", "schedule", {"text": f"{worker}:{k}"})
        cache.put("shared", "m", "schedule", {"text": f"first writer {worker}"})
    cache.close()


def test_several_processes_write_at_once_and_nothing_is_lost(tmp_path):
    path = tmp_path / "c.sqlite"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_write, args=(path, w, 60)) for w in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    cache = AnswerCache(path)
    assert len(cache) == 4 * 60 + 1
    assert cache.get("3-59") == {"text": "3:59"}
    assert cache.get("shared")["text"].startswith("first writer")


def test_keys_change_with_everything_that_decides_the_answer():
    base = dict(model="m", parameters={"temperature": 0.0}, template="schedule/v1", messages=[{"role": "user"}])
    k = cache_key(**base)
    assert k == cache_key(**base)
    for change in (
        {"model": "other"},
        {"parameters": {"temperature": 0.5}},
        {"template": "schedule/v2"},
        {"messages": [{"role": "user", "content": "x"}]},
    ):
        assert cache_key(**{**base, **change}) != k


def test_the_default_cache_lives_in_the_users_cache_directory(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_path() == tmp_path / "lmmcodrive" / "lmm.sqlite"
