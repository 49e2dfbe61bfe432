"""The HTML report in a real browser: headless Chromium from Debian's packages (``chromium`` and
``chromium-driver``, which ``.ci/run`` installs) opens a small report built by the report's own
renderer from real figures, and the shipped full report, and finds every figure loaded and no
console errors. Selenium is pointed at ``/usr/bin/chromedriver`` (its manager would try to
download a driver) and Chromium is started without the background services that this closed
network refuses."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
# set by .ci/run once it has installed Chromium: then a missing piece is a failure, not a skip
REQUIRED = os.environ.get("AUV_MARL_REQUIRE_BROWSER") == "1"


def _unavailable(why: str):
    if REQUIRED:
        raise RuntimeError(f"AUV_MARL_REQUIRE_BROWSER=1 but {why}")
    pytest.skip(why, allow_module_level=True)


try:
    from selenium import webdriver
    from selenium.webdriver.support.ui import WebDriverWait
except ImportError:
    _unavailable("selenium is not installed (pip install 'auv-marl[browser]')")
if not (Path(CHROMIUM).exists() and Path(DRIVER).exists()):
    _unavailable(
        f"headless Chromium needs Debian's chromium and chromium-driver ({CHROMIUM}, {DRIVER}): "
        "apt-get install chromium chromium-driver"
    )

pytestmark = pytest.mark.routes
ROOT = Path(__file__).resolve().parents[1]
FLAGS = (
    "--headless=new",
    "--no-sandbox",  # as root
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    driver.set_page_load_timeout(120)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def small_report(tmp_path_factory) -> Path:
    """A report of two real figures and a table, through :func:`reproduce.report_html`."""
    from auv_marl.experiments import figures
    from auv_marl.experiments.reproduce import report_html
    from auv_marl.experiments.runner import run_episode
    from auv_marl.scenarios import load_scenario

    out = tmp_path_factory.mktemp("report")
    (out / "figures").mkdir()
    sc = load_scenario("obstacles")
    traj, rec = run_episode(sc, "pd", 0, max_steps=40)
    for fig in (
        figures.fig_paths({"pd": traj}, sc, sc.obstacle_set(), path=out / "figures" / "paths.png"),
        figures.fig_states(traj, "position_error", path=out / "figures" / "z1.png"),
    ):
        figures.plt.close(fig)
    md = (
        "# A small report\n\n| method | triggers |\n|---|---|\n"
        f"| pd | {rec['metrics']['trigger_fraction'][0]:.2f} |\n\n"
        "![paths](figures/paths.png)\n\n![position error](figures/z1.png)\n"
    )
    html = out / "report.html"
    html.write_text(report_html(md, out))
    shutil.rmtree(out / "figures")  # self-contained: the page must not need its folder
    return html


def check_page(driver, page: Path, min_images: int):
    driver.get_log("browser")  # drop what an earlier page left
    driver.get(page.as_uri())
    # get() can return before a large page has parsed: wait (no fixed sleep) for the whole document
    # and for every image to have finished, loaded or broken, before reading them
    WebDriverWait(driver, 120).until(
        lambda d: d.execute_script(
            "return document.readyState === 'complete' && Array.from(document.images).every(i => i.complete);"
        )
    )
    images = driver.execute_script(
        "return Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth, i.naturalHeight]);"
    )
    assert len(images) >= min_images, images
    broken = [alt for alt, complete, w, h in images if not (complete and w > 0 and h > 0)]
    assert not broken, f"figures that did not load: {broken}"
    errors = [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    assert not errors, errors
    return images


def test_a_small_report_shows_every_figure_without_console_errors(browser, small_report):
    images = check_page(browser, small_report, min_images=2)
    assert len(images) == 2
    assert browser.find_element("tag name", "table").text.startswith("method triggers")


def test_the_shipped_full_report_shows_every_figure(browser):
    page = ROOT / "docs" / "report" / "report.html"
    md = (ROOT / "docs" / "report" / "REPORT.md").read_text()
    check_page(browser, page, min_images=md.count("]("))


def test_the_check_sees_a_broken_figure_and_a_console_error(browser, tmp_path):
    bad = tmp_path / "bad.html"
    bad.write_text("<!doctype html><body><img alt='broken' src='data:image/png;base64,AAAA'></body>")
    with pytest.raises(AssertionError, match="broken"):
        check_page(browser, bad, min_images=1)
    noisy = tmp_path / "noisy.html"
    noisy.write_text("<!doctype html><body><script>console.error('boom')</script></body>")
    with pytest.raises(AssertionError, match="boom"):
        check_page(browser, noisy, min_images=0)
