"""The benchmark scripts run end to end (tiny sizes) and write their JSON; their numbers are not checked here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.browser import headless_chromium

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("script", "args", "keys"),
    [
        ("routing.py", ["--pairs", "10", "--fit-routes", "10"], {"results", "fits"}),
        ("render.py", ["--frames", "2"], {"results"}),
        ("fleet.py", ["--time-cap", "5"], {"results"}),
        (
            "towns.py",
            ["--generated", "--episodes", "1", "--methods", "df", "--time-cap", "3", "--duration", "0"],
            {"rows", "summary"},
        ),
        (
            "experiment.py",
            ["--map", "gridtown", "--episodes", "1", "--time-cap", "5", "--executors", "serial,pool"],
            {"results"},
        ),
        ("viewer.py", ["--only", "gridtown", "--time-cap", "20", "--frames", "5"], {"rows"}),
        ("retrieval.py", ["--sizes", "100", "--rounds", "2", "--queries", "2"], {"embedders", "sizes"}),
        (
            "dense.py",
            ["--only", "bigtown", "--episodes", "1", "--methods", "df", "--time-cap", "3", "--duration", "0"],
            {"rows", "table", "summary", "free_flow"},
        ),
        ("lmm_overhead.py", ["--time-cap", "12"], {"schedule_ms", "group_ms", "episode_manhattan", "episode_lmm"}),
        (
            "planning.py",
            ["--repeat", "1", "--rounds", "2", "--fleets", "10,20", "--ipopt-max", "2", "--ipopt-runs", "1"],
            {"groups", "outer_iteration", "fleets", "pool", "scaling_exponent"},
        ),
    ],
)
def test_benchmark_runs_and_writes_json(tmp_path, script, args, keys):
    if script == "viewer.py":
        headless_chromium().quit()  # skips (fails on CI) without chromium and its driver, as the page tests do
    out = tmp_path / "result.json"
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args, "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| " in done.stdout  # printed a table
    data = json.loads(out.read_text())
    assert keys <= set(data), sorted(data)
