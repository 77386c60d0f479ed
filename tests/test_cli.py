"""The ``lmmcodrive`` command as a user runs it: a subprocess, its exit status and what it prints."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.support import BAD_MAPS, shared_map


def lmmcodrive(*args: str, env: dict | None = None, cwd=None) -> subprocess.CompletedProcess:
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "lmmcodrive", *args],
        capture_output=True,
        text=True,
        env=full_env,
        cwd=cwd,
        timeout=120,
    )


def test_help_lists_subcommands():
    out = lmmcodrive("--help")
    assert out.returncode == 0
    assert "run" in out.stdout and "maps" in out.stdout


def test_run_on_builtin_town_writes_picture_and_summary(tmp_path):
    out = lmmcodrive("map", "--out", str(tmp_path / "r"), "--trips", "3")
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["map"] == "gridtown" and summary["routes_planned"] == 3
    assert summary["junctions"] == 8 and summary["component_segments"] == 108
    png = (tmp_path / "r" / "map.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert (tmp_path / "r" / "config.yaml").is_file() and (tmp_path / "r" / "run.json").is_file()


def test_run_by_name_through_maps_env(tmp_path):
    maps_dir = shared_map("Town10HD").parent
    out = lmmcodrive(
        "map",
        "--map",
        "Town10HD",
        "--out",
        str(tmp_path),
        "--trips",
        "2",
        env={"LMMCODRIVE_MAPS": str(maps_dir), "COLUMNS": "60"},  # a narrow terminal must not split the keys
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["component_segments"] == 168 and summary["component_segments_without_lane_changes"] == 149
    assert "component_segments_without_lane_changes" in out.stdout


def test_default_run_dir_is_created_under_runs_dir(tmp_path):
    out = lmmcodrive("map", "--runs-dir", str(tmp_path), "--trips", "1")
    assert out.returncode == 0, out.stderr
    (made,) = list(tmp_path.iterdir())
    assert made.name.endswith("map-gridtown") and (made / "map.png").is_file()


@pytest.mark.parametrize("case", sorted(BAD_MAPS))
def test_bad_map_is_one_line_and_exit_2(case, tmp_path):
    text, needle = BAD_MAPS[case]
    path = tmp_path / f"{case}.xodr"
    if text is not None:
        path.write_text(text)
    out = lmmcodrive("map", "--map", str(path), "--out", str(tmp_path / "run"))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and needle in lines[0]


def test_unknown_map_name_is_one_line_and_exit_2(tmp_path):
    out = lmmcodrive("run", "--map", "Nowhere", "--out", str(tmp_path), env={"LMMCODRIVE_MAPS": str(tmp_path)})
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "Nowhere" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_config_with_unknown_key_names_the_dotted_path(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("routing:\n  spacng: 2.0\n")
    out = lmmcodrive("map", "--config", str(cfg), "--out", str(tmp_path / "r"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "routing.spacng: unknown key" in out.stderr


def test_maps_lists_builtin_and_env_maps():
    maps_dir = shared_map("Town10HD").parent
    out = lmmcodrive("maps", env={"LMMCODRIVE_MAPS": str(maps_dir)})
    assert out.returncode == 0
    names = [line.split("\t")[0] for line in out.stdout.splitlines()]
    assert names[0] == "gridtown" and "Town10HD" in names and "Town01" in names


def test_compare_prints_table1_and_writes_the_run(tmp_path):
    out = lmmcodrive(
        "compare",
        "--out",
        str(tmp_path),
        "--methods",
        "fcfs,df",
        "--episodes",
        "1",
        "--vehicles",
        "3",
        "--duration",
        "10",
        "--time-cap",
        "40",
    )
    assert out.returncode == 0, out.stderr
    assert "| Method | Ep1 T_atc | Ep1 T_stc | Ep1 T_mtc |" in out.stdout
    assert "| FCFS |" in out.stdout and "| DF |" in out.stdout and "collisions" in out.stdout
    for name in ("table1.md", "table1.csv", "table1.tex", "config.yaml", "episodes/df-ep1/requests.csv"):
        assert (tmp_path / name).is_file(), name
    # stderr is no terminal here (a CI log): a plain line per finished cell and a summary instead of bars
    done = [line for line in out.stderr.splitlines() if line.startswith("[")]
    assert len(done) == 2 and all(line.split()[0] in ("[1/2]", "[2/2]") for line in done)
    assert {line.split()[1] for line in done} == {"fcfs-ep1:", "df-ep1:"} and all(" s" in line for line in done)
    assert "2 cells done in" in out.stderr


def test_run_is_the_comparison_with_a_map_picture(tmp_path):
    out = lmmcodrive(
        "run",
        "--out",
        str(tmp_path),
        "--methods",
        "hungarian",
        "--episodes",
        "2",
        "--vehicles",
        "3",
        "--duration",
        "10",
        "--time-cap",
        "30",
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "map.png").is_file() and (tmp_path / "table1.md").is_file()
    assert "| Hungarian |" in out.stdout


def test_bad_method_and_bad_list_are_one_line_errors(tmp_path):
    out = lmmcodrive("compare", "--out", str(tmp_path), "--methods", "fcfs,nope")
    assert out.returncode == 2 and "Traceback" not in out.stderr and "unknown method 'nope'" in out.stderr
    out = lmmcodrive("compare", "--episodes", "one,two")
    assert out.returncode == 2 and "expected e.g. 1,2,3 or 1-20" in out.stderr


def test_compare_with_the_admm_planner_and_grouping(tmp_path):
    out = lmmcodrive(
        "compare",
        "--out",
        str(tmp_path),
        "--methods",
        "df",
        "--episodes",
        "1",
        "--vehicles",
        "4",
        "--duration",
        "10",
        "--time-cap",
        "20",
        "--planner",
        "admm",
        "--grouping",
        "manhattan",
    )
    assert out.returncode == 0, out.stderr
    assert "planner: admm, grouping: manhattan" in out.stdout
    rounds = (tmp_path / "episodes" / "df-ep1" / "rounds.csv").read_text().splitlines()
    assert rounds[0].split(",")[-14:] == [
        "groups", "max_group", "collisions", "failed_solves", "retries", "min_gap", "close_pairs",
        "close_pairs_grouped", "joint_pairs", "follow_pairs", "ordered_pairs", "levels", "safe_stop_braked",
        "round_s",
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--duration", "-1"], "demand.duration"),
        (["--time-cap", "0"], "episode.time_cap"),
        (["--out", "/proc/lmmcodrive-cannot-be-here"], "cannot create the run directory"),
        (["--vehicles", "5000"], "5000 vehicles do not fit"),
    ],
)
def test_bad_options_are_one_line_errors(flags, needle, tmp_path):
    args = ["compare", "--methods", "df", "--episodes", "1", *flags]
    if "--out" not in flags:
        args += ["--out", str(tmp_path / "r")]
    out = lmmcodrive(*args)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert needle in out.stderr
    assert len([line for line in out.stderr.splitlines() if line.startswith("lmmcodrive: error")]) == 1


def test_episode_ranges_parse_and_bad_ones_are_usage_errors(capsys):
    from lmmcodrive.cli import build_parser

    args = build_parser().parse_args(["compare", "--episodes", "1-3,7"])
    assert args.episodes == (1, 2, 3, 7)
    for bad in ("3-1", "a-b", "1,,x"):
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args(["compare", "--episodes", bad])
        assert exit_.value.code == 2
    assert "expected e.g. 1,2,3 or 1-20" in capsys.readouterr().err


def test_the_command_freezes_its_loaded_heap_and_main_leaves_a_callers_collector_alone(tmp_path):
    """``entry`` (the console command) moves what the command's imports made out of the collector's generations;
    ``main`` called from a program (as these tests do) must not, or that program's cycles would never be freed."""
    import gc

    from lmmcodrive.cli import main

    before = gc.get_freeze_count()
    assert main(["maps"]) == 0
    assert gc.get_freeze_count() == before
    probe = (
        "import atexit, gc, sys\n"
        "atexit.register(lambda: print('frozen', gc.get_freeze_count()))\n"
        "from lmmcodrive.cli import entry\n"
        "sys.argv = ['lmmcodrive', 'maps']\n"
        "entry()\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "gridtown" in out.stdout
    frozen = int(out.stdout.split("frozen")[-1])
    assert frozen > 10_000  # the modules of the command and what they import
