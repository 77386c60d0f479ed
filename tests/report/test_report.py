"""report.html in a real headless browser (Debian's chromium and chromium-driver, driven by selenium): it loads
from the run directory with no network and no console error, its tables equal cells.csv, every image (plots, the
Fig. 4 pair, the animation, the images the model was shown) is there, and a screenshot is kept as an artefact."""

from __future__ import annotations

import csv
import math
import os
import re
import shutil
from pathlib import Path

import pytest

from lmmcodrive.cli import main
from tests.browser import headless_chromium, save_screenshot
from tests.report.scripted import run_with_scripted_model
from tests.support import REPO

pytestmark = pytest.mark.slow

ARTIFACTS = Path(os.environ.get("LMMCODRIVE_TEST_ARTIFACTS", REPO / "test-artifacts"))


def _browser():
    return headless_chromium()


@pytest.fixture(scope="module")
def lmm_run(tmp_path_factory):
    """A small grid with LMM scheduling and grouping cells, run through the CLI against a scripted server."""
    exp = {
        "name": "report-test",
        "base": {
            "fleet": {"vehicles": 3},
            "demand": {"initial_requests": 3, "duration": 10.0, "wave_max": 2},
            "episode": {"time_cap": 70.0},
            "lmm": {"group_every": 5},
        },
        "grid": {"groupings": ["manhattan", "none", "lmm"], "methods": ["df", "lmm"], "episodes": [1, 2]},
    }
    return run_with_scripted_model(tmp_path_factory.mktemp("report"), exp, jobs=2)


def test_the_report_loads_offline_and_shows_what_the_run_measured(lmm_run):
    report = lmm_run / "report.html"
    assert report.is_file() and (lmm_run / "plots" / "ablation-1.png").is_file()
    text = report.read_text()
    assert "lmmcodrive experiment" in text  # the command as given
    assert "http://" not in text.replace(">http://", "") and "https://" not in text  # nothing fetched
    rows = {r["cell"]: r for r in csv.DictReader((lmm_run / "cells.csv").open(newline=""))}
    alone = lmm_run.parent / "alone"  # the page alone, away from its run directory: it must still show everything
    alone.mkdir(exist_ok=True)
    shutil.copy(report, alone / "report.html")
    browser = _browser()
    try:
        browser.get((alone / "report.html").as_uri())
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        save_screenshot(browser, ARTIFACTS / "report.png")
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors
        cells = browser.execute_script(
            "return [...document.querySelectorAll('td[data-cell]')].map(td => [td.dataset.cell, td.dataset.metric,"
            " td.textContent])"
        )
        assert len(cells) >= len(rows) * 3
        for cell, metric, shown in cells:
            value = float(rows[cell][metric])
            if math.isnan(value):
                assert shown == "n/a", (cell, metric, shown)
            else:
                assert float(shown) == pytest.approx(value, abs=0.006), (cell, metric, shown)
        # every picture is inline (plots, the Fig. 4 pair, the animation, and in closed <details>, loaded lazily,
        # the model's images): open everything and load it all now
        browser.execute_script(
            "document.querySelectorAll('details').forEach(d => d.open = true);"
            "document.querySelectorAll('img[loading=lazy]').forEach(i => i.loading = 'eager')"
        )
        images = browser.execute_script(
            "return [...document.images].map(i => [i.getAttribute('src').slice(0, 40), i.complete, i.naturalWidth])"
        )
        import time

        deadline = time.time() + 30
        while not all(ok and w > 0 for _, ok, w in images) and time.time() < deadline:
            time.sleep(0.2)
            images = browser.execute_script(
                "return [...document.images].map(i => [i.getAttribute('src').slice(0,40), i.complete, i.naturalWidth])"
            )
        assert all(ok and w > 0 for _, ok, w in images), [i for i in images if not (i[1] and i[2] > 0)]
        srcs = [s for s, _, _ in images]
        assert all(s.startswith("data:image/") for s in srcs)
        shown_to_model = browser.execute_script("return document.querySelectorAll('.decision img').length")
        assert shown_to_model > 0
        assert sum(s.startswith("data:image/png") for s in srcs) >= 6 + shown_to_model  # plots, Fig. 4 pair
        assert sum(s.startswith("data:image/gif") for s in srcs) == 1  # the animation
        if sum(float(r["collisions"]) for r in rows.values()) == 0:  # no empty collisions panel
            assert re.search(r"\(no collisions( and no close pairs)? under any grouping: not drawn\)", text)
        decisions = browser.execute_script("return document.querySelectorAll('.decision').length")
        logged = sum(
            len((lmm_run / "episodes" / c / "lmm.jsonl").read_text().splitlines())
            for c in rows
            if (lmm_run / "episodes" / c / "lmm.jsonl").is_file()
        )
        assert decisions == logged > 0
        ablation = browser.execute_script(
            "return [...document.querySelectorAll('table.ablation tbody tr')].map(r => r.cells[0].textContent)"
        )
        assert ablation == ["manhattan", "none", "lmm"]
    finally:
        browser.quit()


def test_report_of_an_unfinished_run_is_a_clear_error(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "nowhere: no such directory" in capsys.readouterr().err  # no --resume suggested for a missing directory
    assert main(["report", str(tmp_path)]) == 2
    assert "not a run directory (no config.yaml)" in capsys.readouterr().err
    (tmp_path / "config.yaml").write_text("{}\n", encoding="utf-8")
    assert main(["report", str(tmp_path)]) == 2
    assert f"no cells.csv (not a finished run; finish it with --resume {tmp_path})" in capsys.readouterr().err


def test_figures_drawn_by_a_helper_process_make_the_same_page(lmm_run, tmp_path):
    """``lmmcodrive run`` has the report's figures drawn by a helper process (``experiment.runner.Helper``) while
    it writes the rest; the page must be the one written with every figure drawn here."""
    from lmmcodrive.experiment.runner import Helper
    from lmmcodrive.report import warm_plots, write_report

    pages = []
    for k, helper in enumerate((None, Helper(warm_plots, (None, ()), "the pictures"))):
        run = shutil.copytree(lmm_run, tmp_path / str(k) / lmm_run.name)
        try:
            pages.append(write_report(run, animation=False, helper=helper).read_text())
        finally:
            if helper is not None:
                assert helper.proc is not None  # it did run in another process
                helper.close()
        assert sorted(p.name for p in (run / "plots").glob("*.png")) == sorted(
            p.name for p in (lmm_run / "plots").glob("*.png")
        )
    assert pages[0] == pages[1] and pages[0].count('class="plot"') >= 3
