"""Resumable comparisons: a run killed mid-way is finished with --resume and gives the same tables as one that ran
through; an interrupted episode is never taken as finished; an existing --out is refused unless resuming."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
ARGS = [
    "--methods",
    "df,fcfs",
    "--episodes",
    "1,2",
    "--vehicles",
    "3",
    "--duration",
    "10",
    "--time-cap",
    "25",
    "--jobs",
    "1",
]  # one episode after another, so that df-ep1 is finished when df-ep2 is (the pool: test_executors)


def _cli(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "lmmcodrive", *args], cwd=ROOT, capture_output=True, text=True, timeout=600, **kw
    )


def _untimed(path):
    import csv

    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if "_ms" not in k} for row in csv.DictReader(f)]


def test_a_killed_run_resumes_to_the_same_tables(tmp_path):
    straight = tmp_path / "straight"
    assert _cli("compare", *ARGS, "--out", str(straight)).returncode == 0

    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lmmcodrive", "compare", *ARGS, "--out", str(killed)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 300
    while not (killed / "episodes" / "df-ep2" / "metrics.json").exists():
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.time() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    finished = sorted(p.name for p in (killed / "episodes").iterdir() if not p.name.startswith("."))
    assert "df-ep1" in finished and "df-ep2" in finished and not (killed / "table1.md").exists()
    for name in finished:  # whatever has its final name is complete
        assert (killed / "episodes" / name / "metrics.json").is_file()

    kept = (killed / "episodes" / "df-ep1" / "metrics.json").stat().st_mtime_ns
    again = _cli("compare", *ARGS, "--out", str(killed))
    assert again.returncode == 2 and "--resume" in again.stderr  # an existing run is not silently reused
    resumed = _cli("compare", "--resume", str(killed))
    assert resumed.returncode == 0, resumed.stderr
    for name in ("table1.md", "table1.tex"):
        assert (killed / name).read_text() == (straight / name).read_text()
    assert _untimed(killed / "table1.csv") == _untimed(straight / "table1.csv")  # every metric but wall times
    assert not [p for p in (killed / "episodes").iterdir() if p.name.endswith(".partial")]
    assert (killed / "episodes" / "df-ep1" / "metrics.json").stat().st_mtime_ns == kept  # not run again


def test_resume_refuses_options_that_would_change_the_run(tmp_path):
    out = tmp_path / "run"
    assert _cli("compare", *ARGS[:4], "--vehicles", "2", "--time-cap", "5", "--out", str(out)).returncode == 0
    bad = _cli("compare", "--resume", str(out), "--vehicles", "5")
    assert bad.returncode == 2 and "drop --vehicles" in bad.stderr
    missing = _cli("compare", "--resume", str(tmp_path / "nothing"))
    assert missing.returncode == 2 and "nothing: no such directory" in missing.stderr
