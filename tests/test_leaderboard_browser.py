"""The leaderboard's index.html in a real browser (headless Chromium driven by Selenium): the table renders
with the expected rows, a click on a header sorts the column (and sets aria-sort), and a screenshot is taken.

Skipped, with the reason, when Selenium, chromium or chromedriver is missing (CI installs Debian's chromium
and chromium-driver). Selenium Manager is never used: the driver is /usr/bin/chromedriver (or
$VIOBENCH_CHROMEDRIVER). Set VIOBENCH_SCREENSHOT=path.png to keep the screenshot.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from viobench.leaderboard.demo import CONDITIONS, synthetic_records
from viobench.leaderboard.site import write_leaderboard
from viobench.store import ResultStore

MODELS = ("stereo-vo", "ukf-vio", "imu-only")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1500,1000")


def _binary(env: str, names: tuple[str, ...]) -> str | None:
    if os.environ.get(env):
        return os.environ[env]
    for n in names:
        p = shutil.which(n)
        if p:
            return p
    return None


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install selenium)")
    from selenium.webdriver.chrome.service import Service

    chrome = _binary("VIOBENCH_CHROMIUM", ("chromium", "chromium-browser"))
    drv = _binary("VIOBENCH_CHROMEDRIVER", ("chromedriver",))
    if not chrome or not drv:
        pytest.skip("chromium/chromedriver not found (apt-get install chromium chromium-driver); "
                    "the browser test runs in CI")
    opts = webdriver.ChromeOptions()
    for f in FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    opts.binary_location = chrome
    d = webdriver.Chrome(service=Service(drv), options=opts)
    d.set_page_load_timeout(30)
    yield d
    d.quit()


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lb-browser")
    recs = synthetic_records(MODELS, CONDITIONS, ("04", "07", "10"))
    with ResultStore(tmp / "store") as st:
        for r in recs:
            st.add(r)
    site = write_leaderboard([tmp / "store"], tmp / "out", plots=True)
    return site


def _models(d) -> list[str]:
    from selenium.webdriver.common.by import By

    return [r.get_attribute("data-model") for r in d.find_elements(By.CSS_SELECTOR, "table.leaderboard tbody tr")]


def _column(d, key: str) -> list[float]:
    from selenium.webdriver.common.by import By

    cells = d.find_elements(By.CSS_SELECTOR, f"table.leaderboard tbody td[data-key='{key}']")
    return [float(c.get_attribute("data-sort")) for c in cells]


def test_table_renders_sorts_and_screenshots(driver, page, tmp_path):
    from selenium.webdriver.common.by import By

    d = driver
    d.get(page.html.resolve().as_uri())
    assert d.title == "viobench leaderboard"
    assert _models(d) == ["stereo-vo", "ukf-vio", "imu-only"]  # ranked by the mean over corruptions
    rows = d.find_elements(By.CSS_SELECTOR, "table.leaderboard tbody tr")
    assert all(r.is_displayed() for r in rows)
    head = d.find_element(By.CSS_SELECTOR, "table.leaderboard th[data-key='ms']")
    assert head.get_attribute("aria-sort") == "none"
    head.find_element(By.TAG_NAME, "button").click()
    assert head.get_attribute("aria-sort") == "ascending"
    ms = _column(d, "ms")
    assert ms == sorted(ms) and _models(d) == ["stereo-vo", "ukf-vio", "imu-only"]
    head.find_element(By.TAG_NAME, "button").click()
    assert head.get_attribute("aria-sort") == "descending"
    assert _column(d, "ms") == sorted(ms, reverse=True) and _models(d) == ["imu-only", "ukf-vio", "stereo-vo"]
    # a text column, and only one header sorted at a time
    model_head = d.find_element(By.CSS_SELECTOR, "table.leaderboard th[data-key='model']")
    model_head.find_element(By.TAG_NAME, "button").click()
    assert _models(d) == sorted(MODELS) and head.get_attribute("aria-sort") == "none"
    # the displayed text equals the stored mean (the HTML was generated from the records)
    txt = d.find_element(By.CSS_SELECTOR, "table.leaderboard tr[data-model='stereo-vo'] td[data-key='mce']").text
    assert txt == "100.0\n[100.0, 100.0]"  # the mean, and its interval below it
    # the reference section: present, labelled, not sortable
    ref = d.find_element(By.ID, "reference")
    assert "reported on real KITTI, not re-run" in ref.text
    assert not ref.find_elements(By.TAG_NAME, "button")
    imgs = d.find_elements(By.CSS_SELECTOR, "figure img")
    assert imgs and all(d.execute_script("return arguments[0].naturalWidth", i) > 100 for i in imgs)
    shot = Path(os.environ.get("VIOBENCH_SCREENSHOT") or tmp_path / "leaderboard.png")
    assert d.save_screenshot(str(shot)) and shot.stat().st_size > 10_000


def _row_texts(d) -> dict[str, tuple[str, ...]]:
    from selenium.webdriver.common.by import By

    out = {}
    for row in d.find_elements(By.CSS_SELECTOR, "table.leaderboard tbody tr"):
        out[row.get_attribute("data-model")] = tuple(c.text for c in row.find_elements(By.CSS_SELECTOR, "td"))
    return out


def test_the_default_view_fits_1366_px_and_sorting_keeps_intervals(driver, page):
    from selenium.webdriver.common.by import By

    d = driver
    d.set_window_size(1366, 900)
    try:
        d.get(page.html.resolve().as_uri())
        width = d.execute_script("return document.documentElement.clientWidth")
        assert d.execute_script("return document.documentElement.scrollWidth") <= width  # no page scrolling
        box = d.find_element(By.CSS_SELECTOR, "section.board .scroll")
        assert d.execute_script("return arguments[0].scrollWidth <= arguments[0].clientWidth", box)  # nor the table's
        before = _row_texts(d)
        assert any("[" in t for texts in before.values() for t in texts)  # intervals are shown
        for key in ("mce", "clean_ate", "model"):
            d.find_element(By.CSS_SELECTOR, f"table.leaderboard th[data-key='{key}'] button").click()
            assert _row_texts(d) == before  # each value moved with its interval and its row
        toggle = d.find_element(By.CSS_SELECTOR, "button.columns")
        hidden = d.find_elements(By.CSS_SELECTOR, "table.leaderboard thead th.x")
        assert hidden and not any(h.is_displayed() for h in hidden)
        toggle.click()
        assert toggle.get_attribute("aria-pressed") == "true" and all(h.is_displayed() for h in hidden)
        assert d.execute_script("return document.documentElement.scrollWidth") <= width  # the table scrolls inside
        toggle.click()
        assert not any(h.is_displayed() for h in hidden)
    finally:
        d.set_window_size(1500, 1000)
