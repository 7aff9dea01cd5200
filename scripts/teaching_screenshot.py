"""Take docs/figures/teaching-station.png: a real teaching station, mid-demo, in headless chromium.

It starts a short ``early train --demonstrator human`` run, opens the station's page,
waits for the agent's first request, drives part of the way along the oracle's path with
the arrow keys (as a person would) and takes the picture while the episode runs::

    EARLY_TORCH_THREADS=1 .venv/bin/python scripts/teaching_screenshot.py
"""

from __future__ import annotations

import math
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
from playwright.sync_api import Page, sync_playwright

from early.envs import load_task
from early.oracle import RRTStarOracle
from services.bus import free_port

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "figures" / "teaching-station.png"


def page_up(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError):
        return False


def main() -> None:
    token = secrets.token_urlsafe(16)
    port = free_port()
    run_dir = Path(tempfile.mkdtemp(prefix="teaching-shot-")) / "run"
    env = {**os.environ, "EARLY_TEACHING_TOKEN": token, "EARLY_TORCH_THREADS": "1"}
    command = [sys.executable, "-m", "services", "train", "--task", "nav-1", "--steps", "200000"]
    command += ["--eval-every", "100000", "--eval-episodes", "20", "--demo-budget", "6"]
    command += ["--actors", "1", "--demonstrator", "human", "--teach-port", str(port)]
    command += ["--run-dir", str(run_dir)]
    train = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/?token={token}"
    try:
        deadline = time.monotonic() + 180
        while not page_up(url):
            if time.monotonic() > deadline or train.poll() is not None:
                raise SystemExit("the station did not come up")
            time.sleep(0.5)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True)
            page = browser.new_page(viewport={"width": 1140, "height": 1010}, device_scale_factor=1)
            page.goto(url)
            page.wait_for_function(
                "() => view.state && view.state.query_id && view.state.phase === 'ready'"
                " && view.history && view.history.starts.length > 10",
                timeout=180_000,
                polling=200,
            )
            feature = page.evaluate("view.state.feature")
            path = RRTStarOracle(load_task("nav-1")).demonstrate(np.asarray(feature, np.float32))
            waypoints = path.observations[:, :2].astype(np.float64)
            drive_part_way(page, waypoints, fraction=0.55)
            page.screenshot(path=str(OUT))
            browser.close()
        print(f"wrote {OUT}")
    finally:
        train.send_signal(signal.SIGINT)
        train.wait(timeout=60)


def drive_part_way(page: Page, waypoints: np.ndarray, fraction: float) -> None:
    """Follow ``waypoints`` with the arrow keys until ``fraction`` of them are behind."""
    down: set[str] = set()
    goal_index = int(len(waypoints) * fraction)
    index = 0
    while index < goal_index:
        here = np.asarray(page.evaluate("view.state.position"), np.float64)
        index = max(index, int(np.argmin(np.linalg.norm(waypoints - here, axis=1))))
        ahead = [
            i for i in range(index, len(waypoints)) if np.linalg.norm(waypoints[i] - here) > 0.8
        ]
        dx, dy = (waypoints[ahead[0]] if ahead else waypoints[-1]) - here
        norm = math.hypot(dx, dy) or 1.0
        want = {
            key
            for key, on in (
                ("ArrowRight", dx / norm > 0.38),
                ("ArrowLeft", dx / norm < -0.38),
                ("ArrowUp", dy / norm > 0.38),
                ("ArrowDown", dy / norm < -0.38),
            )
            if on
        }
        for key in down - want:
            page.keyboard.up(key)
        for key in want - down:
            page.keyboard.down(key)
        down = want
        time.sleep(0.03)
    for key in down:
        page.keyboard.up(key)
    time.sleep(0.3)  # a frame or two with the trail drawn


if __name__ == "__main__":
    main()
