"""The live dashboard in a real browser: `ducf up --dashboard` with four intersections, opened in headless
Chromium through Playwright.

Chromium is Debian's package (`apt-get install chromium`, which `.ci/run` does); Playwright drives it through
`executable_path`, since its own browser download needs the internet. Without Chromium or Playwright the
test skips and says why, unless DUCF_REQUIRE_CHROMIUM=1 (CI), where it fails instead.
``DUCF_SAVE_SCREENSHOT=docs/figures/dashboard.png`` also writes the screenshot the README shows.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from common.zenoh_session import free_tcp_port
from tests.integration.harness import FAST, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")
ROOT = Path(__file__).resolve().parents[2]
INTERSECTIONS = "A=300,B=900,C=1500,D=2100"


def chromium() -> str:
    """The Chromium executable, or a skip (a failure with DUCF_REQUIRE_CHROMIUM=1) naming what is missing."""
    problem = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        problem = "playwright is not installed (pip install -e '.[dashboard]')"
    path = os.environ.get("DUCF_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if problem is None and path is None:
        problem = "no Chromium on PATH (apt-get install chromium, or set DUCF_CHROMIUM)"
    if problem is not None:
        if os.environ.get("DUCF_REQUIRE_CHROMIUM") == "1":
            pytest.fail(f"DUCF_REQUIRE_CHROMIUM=1 but {problem}")
        pytest.skip(problem)
    return path


def state(port: int) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=2) as reply:
            return json.load(reply)
    except (OSError, ValueError):
        return None


@pytest.fixture
def live_run(tmp_path):
    """A `ducf up --dashboard` with more rounds than the test waits for; stopped (SIGTERM) at the end."""
    port = free_tcp_port()
    sets = [*FAST, "learning.discard_factor=0.3"]
    argv = [sys.executable, "-m", "deploy.cli", "up", "--intersections", INTERSECTIONS, "--rounds", "500", "--out", str(tmp_path / "run"),
            "--evaluate-seconds", "0", "--dashboard", "--dashboard-port", str(port), *[a for s in sets for a in ("--set", s)]]
    log = open(tmp_path / "up.log", "wb")
    process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        yield port, process, tmp_path
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(60)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        log.close()


def test_the_dashboard_shows_four_intersections_rounds_and_losses_in_a_real_browser(live_run):
    executable = chromium()
    port, process, tmp_path = live_run
    from playwright.sync_api import sync_playwright

    def ready() -> bool:
        assert process.poll() is None, (tmp_path / "up.log").read_text()[-3000:]
        s = state(port)
        return bool(s) and len(s["intersections"]) == 4 and all(v["snapshot"] for v in s["intersections"].values()) \
            and bool(s["federation"]["losses"])

    wait_for(ready, 240, "four intersections' snapshots and a first update on /api/state", poll_s=1.0)
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1400, "height": 1080})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"http://127.0.0.1:{port}/")
        page.wait_for_function("Object.values(window.ducfView.intersections).filter(v => v.frames > 0).length === 4", timeout=30_000)
        assert page.locator("canvas[data-intersection]").count() == 4
        first = page.evaluate("JSON.parse(JSON.stringify(window.ducfView))")
        first_round = int(page.inner_text("#round"))
        first_points = int(page.get_attribute("#loss-chart", "data-points"))
        first_pixels = page.evaluate("[...document.querySelectorAll('canvas[data-intersection]')].map(c => c.toDataURL())")
        # vehicles move: some vehicle seen in both frames has advanced towards the centre (positions decrease)
        def moved() -> bool:
            now = page.evaluate("window.ducfView.intersections")
            for x, view in now.items():
                before = dict(map(tuple, first["intersections"][x].get("positions") or []))
                if any(vid in before and pos < before[vid] - 0.5 for vid, pos in view.get("positions") or []):
                    return True
            return False

        wait_for(moved, 30, "a vehicle drawn at two positions")
        wait_for(lambda: int(page.inner_text("#round")) > first_round, 90, "the round counter to advance", poll_s=0.5)
        wait_for(lambda: int(page.get_attribute("#loss-chart", "data-points")) > first_points, 90, "the loss chart to gain points",
                 poll_s=0.5)
        later_pixels = page.evaluate("[...document.querySelectorAll('canvas[data-intersection]')].map(c => c.toDataURL())")
        assert any(a != b for a, b in zip(first_pixels, later_pixels)), "no intersection canvas changed between frames"
        view = page.evaluate("window.ducfView")
        assert sum(v.get("vehicles", 0) for v in view["intersections"].values()) > 0
        assert page.locator("#node-table tbody tr").count() >= 9  # aggregator, 4 trainers, 4 vehicles
        assert page.locator("#trainers .chip").count() == 4
        assert "VI->ET" in page.inner_text("#links")
        shot = tmp_path / "dashboard.png"
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    assert shot.stat().st_size > 10_000
    if os.environ.get("DUCF_SAVE_SCREENSHOT"):
        shutil.copyfile(shot, ROOT / os.environ["DUCF_SAVE_SCREENSHOT"])
    assert errors == [], errors
    # the vehicles published snapshots only because the dashboard watched: its feed decoded them all
    final = state(port)
    assert final["snapshots"] > 0 and final["traffic"]["refusals"]["dashboard"] == {}
    assert process.poll() is None  # the federation ran on while being watched
    assert f"dashboard: http://127.0.0.1:{port}/" in (tmp_path / "up.log").read_text()  # `ducf up --dashboard` says where
