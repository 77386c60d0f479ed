"""Experiment files: axes, cell names, linked axes, errors that name the key; --dry-run lists the cells."""

from __future__ import annotations

import pytest
import yaml

from lmmcodrive.cli import main
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.grid import comparison, experiment_from_dict, load_experiment
from tests.support import small_config


def _grid(**grid):
    return experiment_from_dict({"base": {"fleet": {"vehicles": 3}}, "grid": grid})


def test_cells_are_every_combination_named_by_the_axes_that_vary():
    exp = _grid(maps=["gridtown"], vehicles=[3, 5], methods=["df", "fcfs"], groupings=["manhattan"], episodes="1-2")
    cells = exp.cells()
    assert len(cells) == 2 * 2 * 2
    assert [c.name for c in cells[:4]] == ["3cav-df-ep1", "3cav-df-ep2", "3cav-fcfs-ep1", "3cav-fcfs-ep2"]
    assert cells[4].name == "5cav-df-ep1"
    c = cells[5]
    assert (c.config.fleet.vehicles, c.method, c.episode, c.config.planner.grouping) == (5, "df", 2, "manhattan")
    assert c.config.schedule.methods == ("df",) and c.config.episode.episodes == (2,)


def test_any_dotted_key_and_linked_axes():
    exp = _grid(
        **{"planner.rho": [50.0, 100.0]},
        fleet=[{"vehicles": 3, "demand.request_points": 20}, {"vehicles": 6, "demand.request_points": 40}],
        methods=["df"],
        episodes=[1],
    )
    cells = exp.cells()
    assert [c.name for c in cells] == [
        "rho50.0-3cav-df-ep1",
        "rho50.0-6cav-df-ep1",
        "rho100.0-3cav-df-ep1",
        "rho100.0-6cav-df-ep1",
    ]
    assert cells[1].config.demand.request_points == 40 and cells[1].config.fleet.vehicles == 6
    assert cells[2].config.planner.rho == 100.0


def test_a_comparison_keeps_the_episode_names_of_compare():
    config = small_config(schedule={"methods": ["fcfs", "hungarian"]}, episode={"episodes": [1, 2]})
    assert [c.name for c in comparison(config).cells()] == ["fcfs-ep1", "fcfs-ep2", "hungarian-ep1", "hungarian-ep2"]


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"grid": {"colours": ["red"]}}, "grid.colours: unknown axis"),
        ({"grid": {"planner.nope": [1]}}, "planner.nope: unknown key"),
        ({"grid": {"vehicles": [0]}}, "fleet.vehicles: must be at least 1, got 0"),
        ({"grid": {"methods": ["df", "magic"]}}, "unknown method 'magic'"),
        ({"grid": {"episodes": "4-1"}}, "grid.episodes"),
        ({"grid": {"vehicles": []}}, "grid.vehicles: empty axis"),
        ({"base": {"fleet": {"vehicles": "ten"}}}, "base.fleet.vehicles"),
        ({"grdi": {}}, "unknown key(s) grdi"),
        ([1, 2], "expected a mapping"),
    ],
)
def test_bad_experiment_files_name_what_is_wrong(data, needle):
    with pytest.raises(ConfigError, match=None) as err:
        experiment_from_dict(data)
    assert needle in str(err.value)


def test_load_experiment_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such experiment file"):
        load_experiment(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("grid: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_experiment(bad)


def test_shipped_experiment_files_parse(monkeypatch, tmp_path):
    from tests.support import REPO

    # the paper's files name Town04 and Town10HD; any .xodr of those names will do for parsing
    for name in ("paper", "scaling"):
        data = yaml.safe_load((REPO / "experiments" / f"{name}.yaml").read_text())
        exp = experiment_from_dict(data, name)
        assert exp.cells() and all(c.config.map.name for c in exp.cells())


def test_dry_run_lists_cells_and_model_calls(tmp_path, capsys):
    path = tmp_path / "exp.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "name": "tiny",
                "base": {"fleet": {"vehicles": 3}, "episode": {"time_cap": 100.0}},
                "grid": {"methods": ["df", "lmm"], "episodes": [1, 2]},
            }
        )
    )
    assert main(["experiment", str(path), "--dry-run", "--lmm-model", "vl-7b", "--lmm-base-url", "http://h:8/v1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "LMM vl-7b at h:8, cache default (record)" in out  # flags go over the file's base:
    assert out[0] == "4 cells"  # the count first, before any cell is built
    assert out[1].startswith("df-ep1\t") and "LMM" not in out[1]
    assert out[3].startswith("lmm-ep1\t") and "<= 10 scheduling + 0 grouping calls" in out[3]
    assert out[-1].startswith("4 cells,") and "model calls at most 20" in out[-1]
    assert not (tmp_path / "runs").exists()


def test_experiment_needs_a_file_or_resume(capsys, tmp_path):
    assert main(["experiment"]) == 2
    assert "name an experiment file" in capsys.readouterr().err
    assert main(["experiment", "--resume", str(tmp_path), "--lmm-model", "m"]) == 2
    assert "drop --lmm-model" in capsys.readouterr().err


def test_experiment_yaml_of_a_run_keeps_no_credentials(tmp_path):
    from lmmcodrive.experiment.grid import save_experiment

    exp = experiment_from_dict({"base": {"lmm": {"base_url": "https://user:pw@host:8/v1?api-key=s3"}}, "grid": {}})
    save_experiment(exp, tmp_path / "experiment.yaml")
    text = (tmp_path / "experiment.yaml").read_text()
    assert "host:8" in text and "pw" not in text and "s3" not in text
