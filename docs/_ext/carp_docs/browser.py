"""A built site served on 127.0.0.1 and headless Chromium driven by selenium.

Shared by the browser tests and ``docs/screenshots.py``. The site is served over HTTP (a
``http.server`` on a free port), not opened as ``file://``: Sphinx's search loads its
index with a script tag, and pages must behave as they will on a web server.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import os
import shutil
import tempfile
import threading
from pathlib import Path

__all__ = ["serve", "chromium", "find_chromium", "CHROMIUM_NAMES", "DRIVER_NAMES"]

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
DRIVER_NAMES = ("chromedriver", "chromium-driver")


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # no request log on stderr
        pass


@contextlib.contextmanager
def serve(site: Path):
    """Serve the folder ``site`` on ``http://127.0.0.1:<free port>/``; yield the base URL."""
    handler = functools.partial(_QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def find_chromium() -> tuple[str | None, str | None, str]:
    """``(browser, driver, why)``: the paths of a Chromium and its chromedriver, or None
    and why not (selenium missing, no browser, no driver)."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return None, None, "selenium is not installed (pip install the 'docs' extra)"
    browser = next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)
    driver = next((p for p in map(shutil.which, DRIVER_NAMES) if p), None)
    if browser is None:
        return None, None, ("no Chromium on PATH (Debian: apt-get install chromium "
                            "chromium-driver)")
    if driver is None:
        return browser, None, "no chromedriver on PATH (Debian: apt-get install chromium-driver)"
    return browser, driver, ""


@contextlib.contextmanager
def chromium(width: int = 1280, height: int = 900):
    """A headless Chromium (selenium WebDriver) that records the browser console. Its
    temporary files (the profile, the single-instance socket's folder, which Chromium
    leaves behind) go into a folder of their own, removed when it quits."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    browser, driver, why = find_chromium()
    if driver is None:
        raise RuntimeError(why)
    options = webdriver.ChromeOptions()
    options.binary_location = browser
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}", "--disable-extensions",
                "--no-first-run", "--disable-background-networking"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    with tempfile.TemporaryDirectory(prefix="carp-chromium-",
                                     ignore_cleanup_errors=True) as scratch:
        service = Service(executable_path=driver, env={**os.environ, "TMPDIR": scratch})
        web = webdriver.Chrome(service=service, options=options)
        try:
            yield web
        finally:
            web.quit()
