"""A real browser for the page tests (tests/test_view.py, tests/train/test_report.py): Debian's
headless Chromium driven by selenium through Debian's chromedriver. The ``browser`` fixture
(session-scoped; conftest.py imports it) skips, saying why, where either is missing: a missing
test dependency, so a failure under ``FNAV_STRICT_SKIPS=1`` (scripts/test.sh installs both).

:func:`load` opens a page from the file system and returns what it logged to the console and
every URL it requested; :func:`screenshot` writes a picture of it for the test's output, and
also under ``docs/`` when ``FNAV_DOCS_SCREENSHOTS=1`` (how docs/report.png and docs/view.png are made)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from strict_skips import MISSING_DEPENDENCY

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
DOCS = Path(__file__).resolve().parents[1] / "docs"
#: The window the pages are looked at (and pictured) in.
WINDOW = (1400, 1800)


@pytest.fixture(scope="session")
def browser():
    missing = [str(path) for path in (CHROMIUM, CHROMEDRIVER) if not path.is_file()]
    if missing:
        pytest.skip(f"{MISSING_DEPENDENCY} {', '.join(missing)} (Debian: apt-get install chromium chromium-driver; "
                    "scripts/test.sh installs them)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                 "--disable-background-networking", "--disable-extensions", f"--window-size={WINDOW[0]},{WINDOW[1]}"):
        options.add_argument(flag)
    # The console and the network (DevTools' events), to check what a page logs and asks for.
    options.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def load(driver, page: Path) -> tuple[list[dict], list[str]]:
    """Opens ``page`` (a file) and waits until it and the images in view have loaded; returns its
    console messages of level SEVERE (errors, refused loads, script exceptions) and the URLs it
    requested."""
    for kind in ("browser", "performance"):
        driver.get_log(kind)  # drops what an earlier page left
    driver.get(Path(page).resolve().as_uri())
    _wait_for_images(driver)
    errors = [entry for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]
    requested = []
    for entry in driver.get_log("performance"):
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.requestWillBeSent":
            requested.append(message["params"]["request"]["url"])
    return errors, requested


def _wait_for_images(driver) -> None:
    """Until the images in view have loaded (or failed to; at most 5 s)."""
    driver.execute_async_script("""
        var done = arguments[arguments.length - 1];
        var pending = Array.prototype.filter.call(document.images, function (i) {
          var box = i.getBoundingClientRect();  // lazy ones out of view load only when scrolled to
          return !i.complete && box.bottom > 0 && box.top < window.innerHeight;
        });
        if (!pending.length) { done(); return; }
        var left = pending.length;
        pending.forEach(function (i) { i.addEventListener('load', next); i.addEventListener('error', next); });
        function next() { if (--left === 0) done(); }
        setTimeout(done, 5000);""")


def screenshot(driver, out_dir: Path, name: str, *, docs: bool = False) -> Path:
    """The window as ``out_dir/NAME`` (the test's output); a picture the docs show (``docs``) is
    copied to ``docs/NAME`` too when ``FNAV_DOCS_SCREENSHOTS=1``."""
    _wait_for_images(driver)  # those a scroll brought into view
    path = Path(out_dir) / name
    assert driver.save_screenshot(str(path)), f"no screenshot written to {path}"
    if docs and os.environ.get("FNAV_DOCS_SCREENSHOTS") == "1":
        shutil.copyfile(path, DOCS / name)
    return path


def visible(driver, selector: str) -> list:
    """The elements matching ``selector`` that are shown (not filtered out)."""
    return [element for element in driver.find_elements("css selector", selector) if element.is_displayed()]
