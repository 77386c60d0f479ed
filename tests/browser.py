"""A real headless browser for the page tests (Debian's chromium and chromium-driver, driven by selenium)."""

from __future__ import annotations

import os
import shutil

import pytest


def headless_chromium(window: str = "1280,2400", network_log: bool = False):
    """A Chrome driver; skips (fails on CI, which installs them) without chromium and its driver. ``network_log``
    keeps the DevTools network events (``get_log("performance")``)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not chromium or not driver:
        why = "needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(f"the page test {why}; .ci/run installs them")
        pytest.skip(f"the page test {why}")
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (the test extra)")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        f"--window-size={window}",
        "--disable-dev-shm-usage",
    ):
        options.add_argument(arg)
    logs = {"browser": "ALL"} | ({"performance": "ALL"} if network_log else {})
    options.set_capability("goog:loggingPrefs", logs)
    return webdriver.Chrome(service=Service(driver), options=options)


def save_screenshot(browser, path, tries: int = 3) -> None:
    """The page's screenshot, kept as a test artefact, once the page has finished loading. With both cores busy
    (the suite runs on every core) chromium's renderer can miss the driver's deadline for a screenshot of a large
    page ("timeout from aborted by navigation"); that is the machine's load, not the page, so the screenshot is
    tried again, up to ``tries`` times, and the last failure raised."""
    import time

    from selenium.common.exceptions import TimeoutException

    for attempt in range(tries):
        deadline = time.monotonic() + 60
        while browser.execute_script("return document.readyState") != "complete":
            if time.monotonic() > deadline:
                raise TimeoutException(f"the page did not finish loading in 60 s (for {path})")
            time.sleep(0.1)
        try:
            browser.save_screenshot(str(path))
            return
        except TimeoutException:
            if attempt == tries - 1:
                raise
            time.sleep(2.0)
