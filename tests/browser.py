"""Headless Chromium for the tests (Debian's chromium and chromium-driver, driven by selenium):
started as this machine runs it (no sandbox as root, no GPU, no background networking, an
empty profile in a temporary folder). A test that finds either missing skips, naming it."""
from __future__ import annotations

import shutil
import tempfile
from contextlib import contextmanager

import pytest

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1400,1500", "--hide-scrollbars")


def need_chromium() -> None:
    for path, pkg in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if shutil.which(path) is None:
            pytest.skip(f"{path} not installed (apt-get install -y {pkg})")
    pytest.importorskip("selenium", reason="selenium not installed (pip install -e '.[test]')")


@contextmanager
def chromium():
    """A selenium WebDriver on headless Chromium; quit and its profile removed on exit."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    need_chromium()
    profile = tempfile.mkdtemp(prefix="tcu-hil-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in (*FLAGS, f"--user-data-dir={profile}"):
        opts.add_argument(f)
    driver = webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
