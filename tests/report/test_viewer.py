"""viewer.html in a real headless browser: it loads from the run directory with no console error and nothing
fetched over the network; scrubbing the timeline changes the drawn frame; a click on a car shows its id and task;
a layer toggle changes the drawing; the model's decisions of a scripted-server run are listed and a click jumps
the timeline to them; report.html links to it per cell. A screenshot is kept as an artefact."""

from __future__ import annotations

import csv
import json
import shutil
import time

import pytest

from lmmcodrive.cli import main
from tests.browser import headless_chromium, save_screenshot
from tests.report.scripted import run_with_scripted_model
from tests.report.test_report import ARTIFACTS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Two cells on the built-in town, one of them asking a scripted model to schedule, through the CLI."""
    exp = {
        "name": "viewer-test",
        "base": {
            "fleet": {"vehicles": 4},
            "demand": {"initial_requests": 2, "duration": 60.0, "wave_max": 2},
            "episode": {"time_cap": 150.0},
        },
        "grid": {"methods": ["df", "lmm"], "episodes": [1]},
    }
    return run_with_scripted_model(tmp_path_factory.mktemp("viewer"), exp, jobs=1)


def _cells(run_dir):
    return [r["cell"] for r in csv.DictReader((run_dir / "cells.csv").open(newline=""))]


def _open(browser, page, cell):
    browser.get(page.as_uri() + f"#cell={cell}")
    deadline = time.time() + 30
    while time.time() < deadline:
        state = browser.execute_script("return LMMV.state()")
        if state["ready"] and state["cell"] == cell:
            return state
        time.sleep(0.1)
    raise AssertionError(f"the viewer did not show {cell}: {browser.execute_script('return LMMV.state()')}")


def _pixels(browser) -> str:
    return browser.execute_script("return document.getElementById('map').toDataURL()")


def test_the_viewer_shows_an_episode_and_answers_the_user(run):
    cells = _cells(run)
    lmm_cell = next(c for c in cells if c.endswith("lmm-ep1"))
    page = run / "viewer.html"
    assert page.is_file()  # written with the report
    report = (run / "report.html").read_text()
    for cell in cells:
        assert f'href="viewer.html#cell={cell}"' in report
    browser = headless_chromium("1400,900", network_log=True)
    from selenium.webdriver.common.action_chains import ActionChains  # selenium is there: the browser started

    try:
        state = _open(browser, page, lmm_cell)
        assert state["vehicles"] == 4 and state["errors"] == []
        # scrubbing: the END key takes the timeline to the episode's end, and the frame drawn changes
        before = _pixels(browser)
        scrub = browser.find_element("id", "scrub")
        scrub.click()
        scrub.send_keys("\ue010")  # END
        after = browser.execute_script("return LMMV.state()")
        assert after["t"] > state["t"] + 10 and after["frame"] > 0
        assert _pixels(browser) != before
        # a click on a car: where the page draws it, a real click shows its id and task
        browser.execute_script("LMMV.seek(20)")
        vehicle = 2
        x, y = browser.execute_script(f"return LMMV.screenOf({vehicle})")  # CSS pixels from the canvas' corner
        canvas = browser.find_element("id", "map")
        width, height = browser.execute_script(
            "const r = arguments[0].getBoundingClientRect(); return [r.width, r.height]", canvas
        )
        ActionChains(browser).move_to_element_with_offset(canvas, x - width / 2, y - height / 2).click().perform()
        info = browser.find_element("id", "info").text
        assert info.startswith(f"V{vehicle} ") and "task:" in info and "its group's solve:" in info, info
        assert browser.execute_script("return LMMV.state().selected")["id"] == vehicle
        # a layer toggle changes the drawing
        before = _pixels(browser)
        browser.find_element("id", "layer-requests").click()
        assert _pixels(browser) != before
        browser.find_element("id", "layer-requests").click()
        # the model's decisions are listed; a click jumps the timeline to the decision's time
        decisions = browser.find_elements("css selector", "#decisions .decision")
        logged = [json.loads(line) for line in (run / "episodes" / lmm_cell / "lmm.jsonl").read_text().splitlines()]
        assert len(decisions) == len(logged) > 1
        last = logged[-1]
        assert last["time"] > 0 and f"t = {last['time']:.1f} s · schedule · {last['model']}" in decisions[-1].text
        browser.execute_script("arguments[0].scrollIntoView()", decisions[-1])
        decisions[-1].click()
        assert browser.execute_script("return LMMV.state().t") == pytest.approx(last["time"], abs=0.051)
        assert browser.find_element("id", "clock").text == f"t = {last['time']:.1f} s"
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        save_screenshot(browser, ARTIFACTS / "viewer.png")
        # nothing went over the network: every request the page made was for a file beside it
        urls = []
        for entry in browser.get_log("performance"):
            message = json.loads(entry["message"])["message"]
            if message.get("method") == "Network.requestWillBeSent":
                urls.append(message["params"]["request"]["url"])
        assert urls and all(u.startswith(("file://", "data:")) for u in urls), urls
        assert any(u.endswith(f"episodes/{lmm_cell}/view.js") for u in urls)
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors
    finally:
        browser.quit()


def test_view_writes_one_cell_and_says_what_is_wrong(run, capsys):
    cells = _cells(run)
    assert main(["view", str(run), "--episode", cells[0]]) == 0
    assert "viewer.html" in capsys.readouterr().out
    assert main(["view", str(run), "--episode", "nope-ep9"]) == 2
    err = capsys.readouterr().err
    assert "nope-ep9" in err and cells[0] in err and len(err.strip().splitlines()) == 1
    assert main(["view", str(run / "episodes")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_a_run_recorded_before_the_viewer_still_gets_its_report(run, tmp_path, capsys):
    """Frames written before the viewer existed (no round data): the report says so instead of failing, and
    ``view`` says it in one line."""
    import numpy as np

    from lmmcodrive.viewer import ROUND_ARRAYS

    old = tmp_path / "old"
    shutil.copytree(run, old)
    for path in (old / "episodes").glob("*/frames.npz"):
        with np.load(path) as z:
            kept = {k: z[k] for k in z.files if k not in ROUND_ARRAYS}
        np.savez_compressed(path, **kept)
    (old / "viewer.html").unlink()
    assert main(["report", str(old), "--no-animation"]) == 0
    assert "recorded before the viewer existed" in (old / "report.html").read_text()
    assert not (old / "viewer.html").exists()
    capsys.readouterr()
    assert main(["view", str(old)]) == 2
    err = capsys.readouterr().err.strip()
    assert "recorded before the viewer existed" in err and len(err.splitlines()) == 1
