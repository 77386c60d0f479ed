"""The same grid gives the same cells run here, in the process pool and as Ray tasks; cells.csv and cells.parquet
hold every cell's metrics; a grid killed mid-run resumes to the same tables."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from lmmcodrive.experiment.execute import run_experiment
from lmmcodrive.experiment.grid import experiment_from_dict
from lmmcodrive.experiment.rundir import write_run_metadata
from lmmcodrive.experiment.runner import HELPER_ANSWER_BYTES, Aside, Execution, Feed, FollowUp, Helper, start_workers
from lmmcodrive.report import first_cell_follow_up, write_report

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
GRID = {
    "name": "tiny",
    "base": {
        "fleet": {"vehicles": 3},
        "demand": {"initial_requests": 3, "duration": 10.0, "wave_max": 2},
        "episode": {"time_cap": 20.0},
        "render": {"record": False},
    },
    "grid": {"groupings": ["manhattan", "none"], "methods": ["df", "fcfs"], "episodes": [1, 2]},
}
WALL = ("planner_ms", "_s")  # wall-clock columns differ from run to run


def _untimed(rows):
    return [{k: v for k, v in r.items() if not any(w in k for w in WALL)} for r in rows]


def _csv(path):
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _cells(run_dir):
    out = {}
    for d in sorted((run_dir / "episodes").iterdir()):
        metrics = json.loads((d / "metrics.json").read_text())
        rounds = _csv(d / "rounds.csv")
        out[d.name] = (_untimed([metrics])[0], _untimed(rounds), (d / "requests.csv").read_text())
    return out


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    run_experiment(experiment_from_dict(GRID), out, Execution(executor="serial"))
    return out


def test_the_pool_gives_the_cells_of_a_serial_run(serial_run, tmp_path):
    results = run_experiment(experiment_from_dict(GRID), tmp_path, Execution(executor="pool", jobs=2))
    assert len(results) == 8
    assert _cells(tmp_path) == _cells(serial_run)
    assert _untimed(_csv(tmp_path / "cells.csv")) == _untimed(_csv(serial_run / "cells.csv"))
    assert (tmp_path / "table1.md").read_text() == (serial_run / "table1.md").read_text()


def test_workers_are_forked_with_the_scenarios_built_here_or_spawned_while_a_thread_runs(serial_run, tmp_path):
    from lmmcodrive.experiment.cells import Resources
    from lmmcodrive.experiment.runner import preflight

    experiment = experiment_from_dict(GRID)
    scenarios = preflight(experiment.cells())
    workers = start_workers(2, scenarios)
    try:
        assert workers.forked  # the suite's workers run no thread of their own
        key = Resources.key(experiment.cells()[0].config)
        assert workers.pool.submit(_scenario_points, key).result() == len(scenarios[key].points)  # not built again
        run_experiment(experiment, tmp_path / "forked", Execution(executor="pool", jobs=2, workers=workers))
    finally:
        workers.close()
    assert _cells(tmp_path / "forked") == _cells(serial_run)
    release = threading.Event()
    busy = threading.Thread(target=release.wait)
    busy.start()
    try:
        spawned = start_workers(2)
        try:
            assert not spawned.forked
            run_experiment(experiment, tmp_path / "spawned", Execution(executor="pool", jobs=2, workers=spawned))
        finally:
            spawned.close()
    finally:
        release.set()
        busy.join()
    assert _cells(tmp_path / "spawned") == _cells(serial_run)


def _scenario_points(key: str) -> int:  # in a worker: the scenario it was given (module level: the pool pickles it)
    from lmmcodrive.experiment.cells import WORKER

    return len(WORKER["resources"]._scenarios[key].points)


def test_cells_csv_and_parquet_hold_every_cell(serial_run):
    import pyarrow.parquet as pq

    rows = _csv(serial_run / "cells.csv")
    assert [r["cell"] for r in rows][:3] == ["manhattan-df-ep1", "manhattan-df-ep2", "manhattan-fcfs-ep1"]
    table = pq.read_table(serial_run / "cells.parquet").to_pylist()
    assert len(rows) == len(table) == 8
    for row, rec in zip(rows, table, strict=True):
        metrics = json.loads((serial_run / "episodes" / row["cell"] / "metrics.json").read_text())
        assert (row["map"], row["grouping"], row["method"], int(row["episode"])) == (
            rec["map"],
            rec["grouping"],
            rec["method"],
            rec["episode"],
        )
        for key in ("T_atc", "served", "collisions", "requests", "vehicle_km"):
            assert float(row[key]) == pytest.approx(metrics[key], nan_ok=True)
            assert (rec[key] is None and metrics[key] != metrics[key]) or rec[key] == pytest.approx(metrics[key])
    summary = _csv(serial_run / "summary.csv")
    assert {(r["grouping"], r["method"]) for r in summary} == {
        ("manhattan", "df"),
        ("manhattan", "fcfs"),
        ("none", "df"),
        ("none", "fcfs"),
    }
    paired = _csv(serial_run / "paired.csv")
    assert {(r["grouping"], r["a"], r["b"], r["metric"]) for r in paired} >= {("manhattan", "df", "fcfs", "wait_mean")}
    md = (serial_run / "table1.md").read_text()
    assert "### map gridtown, vehicles 3, planner admm, grouping manhattan" in md and "grouping none" in md


def test_ray_tasks_give_the_cells_of_the_pool(serial_run, tmp_path):
    pytest.importorskip("ray", reason='Ray is an optional extra: pip install "lmmcodrive[ray]"')
    run_experiment(experiment_from_dict(GRID), tmp_path, Execution(executor="ray", jobs=2))
    # a local instance's workers run at the driver's priority, not Ray's default nice 15
    assert {json.loads(p.read_text())["nice"] for p in tmp_path.glob("episodes/*/cell.json")} == {os.nice(0)}
    assert _cells(tmp_path) == _cells(serial_run)
    assert _untimed(_csv(tmp_path / "cells.csv")) == _untimed(_csv(serial_run / "cells.csv"))
    assert not [p for p in (tmp_path / "episodes").iterdir() if p.name.endswith(".partial")]


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "lmmcodrive", *args], cwd=ROOT, capture_output=True, text=True, timeout=600
    )


def test_a_killed_grid_resumes_to_the_same_tables(serial_run, tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(GRID))
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lmmcodrive",
            "experiment",
            str(path),
            "--jobs",
            "2",
            "--out",
            str(killed),
            "--no-report",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 300
    while not [p for p in killed.glob("episodes/*/metrics.json") if not p.parent.name.startswith(".")]:
        assert proc.poll() is None, "the grid ended before it could be killed"
        assert time.time() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # the driver dies outright; its workers follow it
    proc.wait(30)
    time.sleep(1.5)
    snapshot = sorted(p.name for p in (killed / "episodes").iterdir())
    time.sleep(1.5)
    assert sorted(p.name for p in (killed / "episodes").iterdir()) == snapshot  # no orphan worker goes on
    finished = [n for n in snapshot if not n.startswith(".")]
    assert 1 <= len(finished) < 8 and not (killed / "cells.csv").exists()
    for name in finished:
        assert (killed / "episodes" / name / "metrics.json").is_file()
    kept = {n: (killed / "episodes" / n / "metrics.json").stat().st_mtime_ns for n in finished}

    again = _cli("experiment", str(path), "--out", str(killed))
    assert again.returncode == 2 and "--resume" in again.stderr
    resumed = _cli("experiment", "--resume", str(killed), "--jobs", "2", "--no-report")
    assert resumed.returncode == 0, resumed.stderr
    assert _cells(killed) == _cells(serial_run)
    assert (killed / "table1.md").read_text() == (serial_run / "table1.md").read_text()
    assert not [p for p in (killed / "episodes").iterdir() if p.name.endswith(".partial")]
    assert {n: (killed / "episodes" / n / "metrics.json").stat().st_mtime_ns for n in finished} == kept


@pytest.mark.parametrize(("sig", "word"), [(signal.SIGINT, "interrupted"), (signal.SIGTERM, "terminated (SIGTERM)")])
def test_ctrl_c_stops_the_pool_and_leaves_no_cell_taken_as_finished(tmp_path, sig, word):
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(GRID))
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lmmcodrive", "experiment", str(path), "--jobs", "2", "--out", str(out), "--no-report"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        # a test run started in the background (``cmd &``, nohup) ignores SIGINT, and an ignored signal stays
        # ignored across exec: the run would never see the Ctrl-C (it then finished with exit status 0)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 300
    while not [p for p in out.glob("episodes/.*.partial")]:
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and word in err and "Traceback" not in err
    if not list(out.glob("episodes/*/metrics.json")):  # stopped before a cell finished: no run, nothing left
        assert not out.exists() and "--resume" not in err
        return
    assert f"--resume {out}" in err
    snapshot = sorted(p.name for p in (out / "episodes").iterdir())
    time.sleep(2.0)
    assert sorted(p.name for p in (out / "episodes").iterdir()) == snapshot  # the workers stopped
    for name in snapshot:
        if not name.startswith("."):
            assert (out / "episodes" / name / "metrics.json").is_file()
    assert not (out / "cells.csv").exists()


def test_a_worker_that_dies_stops_the_run_with_a_clear_error(tmp_path):
    import multiprocessing
    import threading

    from lmmcodrive.errors import ExperimentError

    def kill_a_worker():
        deadline = time.time() + 120
        while not list(tmp_path.glob("episodes/.*.partial")) and time.time() < deadline:
            time.sleep(0.05)
        os.kill(multiprocessing.active_children()[0].pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_a_worker, daemon=True)
    killer.start()
    with pytest.raises(ExperimentError, match=r"a worker process died.*--resume"):
        run_experiment(experiment_from_dict(GRID), tmp_path, Execution(executor="pool", jobs=2))
    killer.join(5)
    assert not (tmp_path / "cells.csv").exists()


def _fail(run_dir: str) -> None:  # a follow-up that fails (module level: the pool pickles it)
    raise OSError(f"{run_dir}: disk full")


def test_the_pool_animates_the_first_cell_behind_the_others(tmp_path, caplog):
    grid = {**GRID, "base": {**GRID["base"], "render": {"record": True}}, "grid": {"methods": ["df", "fcfs"]}}
    experiment = experiment_from_dict(grid)
    write_run_metadata(tmp_path, experiment.base, "lmmcodrive experiment tiny.yaml", {})
    follow = first_cell_follow_up(tmp_path, experiment.cells())
    assert follow is not None and follow.cell == experiment.cells()[0].name
    run_experiment(experiment, tmp_path, Execution(executor="pool", jobs=2, follow_up=follow))
    gif = tmp_path / "animation.gif"
    assert gif.is_file() and gif.read_bytes()[:6] == b"GIF89a"  # written in the pool, before any report
    assert (tmp_path / "bev_initial.png").is_file() and (tmp_path / "bev_initial.txt").is_file()  # Fig. 4 too
    made = gif.stat().st_mtime_ns
    assert 'class="animation"' in write_report(tmp_path).read_text()
    assert gif.stat().st_mtime_ns == made  # the report shows it and does not render it again
    assert first_cell_follow_up(tmp_path, experiment.cells()) is None  # nothing left to do
    failing = FollowUp(experiment.cells()[0].name, _fail, (str(tmp_path),), "a picture")
    with caplog.at_level("WARNING"):
        run_experiment(experiment, tmp_path / "again", Execution(executor="pool", jobs=2, follow_up=failing))
    assert (tmp_path / "again" / "table1.md").is_file()
    assert any("a picture after" in r.getMessage() and "disk full" in r.getMessage() for r in caplog.records)


def _note_pid(path: str, only_in: int = -1) -> None:  # an Aside's work: says which process did it
    if only_in >= 0 and os.getpid() != only_in:
        raise OSError(f"{path}: disk full")
    Path(path).write_text(str(os.getpid()))


def test_aside_work_runs_in_another_process_and_is_done_when_waited_for(tmp_path):
    out = tmp_path / "pid"
    aside = Aside(_note_pid, (str(out),), "a picture")
    aside.wait()
    assert out.read_text() != str(os.getpid())  # forked (the suite's workers run no threads of their own)


def test_aside_work_that_fails_there_is_done_here_and_its_error_raised_here(tmp_path, caplog):
    out = tmp_path / "pid"
    with caplog.at_level("WARNING"):
        Aside(_note_pid, (str(out), os.getpid()), "a picture").wait()  # fails in the child only
    assert out.read_text() == str(os.getpid()) and "a picture" in caplog.text and "status 1" in caplog.text
    with pytest.raises(OSError, match="disk full"):
        Aside(_note_pid, (str(out), 0), "a picture").wait()  # fails everywhere: the error is raised here


def test_no_fork_while_threads_run(tmp_path):
    out, release = tmp_path / "pid", threading.Event()
    busy = threading.Thread(target=release.wait)
    busy.start()
    try:
        aside = Aside(_note_pid, (str(out),), "a picture")
        assert aside.proc is None and not out.exists()  # done when waited for, here
        aside.wait()
    finally:
        release.set()
        busy.join()
    assert out.read_text() == str(os.getpid())


def _pid_and(value):  # a helper's call: which process answered, with what
    return os.getpid(), value


def _big_answer(n: int) -> bytes:
    return b"x" * n


def test_a_helper_runs_its_calls_in_order_in_another_process(tmp_path):
    out = tmp_path / "pid"
    helper = Helper(_note_pid, (str(out),), "the pictures")
    try:
        tickets = [helper.submit(_pid_and, (k,)) for k in range(5)]
        answers = [helper.result(t) for t in reversed(tickets)]  # asked out of order: answered in order anyway
        assert [v for _, v in reversed(answers)] == list(range(5))
        assert {pid for pid, _ in answers} != {os.getpid()}
        assert helper.result(0) is None and out.read_text() not in ("", str(os.getpid()))
    finally:
        helper.close()
    helper.close()  # idempotent


def test_a_helper_call_that_fails_or_answers_too_much_there_runs_here(tmp_path, caplog):
    out = tmp_path / "pid"
    helper = Helper(_note_pid, (str(out), os.getpid()), "the pictures")  # fails in the helper only
    try:
        with caplog.at_level("WARNING"):
            assert helper.result(0) is None
        assert out.read_text() == str(os.getpid()) and "disk full" in caplog.text
        big = helper.submit(_big_answer, (2 * HELPER_ANSWER_BYTES,))
        ticket = helper.submit(_pid_and, ("after",))
        assert helper.result(big) == b"x" * (2 * HELPER_ANSWER_BYTES)  # made here, the pipe kept small
        assert helper.result(ticket)[0] != os.getpid()  # the helper goes on
        with pytest.raises(OSError, match="disk full"):
            helper.result(helper.submit(_note_pid, (str(out), 0)))  # fails everywhere: raised here
    finally:
        helper.close()


def test_a_helper_that_ends_leaves_the_rest_to_this_process(tmp_path, caplog):
    helper = Helper(_pid_and, ("first",), "the pictures")
    try:
        first = helper.result(0)
        assert first[1] == "first" and first[0] != os.getpid()
        helper.proc.kill()  # killed from outside (the out-of-memory killer, say)
        helper.proc.join()
        with caplog.at_level("WARNING"):
            later = [helper.submit(_pid_and, (k,)) for k in range(3)]
            assert [helper.result(t) for t in later] == [(os.getpid(), k) for k in range(3)]
        assert "the pictures" in caplog.text
    finally:
        helper.close()


def test_a_helper_forks_no_process_while_threads_run(tmp_path):
    out, release = tmp_path / "pid", threading.Event()
    busy = threading.Thread(target=release.wait)
    busy.start()
    try:
        helper = Helper(_note_pid, (str(out),), "the pictures")
        assert helper.proc is None and not out.exists()
        assert helper.result(helper.submit(_pid_and, (1,))) == (os.getpid(), 1)
        assert out.read_text() == str(os.getpid())  # the first call, made here when its turn came
    finally:
        release.set()
        busy.join()
        helper.close()


def test_a_helper_ends_when_the_parent_closes_its_end_without_a_word(tmp_path):
    helper = Helper(_pid_and, ("first",), "the pictures")
    try:
        assert helper.result(0)[1] == "first"
        proc = helper.proc
        helper.conn.close()  # as a parent killed outright would: no goodbye on the pipe
        proc.join(timeout=10)
        assert not proc.is_alive()
    finally:
        helper.conn = None
        helper.close()


class _Collect:
    """A Feed's consumer: keeps what it is sent (waiting first, while ``gate`` is not a file) and writes it, with
    the process that did the work, to ``out`` at the end; fails on the object ``bad``."""

    def __init__(self, gate: str = "", bad=None) -> None:
        while gate and not Path(gate).exists():
            time.sleep(0.01)
        self.items, self.bad = [], bad

    def add(self, obj) -> None:
        if obj == self.bad:
            raise ValueError("a frame it cannot draw")
        self.items.append(obj)

    def finish(self, out: str) -> None:
        Path(out).write_text(json.dumps([os.getpid(), self.items]))


def _collected_here(out: str) -> None:  # a Feed's fallback: made in this process, from nothing sent
    Path(out).write_text(json.dumps([os.getpid(), "fallback"]))


def test_a_feed_takes_every_object_without_waiting_for_its_process(tmp_path):
    gate, out = tmp_path / "go", tmp_path / "out"
    feed = Feed(_Collect, (str(gate),), _collected_here, "the animation")
    try:
        chunk = "x" * 10_000
        for k in range(50):  # 500 kB, far past what a pipe holds, while the process reads none of it
            feed.send((k, chunk))
        assert len(feed.out) > 0  # kept here: send did not wait for the process
        gate.touch()
        feed.send((50, chunk))
        feed.finish(str(out)).wait()
    finally:
        feed.close()
    pid, items = json.loads(out.read_text())
    assert pid != os.getpid() and [k for k, _ in items] == list(range(51)) and {c for _, c in items} == {chunk}


def test_a_feed_whose_process_fails_or_is_killed_makes_its_product_here(tmp_path, caplog):
    out = tmp_path / "out"
    feed = Feed(_Collect, ("", 2), _collected_here, "the animation")
    for k in range(5):
        feed.send(k)  # fails on 2: the objects after it go nowhere, and finish is done here
    with caplog.at_level("WARNING"):
        feed.finish(str(out)).wait()
    assert json.loads(out.read_text()) == [os.getpid(), "fallback"] and "status 1" in caplog.text
    killed = Feed(_Collect, (str(tmp_path / "never"),), _collected_here, "the animation")
    killed.proc.kill()
    killed.proc.join()
    with caplog.at_level("WARNING"):
        for k in range(20_000):
            killed.send(k)  # a broken pipe: noted once, then sending is a no-op
        assert not killed.open
        killed.finish(str(out)).wait()
    assert json.loads(out.read_text()) == [os.getpid(), "fallback"] and "stopped taking" in caplog.text
    with pytest.raises(RuntimeError, match="before finish"):
        Feed(_Collect, (), _collected_here, "x").wait()


def test_a_feed_forks_no_process_while_threads_run_and_ends_when_its_parent_goes(tmp_path):
    out, release = tmp_path / "out", threading.Event()
    busy = threading.Thread(target=release.wait)
    busy.start()
    try:
        feed = Feed(_Collect, (), _collected_here, "the animation")
        assert feed.proc is None and not feed.open
        feed.send(1)
        feed.finish(str(out)).wait()
    finally:
        release.set()
        busy.join()
    assert json.loads(out.read_text()) == [os.getpid(), "fallback"]
    feed = Feed(_Collect, (), _collected_here, "the animation")
    proc = feed.proc
    os.close(feed.fd)  # as a parent killed outright would: no finish on the pipe
    feed.fd = None
    proc.join(timeout=10)
    assert not proc.is_alive() and proc.exitcode == 3
    feed.close()


def test_a_serial_run_animates_its_first_cell_as_it_runs_and_the_same_as_from_its_frames(tmp_path, monkeypatch, caplog):
    import lmmcodrive.report as report
    from lmmcodrive.experiment.setup import build_scenario
    from lmmcodrive.report import animate_as_recorded, write_animation_of

    monkeypatch.setattr(report, "ANIMATION_FRAMES", 7)  # a 40-round cap: every 6th of the 41 frames
    base = {**GRID["base"], "render": {"record": True, "fig4_round": 5}, "episode": {"time_cap": 40.0}}
    experiment = experiment_from_dict({**GRID, "base": base, "grid": {"methods": ["df", "fcfs"]}})
    write_run_metadata(tmp_path, experiment.base, "lmmcodrive run", {})
    first = experiment.cells()[0]
    feed = animate_as_recorded(tmp_path, first.name, build_scenario(first.config).network, first.config)
    with caplog.at_level("WARNING"):
        results = run_experiment(experiment, tmp_path, Execution(executor="serial", feed=(first.name, feed)))
        assert feed.fargs == (str(tmp_path), first.name)  # finished after its cell, while the next one ran
        feed.wait()
    assert "made here instead" not in caplog.text  # made in the feed's process
    streamed = (tmp_path / "animation.gif").read_bytes()
    note = (tmp_path / "plots" / "animation.json").read_text()
    assert json.loads(note)["stride"] == 6 and animate_as_recorded(tmp_path, first.name, None, first.config) is None
    pair = {p.name: p.read_bytes() for p in tmp_path.glob("bev_*")}  # the Fig. 4 pair, drawn by the feed too
    assert sorted(pair) == ["bev_initial.png", "bev_initial.txt", "bev_round5.png", "bev_round5.txt"]
    (tmp_path / "animation.gif").unlink()
    write_animation_of(str(tmp_path), first.name)  # from the frames file, as the report would
    assert streamed == (tmp_path / "animation.gif").read_bytes()
    assert note == (tmp_path / "plots" / "animation.json").read_text()
    for p in tmp_path.glob("bev_*"):
        p.unlink()
    report.save_fig4(tmp_path, first.name, results[0].frames.frames, first.config)  # as a run without a feed
    assert pair == {p.name: p.read_bytes() for p in tmp_path.glob("bev_*")}
