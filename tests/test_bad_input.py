"""Bad input to every subcommand, by class: each stops with exit status 2 and one error line (no traceback),
and leaves nothing behind in the directory it ran in."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from lmmcodrive.cli import main

PNG = b"\x89PNG\r\n\x1a\n" + bytes(range(256))  # not UTF-8 text


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    """A finished one-cell run with recorded frames."""
    where = tmp_path_factory.mktemp("good")
    out = where / "run"
    argv = ["compare", "--methods", "df", "--episodes", "1", "--vehicles", "3", "--duration", "10"]
    assert main([*argv, "--time-cap", "20", "--out", str(out), "--no-report"]) == 0
    return out


@pytest.fixture
def place(tmp_path, monkeypatch, good_run):
    """A working directory holding a PNG, a plain file, and copies of the good run (one with each file damaged)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pic.png").write_bytes(PNG)
    (tmp_path / "file").write_text("a file, not a directory\n")
    shutil.copytree(good_run, tmp_path / "run")
    for name in ("badconfig", "badframes", "badmetrics"):
        shutil.copytree(good_run, tmp_path / name)
    (tmp_path / "badconfig" / "config.yaml").write_bytes(b"planner: [1, 2\n")
    frames = tmp_path / "badframes" / "episodes" / "df-ep1" / "frames.npz"
    frames.write_bytes(frames.read_bytes()[:200])
    (tmp_path / "badmetrics" / "episodes" / "df-ep1" / "metrics.json").write_text('{"served": 1,')
    (tmp_path / "vref.yaml").write_text("planner:\n  v_ref: -8\n")
    (tmp_path / "maxiter.yaml").write_text("planner:\n  max_iter: -6\n")
    (tmp_path / "horizon.yaml").write_text("planner:\n  horizon: 0\n")
    (tmp_path / "inf.yaml").write_text("demand:\n  duration: .inf\n")
    (tmp_path / "nan.yaml").write_text("planner:\n  q: [1, 1, .nan, 0.1]\n")
    (tmp_path / "list.yaml").write_text("- a\n- b\n")
    (tmp_path / "close.yaml").write_text("fleet:\n  junction_close: near\n")
    (tmp_path / "url.yaml").write_text("lmm:\n  base_url: 8080\n")
    return tmp_path


def _listing(root) -> list[str]:
    # SQLite's shared-memory and log files of a WAL database come and go with its connections
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if not p.name.endswith(("-shm", "-wal")))


def _bad(place, capsys, argv: list[str], needle: str) -> None:
    before = _listing(place)
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    assert needle in errors[0], errors[0]
    assert _listing(place) == before, "the failed command left files behind"


CASES = {
    # numbers out of range or not finite, by flag and by config file
    "episodes -1": (["compare", "--episodes", "-1"], "episode numbers are seeds, 0 or more"),
    "time-cap inf": (["compare", "--time-cap", "inf"], "episode.time_cap: must be a finite number, got inf (--time-"),
    "duration nan": (["compare", "--duration", "nan"], "demand.duration: must be a finite number"),
    "duration in yaml inf": (["compare", "--config", "inf.yaml"], "inf.yaml: demand.duration: must be a finite"),
    "map seed -1": (["map", "--seed", "-1"], "preview.seed: must be at least 0, got -1 (--seed)"),
    "seed episodes -1": (["memory", "seed", "--memory", "m.sqlite", "--episodes=-1"], "0 or more"),
    "seed every 0": (["memory", "seed", "--memory", "m.sqlite", "--every", "0"], "--every: must be at least 1"),
    "render fps -5": (["render", "run", "--fps", "-5"], "--fps: must be in 1..100, got -5"),
    "render fps 0": (["render", "run", "--fps", "0"], "--fps: must be in 1..100, got 0"),
    "render size 0": (["render", "run", "--size", "0"], "--size: must be in 16..4096, got 0"),
    "v_ref -8": (["compare", "--config", "vref.yaml"], "planner.v_ref: must be more than 0, got -8"),
    "max_iter -6": (["compare", "--config", "maxiter.yaml"], "planner.max_iter: must be at least 1, got -6"),
    "horizon 0": (["compare", "--config", "horizon.yaml"], "planner.horizon: must be at least 1, got 0"),
    "vehicles 0": (["compare", "--vehicles", "0"], "fleet.vehicles: must be at least 1, got 0 (--vehicles)"),
    "nan in a list": (["compare", "--config", "nan.yaml"], "nan.yaml: planner.q[2]: must be a finite number, got nan"),
    # a setting that may be off (None) takes None or its type, nothing else
    "word for a number or none": (["compare", "--config", "close.yaml"], "fleet.junction_close: 'near' is not of type"),
    "number for a text or none": (["compare", "--config", "url.yaml"], "lmm.base_url: 8080 is not of type"),
    "trips": (["map", "--trips", "100000000"], "preview.trips: must be in [1, 1000], got 100000000 (--trips)"),
    # files that are not text, or not what they should be
    "png config": (["compare", "--config", "pic.png"], "pic.png: not a text file (a config file is UTF-8 text)"),
    "png experiment": (["experiment", "pic.png"], "pic.png: not a text file (an experiment file is UTF-8 text)"),
    "png map": (["map", "--map", "pic.png"], "pic.png: not a text file (an OpenDRIVE map is XML text)"),
    "png lmm config": (["lmm", "check", "--config", "pic.png"], "pic.png: not a text file"),
    "config dir": (["compare", "--config", "run"], "run: a directory, not a config file"),
    "config list": (["compare", "--config", "list.yaml"], "list.yaml: <root>: expected a mapping"),
    "seed bad map": (["memory", "seed", "--map", "pic.png", "--memory", "new.sqlite"], "pic.png: not a text file"),
    "png import": (["memory", "import", "pic.png", "--memory", "m.sqlite"], "memory import pic.png: not a text"),
    # damaged files of a run
    "report bad config": (["report", "badconfig"], "badconfig/config.yaml: not valid YAML"),
    "resume bad config": (["compare", "--resume", "badconfig"], "badconfig/config.yaml: not valid YAML"),
    "render bad config": (["render", "badconfig"], "badconfig/config.yaml: not valid YAML"),
    "render truncated frames": (["render", "badframes"], "frames.npz: damaged frames file"),
    # outputs under a directory that cannot be created
    "render out": (["render", "run", "--out", "file/sub/x.gif"], "cannot create file/sub"),
    "render out suffix": (["render", "run", "--out", "x.png"], "--out x.png: a .gif file for --format gif"),
    "map out": (["map", "--out", "file/sub"], "--out file/sub: cannot create the run directory"),
    "compare out file": (["compare", "--out", "file"], "--out file: a file, not a directory"),
    "export out": (["memory", "export", "file/sub/m.jsonl", "--memory", "mem.sqlite"], "cannot create file/sub"),
    "show out": (["memory", "show", "1", "--out", "file/sub", "--memory", "mem.sqlite"], "cannot create file/sub"),
    # endpoints
    "url ipv6": (["lmm", "check", "--lmm-base-url", "http://[::1"], "--lmm-base-url: not a URL"),
    "url words": (["lmm", "check", "--lmm-base-url", "not a url"], "need an http:// or https:// URL with a host"),
    "url ftp": (["lmm", "check", "--lmm-base-url", "ftp://x/v1"], "need an http:// or https:// URL"),
    "url no host": (["lmm", "check", "--lmm-base-url", "http://"], "need an http:// or https:// URL"),
    # messages that said the wrong thing
    "report missing": (["report", "nowhere"], "nowhere: no such directory"),
    "report file": (["report", "pic.png"], "pic.png: a file, not a run directory"),
    "resume missing": (["compare", "--resume", "nowhere"], "--resume nowhere: no such directory"),
    "map empty": (["compare", "--map", ""], "--map: empty; name a map file"),
    "map directory": (["compare", "--map", "run"], "run: a directory, not a map file"),
    "methods twice": (["compare", "--methods", "df,df"], "schedule.methods: df twice"),
    "episodes twice": (["compare", "--episodes", "1,1"], "episode.episodes: 1 twice"),
    "not a run": (["compare", "--out", "place-not-run"], "holds files that are not a run"),
    "export suffix": (["memory", "export", "x.txt", "--memory", "mem.sqlite"], "write a memory file (.sqlite"),
    # runs that fail at their start leave no run directory
    "too many vehicles": (["compare", "--vehicles", "900", "--runs-dir", "runs"], "900 vehicles do not fit"),
    "bad map": (["run", "--map", "pic.png", "--runs-dir", "runs"], "not a text file"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(place, capsys, case):
    argv, needle = CASES[case]
    if case == "not a run":
        (place / "place-not-run").mkdir()
        (place / "place-not-run" / "notes.txt").write_text("mine\n")
    if "mem.sqlite" in argv:
        from lmmcodrive.lmm.memory import MemoryRecord, MemoryStore

        store = MemoryStore(place / "mem.sqlite")
        store.add(MemoryRecord(kind="schedule", origin="seeded", prompt="p", image=PNG))
        store.close()
    _bad(place, capsys, argv, needle)


def test_a_maps_env_that_is_no_directory_is_said(place, capsys, monkeypatch):
    monkeypatch.setenv("LMMCODRIVE_MAPS", str(place / "nowhere"))
    _bad(place, capsys, ["map", "--map", "Town01"], "LMMCODRIVE_MAPS=")
    assert main(["maps"]) == 0
    assert "no such directory" in capsys.readouterr().err


def test_a_map_whose_lanes_lead_nowhere_says_so(place, capsys):
    road = (
        '<road name="r" length="50" id="1" junction="-1"><link/><planView><geometry s="0" x="0" y="0" hdg="0" '
        'length="50"><line/></geometry></planView><lanes><laneSection s="0"><center><lane id="0" type="none" '
        'level="false"/></center><right><lane id="-1" type="driving" level="false"><width sOffset="0" a="3.5" '
        'b="0" c="0" d="0"/></lane></right></laneSection></lanes></road>'
    )
    (place / "one.xodr").write_text(f'<?xml version="1.0"?><OpenDRIVE><header/>{road}</OpenDRIVE>')
    _bad(place, capsys, ["map", "--map", "one.xodr"], "continue into no other lane")


def test_a_failed_start_leaves_no_run_and_the_corrected_rerun_goes_into_the_same_out(place, capsys):
    _bad(place, capsys, ["compare", "--methods", "df", "--episodes", "1", "--vehicles", "900", "--out", "x"], "fit")
    assert not (place / "x").exists()
    # what an older version left at a failed start (config.yaml, run.json, an empty episodes/) is not a run
    (place / "x" / "episodes").mkdir(parents=True)
    (place / "x" / "config.yaml").write_text("{}\n")
    (place / "x" / "run.json").write_text("{}\n")
    argv = ["compare", "--methods", "df", "--episodes", "1", "--vehicles", "2", "--duration", "5"]
    assert main([*argv, "--time-cap", "5", "--out", "x", "--no-report"]) == 0
    assert (place / "x" / "episodes" / "df-ep1" / "metrics.json").is_file()


def test_resume_runs_a_cell_with_a_damaged_metrics_file_again(place, caplog):
    assert main(["compare", "--resume", "badmetrics", "--no-report"]) == 0
    assert "metrics.json: damaged metrics file, not valid JSON" in caplog.text
    assert "running the cell again" in caplog.text
    assert json.loads((place / "badmetrics" / "episodes" / "df-ep1" / "metrics.json").read_text())["requests"] >= 1


def test_a_failed_render_keeps_the_good_animation(place, capsys):
    from lmmcodrive.errors import ConfigError
    from lmmcodrive.experiment.frames import load_frames
    from lmmcodrive.maps import load_map
    from lmmcodrive.render.animate import write_animation

    assert main(["render", "run", "--size", "64", "--fps", "5"]) == 0
    gif = place / "run" / "episodes" / "df-ep1" / "bev.gif"
    good = gif.read_bytes()
    frames = load_frames(place / "run" / "episodes" / "df-ep1" / "frames.npz", load_map())

    def broken():
        yield frames[0]
        raise ConfigError("the frames ran out")

    with pytest.raises(ConfigError):
        write_animation(broken(), gif)
    assert gif.read_bytes() == good
    assert sorted(p.name for p in gif.parent.iterdir() if "partial" in p.name) == []


def test_paired_csv_of_a_one_method_run_has_its_header(good_run):
    header = (good_run / "paired.csv").read_text().splitlines()
    assert len(header) == 1 and header[0].endswith("metric,a,b,diff,ci_low,ci_high,n,p")


def test_demand_past_the_time_cap_is_never_generated():
    from lmmcodrive.config import DemandConfig
    from lmmcodrive.sim.demand import generate_requests

    rng = np.random.default_rng
    points = list(range(4))
    dist = np.full((4, 4), 500.0)
    capped = generate_requests(points, dist, rng(1), DemandConfig(duration=1e9), until=30.0)
    short = generate_requests(points, dist, rng(1), DemandConfig(duration=30.0))
    assert max(r.time for r in capped) <= 30.0
    assert [(r.time, r.origin, r.destination) for r in capped] == [(r.time, r.origin, r.destination) for r in short]


def test_a_huge_duration_with_a_short_cap_finishes(place, capsys):
    argv = ["compare", "--methods", "df", "--episodes", "1", "--vehicles", "2", "--duration", "1e9"]
    assert main([*argv, "--time-cap", "5", "--out", "huge", "--no-report"]) == 0
    metrics = json.loads((place / "huge" / "episodes" / "df-ep1" / "metrics.json").read_text())
    assert metrics["requests"] <= 10 + 5  # the first wave and the wave at 0 < t <= 5 s, nothing after the cap


def test_every_numeric_setting_has_a_range_and_the_defaults_lie_in_it():
    import dataclasses
    import typing

    from lmmcodrive.config import ExperimentConfig, check_ranges
    from lmmcodrive.ranges import RANGES

    config = ExperimentConfig()
    numeric = []
    for section in dataclasses.fields(config):
        part = getattr(config, section.name)
        hints = typing.get_type_hints(type(part))
        for f in dataclasses.fields(part):
            hint = hints[f.name]
            args = typing.get_args(hint)
            optional = set(args) - {type(None)} if type(None) in args else set()  # float | None: a number or off
            if (
                hint in (int, float)
                or (typing.get_origin(hint) is tuple and args and args[0] in (int, float))
                or (optional and optional <= {int, float})
            ):
                numeric.append(f"{section.name}.{f.name}")
    assert sorted(numeric) == sorted(RANGES)
    check_ranges(config)
