"""Write docs/images/leaderboard.png: the leaderboard built from leaderboard/entries/, in headless Chromium at
1366 x 1300, default view, so that the picture is the published entries and cannot go stale unnoticed.

Run from the repository root: `python scripts/leaderboard_screenshot.py [--out docs/images/leaderboard.png]`.
Needs selenium and Debian's chromium and chromium-driver (`/usr/bin/chromedriver`; Selenium Manager is never
used, nothing is downloaded).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "leaderboard.png"))
    ap.add_argument("--width", type=int, default=1366)
    ap.add_argument("--height", type=int, default=1300)
    args = ap.parse_args()

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from viobench.leaderboard.site import write_leaderboard

    chrome = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not chrome or not driver:
        raise SystemExit("needs chromium and chromedriver (apt-get install chromium chromium-driver)")
    with tempfile.TemporaryDirectory() as tmp:
        site = write_leaderboard([ROOT / "leaderboard" / "entries"], Path(tmp) / "site", plots=True)
        opts = webdriver.ChromeOptions()
        for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                     f"--window-size={args.width},{args.height}", f"--user-data-dir={tmp}/profile"):
            opts.add_argument(flag)
        opts.binary_location = chrome
        d = webdriver.Chrome(service=Service(driver), options=opts)
        try:
            d.get(site.html.resolve().as_uri())
            d.save_screenshot(args.out)
        finally:
            d.quit()
    print(f"wrote {args.out} ({args.width}x{args.height}) from the {site.n_records} records of leaderboard/entries")


if __name__ == "__main__":
    main()
