"""Headless Chromium for the report tests: find it, dump a page's DOM after its scripts ran, take screenshots.

``make test`` installs the Debian package ``chromium`` when it is missing and it runs as root; where no
Chromium can be found (``$HBVPR_CHROMIUM``, then ``chromium``, ``chromium-browser``, ``google-chrome`` on
the PATH) the browser tests skip, saying so.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import pytest

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def chromium() -> str:
    """Return the Chromium executable, or skip the test with the reason."""
    given = os.environ.get("HBVPR_CHROMIUM")
    if given:
        return given
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("headless Chromium not found (apt-get install chromium; make test installs it when run as root; "
                "or set HBVPR_CHROMIUM)")


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory(prefix="hbvpr-chromium-") as profile:
        cmd = [chromium(), "--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars", "--mute-audio",
               "--no-first-run", f"--user-data-dir={profile}", *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)


def dump_dom(index: Path, fragment: str = "all", size=(1280, 1000), timeout: float = 180) -> str:
    """Return the DOM of ``file://index#fragment`` after its load event (scripts run, images loaded)."""
    url = Path(index).resolve().as_uri() + (f"#{fragment}" if fragment else "")
    proc = _run([f"--window-size={size[0]},{size[1]}", "--dump-dom", url], timeout)
    assert proc.returncode == 0 and "<body" in proc.stdout, proc.stderr[-2000:]
    return proc.stdout


def screenshot(index: Path, png: Path, size=(1280, 1400), fragment: str = "", timeout: float = 180) -> Path:
    """Write a screenshot of the page's first ``size`` pixels to ``png``."""
    url = Path(index).resolve().as_uri() + (f"#{fragment}" if fragment else "")
    proc = _run([f"--window-size={size[0]},{size[1]}", f"--screenshot={png}", url], timeout)
    assert proc.returncode == 0 and png.is_file(), proc.stderr[-2000:]
    return png


class Page(HTMLParser):
    """The parts of a dumped DOM the tests read: <body> attributes, rows (tr with a class), img sources."""

    def __init__(self, dom: str):
        super().__init__()
        self.body: dict = {}
        self.rows: list[dict] = []
        self.images: list[str] = []
        self.tags: list[tuple[str, dict]] = []
        self.feed(dom)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if tag == "body":
            self.body = a
        elif tag == "tr" and a.get("class"):
            self.rows.append(a)
        elif tag == "img":
            self.images.append(a.get("src", ""))

    def of_class(self, cls: str) -> list[dict]:
        """Return the attributes of the rows of class ``cls``."""
        return [r for r in self.rows if r.get("class") == cls]


def run_cli(*args) -> subprocess.CompletedProcess:
    """Run ``python -m hbvpr.cli ARGS``; return the completed process (AssertionError with stderr on failure)."""
    proc = subprocess.run([sys.executable, "-m", "hbvpr.cli", *map(str, args)], capture_output=True, text=True,
                          env=dict(os.environ), timeout=900, check=False)
    assert proc.returncode == 0, f"hbvpr {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}"
    return proc
