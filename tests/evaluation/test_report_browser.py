"""reports/index.html in headless Chromium: every inlined figure decodes, and the page renders
(screenshot not blank, our plot colour on it). Skips when no Chromium is installed
(Debian: `apt-get install -y chromium`)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.fixtures.evaluate import build_fixture


def chromium_binary() -> str | None:
    """$CHROMIUM, else the first of the usual Chromium/Chrome names on PATH."""
    env = os.environ.get("CHROMIUM")
    if env:
        return env if shutil.which(env) else None
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


CHROMIUM = chromium_binary()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium binary found on PATH (Debian: apt-get install -y chromium; or set $CHROMIUM)"
)


def headless(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    # --no-sandbox: CI containers run as root, where Chromium's sandbox refuses to start.
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--hide-scrollbars",
        "--no-first-run",
        "--allow-file-access-from-files",
        f"--user-data-dir={cwd / 'profile'}",
        "--virtual-time-budget=10000",
        *args,
    ]
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dirs = build_fixture(tmp_path_factory.mktemp("report"))
    return dirs["reports"] / "index.html"


def test_every_figure_decodes(page):
    dom = headless("--dump-dom", page.as_uri(), cwd=page.parent).stdout
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    attrs = dict(re.findall(r'(data-[a-z-]+)="([^"]*)"', body.group(1)))
    assert attrs.get("data-images") == "8", attrs  # the onload check ran and saw all figures
    assert attrs.get("data-broken-images") == "0", attrs
    assert "Detection" in dom and "Location bias" in dom and "Simulated reach" in dom


def test_screenshot_renders(page):
    shot = page.parent / "screenshot.png"
    headless(f"--screenshot={shot}", "--window-size=1280,3000", page.as_uri(), cwd=page.parent)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (3000, 1280)
    assert img.std() > 20  # not a blank page
    # the report's blue (#2b6cb0, BGR 176,108,43) of our bars/curves is on screen: figures drew
    blue = np.all(np.abs(img.astype(int) - [176, 108, 43]) < 12, axis=2)
    assert blue.sum() > 500
