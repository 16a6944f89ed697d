"""A headless Chromium driven by Selenium, for the tests of the browser viewer (10_export/viewer).

Debian's chromium and chromium-driver (the same version, so the driver fits the browser) are
installed with apt-get where they are missing (root only, as the Slurm test's packages are);
WebGL2 runs on SwiftShader, Chromium's software GL, so no GPU is needed. `start_browser()`
raises `BrowserUnavailable` with the reason whenever the browser cannot be had; tests turn it
into a skip.
"""

from __future__ import annotations

import base64
import shutil
import time
from typing import Any

import cv2
import numpy as np

from debian_packages import PackagesUnavailable, install_missing

PACKAGES = ("chromium", "chromium-driver")
PROGRAMS = ("chromium", "chromedriver")
INSTALL_TIMEOUT_S = 420
SCRIPT_TIMEOUT_S = 120  # one script call (software GL renders large canvases slowly)
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",  # root in a container has no user namespaces for Chromium's sandbox
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",  # WebGL on the software rasterizer, without a GPU
    "--window-size=1000,800",
)


class BrowserUnavailable(RuntimeError):
    """No headless Chromium can be driven here; the message says why (a skip reason)."""


def _missing_programs() -> list[str]:
    return [name for name in PROGRAMS if shutil.which(name) is None]


def start_browser():
    """A Selenium ``webdriver.Chrome`` on Debian's headless Chromium (the caller quits it)."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError as exc:
        raise BrowserUnavailable(f"selenium is not installed ({exc}): install requirements.txt") from None
    try:
        install_missing(PACKAGES, _missing_programs, INSTALL_TIMEOUT_S)
    except PackagesUnavailable as why:
        raise BrowserUnavailable(f"Chromium {why}") from None
    options = Options()
    options.binary_location = shutil.which("chromium")
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    try:
        driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    except Exception as exc:  # selenium wraps every start failure in its own exception types
        raise BrowserUnavailable(f"Chromium did not start: {exc}") from None
    driver.set_script_timeout(SCRIPT_TIMEOUT_S)
    return driver


def wait_for(driver, script: str, timeout: float = 60.0, poll: float = 0.1) -> Any:
    """Run ``script`` (a JavaScript expression body: ``return …``) until it returns a truthy
    value; that value, or TimeoutError."""
    deadline = time.monotonic() + timeout
    while True:
        value = driver.execute_script(script)
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{script!r} stayed falsy for {timeout:.0f} s")
        time.sleep(poll)


def canvas_pixels(driver, element_id: str = "view") -> np.ndarray:
    """uint8 RGB [H, W, 3] of a canvas, at its own resolution (not the screen's)."""
    url = driver.execute_script(f"return document.getElementById({element_id!r}).toDataURL('image/png')")
    data = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8)
    return cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1].copy()
