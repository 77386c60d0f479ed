"""LMM cells as Ray tasks share no SQLite file: each gets copies of the driver's cache and memory and returns what
it added, which the driver writes; a replay from the driver's cache then reproduces the Ray run's decisions."""

from __future__ import annotations

import json

import pytest

from lmmcodrive.experiment.execute import run_experiment
from lmmcodrive.experiment.grid import experiment_from_dict
from lmmcodrive.experiment.runner import Execution
from lmmcodrive.lmm.cache import AnswerCache
from lmmcodrive.lmm.memory import MemoryStore
from tests.lmm.server import reading_model

pytestmark = pytest.mark.slow


def _grid(tmp_path, **lmm):
    return experiment_from_dict(
        {
            "base": {
                "fleet": {"vehicles": 3},
                "planner": {"name": "independent"},
                "demand": {"initial_requests": 3, "duration": 20.0, "wave_max": 2},
                "episode": {"time_cap": 30.0},
                "render": {"record": False},
                "lmm": {"cache": str(tmp_path / "cache.sqlite"), **lmm},
                "memory": {"path": str(tmp_path / "memory.sqlite")},
            },
            "grid": {"methods": ["lmm"], "episodes": [1, 2]},
        }
    )


def _decisions(run_dir, cell):
    lines = (run_dir / "episodes" / cell / "lmm.jsonl").read_text().splitlines()
    return [(x["kind"], x["time"], x["messages_hash"], x["decision"]) for x in map(json.loads, lines)]


def test_ray_cells_return_their_answers_and_memory_to_the_driver(serve, tmp_path):
    pytest.importorskip("ray", reason='Ray is an optional extra: pip install "lmmcodrive[ray]"')
    server = serve(reading_model)
    ray_run = tmp_path / "ray"
    results = run_experiment(_grid(tmp_path, base_url=server.url), ray_run, Execution(executor="ray", jobs=2))
    asked = sum(r.metrics["lmm_calls"] - r.metrics["lmm_replayed"] for r in results)
    assert asked == len(server.requests) > 0
    cache = AnswerCache(tmp_path / "cache.sqlite")
    assert len(cache) == asked  # every answer the tasks got is in the driver's cache
    cache.close()
    store = MemoryStore(tmp_path / "memory.sqlite", readonly=True)
    remembered = [r for r in store.records(newest_first=False) if r.origin == "lmm"]
    store.close()
    schedule = [d for c in ("lmm-ep1", "lmm-ep2") for d in _decisions(ray_run, c) if d[0] == "schedule"]
    assert len(remembered) == len(schedule) > 0 and {r.episode for r in remembered} == {"lmm-ep1", "lmm-ep2"}

    replay = tmp_path / "replay"
    run_experiment(_grid(tmp_path, cache_mode="replay"), replay, Execution(executor="serial"))
    assert len(server.requests) == asked  # the replay asked nothing
    for cell in ("lmm-ep1", "lmm-ep2"):
        assert _decisions(replay, cell) == _decisions(ray_run, cell)
