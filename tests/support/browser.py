"""The distribution's headless Chromium, driven by Selenium: skipped with the reason on a user's machine
without it, failed under CI (.ci/run installs chromium and chromium-driver)."""

from __future__ import annotations

import os
import shutil
from typing import Any

import pytest

PHONE_AGENT = ("Mozilla/5.0 (Linux; Android 14; Pixel 8) AppleWebKit/537.36 (KHTML, like Gecko) "
               "Chrome/131.0.0.0 Mobile Safari/537.36")


def chromium(width: int, height: int, webgl: bool = False, args: tuple[str, ...] = ()) -> Any:
    """A headless Chromium window; `webgl`: software WebGL, which Rerun's web viewer needs to render; `args`:
    Chromium's own switches besides."""
    browser, driver = shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")
    if not (browser and driver):
        if os.environ.get("CI"):
            pytest.fail("CI runs the browser tests: chromium and chromium-driver are missing (.ci/run installs them)")
        pytest.skip("needs the distribution's chromium and chromium-driver (apt install chromium chromium-driver)")
    from selenium import webdriver

    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    gl = ("--enable-unsafe-swiftshader", "--use-angle=swiftshader") if webgl else ("--disable-gpu",)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={width},{height}", *gl,
                *args):
        opts.add_argument(arg)
    drv = webdriver.Chrome(service=webdriver.ChromeService(driver), options=opts)
    drv.set_page_load_timeout(60)
    # a window is at least 500 px wide: a phone's screen is emulated as Chromium's device mode does, with a
    # phone's user agent (a page must not turn a phone away)
    phone = width < 600
    drv.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {"width": width, "height": height,
                                                               "deviceScaleFactor": 1, "mobile": phone})
    if phone:
        drv.execute_cdp_cmd("Emulation.setUserAgentOverride", {"userAgent": PHONE_AGENT})
    return drv
