"""Episodes reproduce from their seed; the comparison writes its files and the Table I layout."""

from __future__ import annotations

import json

import pytest

from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.compare import compare
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.setup import build_scenario, validate
from lmmcodrive.experiment.tables import table1_latex, table1_markdown
from lmmcodrive.plan.planner import IndependentPlanner
from lmmcodrive.schedule import make_dispatcher
from tests.support import small_config

TIMING = {"planner_ms_median", "planner_ms_p90", "planner_ms_max"}


def _run(config, scenario, method, episode):
    return run_episode(
        scenario, config, make_dispatcher(method), IndependentPlanner(config.planner, config.vehicle), episode
    )


def test_same_seed_same_episode_other_seed_other_episode():
    config = small_config()
    scenario = build_scenario(config)
    a, b, c = _run(config, scenario, "df", 2), _run(config, scenario, "df", 2), _run(config, scenario, "df", 3)
    strip = lambda m: {k: v for k, v in m.items() if k not in TIMING}  # noqa: E731
    assert strip(a.metrics) == strip(b.metrics) and a.requests == b.requests
    assert a.requests != c.requests


def test_compare_writes_every_episode_and_the_tables(tmp_path):
    config = small_config(schedule={"methods": ["fcfs", "hungarian"]}, episode={"episodes": [1, 2]})
    results = compare(config, tmp_path)
    assert [(r.method, r.episode) for r in results] == [("fcfs", 1), ("fcfs", 2), ("hungarian", 1), ("hungarian", 2)]
    for r in results:
        d = tmp_path / "episodes" / f"{r.method}-ep{r.episode}"
        assert json.loads((d / "metrics.json").read_text())["requests"] == r.metrics["requests"]
        assert (d / "requests.csv").read_text().startswith("id,time,")
        assert len((d / "rounds.csv").read_text().splitlines()) == r.metrics["rounds"] + 1
    md = (tmp_path / "table1.md").read_text().splitlines()
    assert md[0].startswith("| Method | Ep1 T_atc | Ep1 T_stc | Ep1 T_mtc | Ep2 T_atc")
    assert md[2].startswith("| FCFS |") and md[3].startswith("| Hungarian |")
    tex = (tmp_path / "table1.tex").read_text()
    assert r"\multicolumn{3}{c}{Episode 2}" in tex and "Hungarian &" in tex
    assert (tmp_path / "table1.csv").read_text().splitlines()[0].startswith("method,episode,T_atc,T_stc,T_mtc")


def test_table_values_are_the_metrics():
    config = small_config()
    scenario = build_scenario(config)
    r = _run(config, scenario, "fcfs", 1)
    row = table1_markdown([r]).splitlines()[2]
    assert f"{r.metrics['T_atc']:.2f}" in row and f"{r.metrics['T_mtc']:.2f}" in row
    assert f"{r.metrics['T_stc']:.2f}" in table1_latex([r])


@pytest.mark.parametrize(
    ("section", "values", "message"),
    [
        ("fleet", {"idle_policy": "wander"}, "fleet.idle_policy"),
        ("fleet", {"vehicles": 0}, "fleet.vehicles"),
        ("planner", {"execute": 20}, "planner.execute"),
        ("schedule", {"methods": ["lmm-typo"]}, "schedule.methods: unknown method 'lmm-typo'"),
        ("planner", {"q": [1.0, 2.0, 0.0, 0.1]}, "position weights must be equal"),
        ("planner", {"q": [1.0, 1.0, 0.1]}, "four state weights"),
        ("planner", {"r": [10.0, -0.1]}, r"planner.r: must be at least 0, got -0.1"),
    ],
)
def test_unrunnable_configs_are_rejected(section, values, message):
    with pytest.raises(ConfigError, match=message):
        validate(small_config(**{section: values}))
