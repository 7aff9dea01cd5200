"""The human teaching station, with real parts only: zenoh on loopback, processes, chromium.

Three layers. The session and the broker's return and mixed-run rules are checked as
plain objects. A lone station process (``early oracle --kind human``) on a hub opened
here, with a run key, shows its token guard, its websocket checks, the request it gives
back (sealed) when its page goes and that it draws only the broker's history sealed with
the run's key. Then one short ``early train --demonstrator human`` run serves the rest in a
real headless chromium (Debian's, through Playwright): a person's key presses (planned
from the oracle's path) make a stored demo with its human seconds, a crash is retried,
an injected gamepad drives, a tab closed mid-demo is re-sent and stored once, and the
NASA-TLX form ends up in ``task_load.csv``::

    EARLY_TORCH_THREADS=1 .venv/bin/python -m pytest tests/test_teaching_station.py -q
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from prometheus_client import CollectorRegistry
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect as ws_connect

from early.config import TrainConfig
from early.demo_store import DemoStore
from early.envs import load_task
from early.envs.dynamics import outside_map, segments_touch
from early.oracle import RRTStarOracle
from services.bus import (
    BusConfig,
    Keys,
    RejectCounter,
    free_port,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
    watch_alive,
)
from services.launcher import EmbeddedOptions, plan_services
from services.messages import BrokerStatus, DemoRequest, DemoReturn
from services.query_broker.dispatcher import Dispatcher
from services.roles import PERSON, PLANNER
from services.seal import RUN_KEY_ENV, Seal
from services.teaching.server import masked
from services.teaching.session import Phase, TeachingSession
from support import scrape, wait_for

playwright_api = pytest.importorskip("playwright.sync_api")

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
TOKEN = "test-token-0123456789abcdef"
RUN_KEY = "test-run-key-0123456789abcdef"  # the lone station's: the test seals as its run
TASK = load_task("nav-1")
WALLS = TASK.wall_array
FEATURE = np.array([3.0, 4.0, 10.0, 16.0], np.float32)


def environment() -> dict[str, str]:
    # The expert-level cache is the user's own (~/.cache/early): a rerun starts sooner.
    return {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        "EARLY_TORCH_THREADS": "1",
        "EARLY_TEACHING_TOKEN": TOKEN,
    }


def http_status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=5) as response:
            return response.status
    except urllib.error.HTTPError as err:
        return err.code
    except OSError:
        return 0


# --------------------------------------------------------------------------- plain objects


def test_a_session_counts_retries_and_times_the_person_from_the_request():
    now = [100.0]
    session = TeachingSession(TASK, guided=True, clock=lambda: now[0])
    session.offer("q0001", FEATURE, attempt=1)
    assert session.phase == Phase.READY and session.tick() is None  # no input: not started
    session.set_input(0.0, -1.0)  # down into the border at y = 0
    outcomes = [session.tick() for _ in range(6)]
    assert "collided" in outcomes and session.phase == Phase.FAILED and session.retries == 1
    assert session.retry() and session.phase == Phase.READY
    np.testing.assert_array_equal(session.view()["position"], FEATURE[:2])
    session.set_input(0.0, 1.0)  # up the free column x = 3, then across to the goal
    while session.phase == Phase.DRIVING and session.state[1] < 15.5:
        session.tick()
    now[0] = 112.5
    session.set_input(1.0, 0.0)
    while session.phase == Phase.DRIVING:
        session.tick()
    assert session.phase == Phase.ACCEPTED and session.outcome == "reached"
    trajectory, meta = session.demo()
    assert trajectory.success and meta["human_retries"] == 1
    assert meta["human_seconds"] == pytest.approx(12.5)  # from the request, retries included
    np.testing.assert_array_equal(trajectory.observations[0], FEATURE)


def test_unguided_mode_starts_where_the_person_clicks_and_refuses_a_wall():
    session = TeachingSession(TASK, guided=False)
    session.offer("u0000", FEATURE, attempt=1)
    assert session.phase == Phase.CHOOSING
    assert "wall" in (session.choose_start(8.0, 10.0) or "")
    assert session.choose_start(18.0, 2.0) is None and session.phase == Phase.READY
    session.set_input(0.0, 1.0)
    session.tick()
    trajectory = session.view()["trail"]
    assert trajectory[0] == [18.0, 2.0]


def test_a_returned_request_is_resent_at_once_and_a_stale_return_changes_nothing():
    d = Dispatcher(budget=3, request_timeout=30.0, human_timeout=600.0)
    d.on_worker_up("station-0", 0.0, PERSON)
    [first] = d.on_query("q0001", FEATURE, 1.0)
    assert first.timeout == 600.0  # people get the long timeout
    assert d.on_return("q0001", "rrt-0", 2.0) == []  # not the holder: stale
    [again] = d.on_return("q0001", "station-0", 3.0)
    assert (again.query_id, again.attempt, again.reason) == ("q0001", 2, "returned")
    assert d.on_ack("q0001", True, 4.0).outcome == "answered"
    assert d.on_return("q0001", "station-0", 5.0) == []  # answered: nothing to resend
    assert len(d.answered) == 1 and not d.pending


def test_a_mixed_run_waits_for_a_person_then_falls_back_to_the_oracle():
    d = Dispatcher(budget=3, request_timeout=30.0, human_timeout=60.0, fallback_after=60.0)
    d.on_worker_up("rrt-0", 0.0, PLANNER)
    assert d.on_query("q0001", FEATURE, 0.0) == []  # nobody at the station yet
    assert d.on_tick(59.0) == []
    [send] = d.on_tick(60.0)
    assert send.worker_id == "rrt-0"
    d.on_worker_up("alice", 61.0, PERSON)  # a person, whatever the id says
    [send] = d.on_query("q0002", FEATURE, 62.0)
    assert send.worker_id == "alice"


@pytest.mark.parametrize(
    ("demonstrator", "stations", "planners", "fallback"),
    [("rrt", 0, 2, False), ("human", 1, 0, False), ("mixed", 1, 2, True)],
)
def test_the_launcher_starts_a_station_the_oracle_or_both(
    tmp_path: Path, demonstrator: str, stations: int, planners: int, fallback: bool
):
    options = EmbeddedOptions(demonstrator=demonstrator, oracle_workers=2, teach_port=8765)
    plan = plan_services(tmp_path / "c.json", tmp_path, "r", ["tcp/127.0.0.1:1"], options)
    kinds = [s.command[s.command.index("--kind") + 1] for s in plan if "--kind" in s.command]
    assert kinds.count("human") == stations and kinds.count("rrt") == planners
    [broker] = [s for s in plan if s.name == "broker"]
    assert ("--fallback-after" in broker.command) == fallback
    assert ("--human-timeout" in broker.command) == (stations > 0)
    for service in plan:
        assert not any("token" in arg.lower() for arg in service.command)  # never in argv


# --------------------------------------------------------------------------- a lone station


@dataclass
class Station:
    url: str
    port: int
    metrics_port: int
    hub: zenoh.Session
    keys: Keys
    log: Path
    seal: Seal

    def ws_url(self, token: str | None = TOKEN) -> str:
        query = "" if token is None else f"?token={token}"
        return f"ws://127.0.0.1:{self.port}/ws{query}"

    def metric(self, name: str, **labels: str) -> float:
        """The sum of ``name``'s samples whose labels include ``labels``."""
        samples = scrape(self.metrics_port).items()
        return sum(
            (v for (n, has), v in samples if n == name and set(labels.items()) <= set(has)), 0.0
        )


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Station]:
    tmp = tmp_path_factory.mktemp("station")
    endpoint = loopback_endpoint()
    hub = open_session(BusConfig.hub(endpoint))
    keys = Keys("teach-test")
    config = tmp / "config.json"
    config.write_text(json.dumps(TrainConfig(task="nav-1").to_dict()))
    port, metrics_port = free_port(), free_port()
    log = tmp / "station.log"
    with log.open("wb") as out:
        command = [sys.executable, "-m", "services.oracle", "--kind", "human"]
        command += ["--run", keys.run, "--config", str(config), "--connect", endpoint]
        command += ["--worker-id", "human-t", "--port", str(port)]
        command += ["--metrics-port", str(metrics_port), "--grace", "0", "--mode", "unguided"]
        proc = subprocess.Popen(
            command,
            cwd=ROOT,
            stdout=out,
            stderr=out,
            env={**environment(), RUN_KEY_ENV: RUN_KEY},
        )
    url = f"http://127.0.0.1:{port}/?token={TOKEN}"
    try:
        wait_for("the station's page", lambda: http_status(url) == 200, 90, log=log)
        yield Station(url, port, metrics_port, hub, keys, log, Seal(RUN_KEY.encode()))
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        hub.close()
    assert code == 0, log.read_text()[-3000:]
    printed = log.read_text()
    assert TOKEN not in printed and f"?token={masked(TOKEN)}" in printed  # a log: masked


def test_a_wrong_or_missing_token_gets_403_and_nothing_else(station: Station):
    base = f"http://127.0.0.1:{station.port}"
    for path in ("/", "/static/station.js", "/static/station.css", "/docs", "/ws"):
        for query in ("", "?token=wrong", f"?token={TOKEN[:-1]}"):
            assert http_status(base + path + query) == 403, path + query
    with urllib.request.urlopen(station.url, timeout=5) as response:
        page = response.read().decode()
        assert response.headers["Cache-Control"] == "no-store"
        assert response.headers["Referrer-Policy"] == "no-referrer"
    for testid in ("map", "request", "demos", "status"):
        assert f'data-testid="{testid}"' in page
    for token in (None, "wrong"):
        with pytest.raises(InvalidStatus) as refused:
            ws_connect(station.ws_url(token), open_timeout=10)
        assert refused.value.response.status_code == 403
    assert station.metric("early_teaching_forbidden_total", what="websocket") >= 2


def test_malformed_websocket_messages_get_an_error_and_are_ignored(station: Station):
    with ws_connect(station.ws_url(), open_timeout=10) as ws:
        hello = json.loads(ws.recv(timeout=10))
        assert hello["type"] == "hello" and hello["task"]["walls"]
        bad = [
            "not json",
            "[1, 2]",
            '{"type": "fly"}',
            '{"type": "input", "x": 0.5}',
            '{"type": "input", "x": "fast", "y": 0}',
            '{"type": "input", "x": 3, "y": 0}',
            '{"type": "input", "x": 0, "y": 0, "extra": 1}',
            '{"type": "tlx", "mental": 25}',
            "x" * 5000,
        ]
        for text in bad:
            ws.send(text)
        errors = []
        while len(errors) < len(bad):
            msg = json.loads(ws.recv(timeout=10))
            if msg["type"] == "error":
                errors.append(msg["error"])
        ws.send('{"type": "ping"}')  # still served
        while json.loads(ws.recv(timeout=10))["type"] != "pong":
            pass
    rejected = station.metric("early_rejected_messages_total", service="teaching", kind="websocket")
    assert rejected >= len(bad)


def test_a_second_tab_takes_the_station_over(station: Station):
    with ws_connect(station.ws_url(), open_timeout=10) as first:
        assert json.loads(first.recv(timeout=10))["type"] == "hello"
        with ws_connect(station.ws_url(), open_timeout=10) as second:
            assert json.loads(second.recv(timeout=10))["type"] == "hello"
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    first.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 4000
            second.send('{"type": "ping"}')  # the new tab is the one served
            while json.loads(second.recv(timeout=10))["type"] != "pong":
                pass


def request(query_id: str) -> DemoRequest:
    now = time.time()
    return DemoRequest(
        query_id=query_id,
        feature=FEATURE,
        attempt=1,
        issued_at=now,
        deadline=now + 600,
        env_step=0,
    )


def test_a_page_closed_mid_demo_gives_its_request_back(station: Station):
    keys, hub = station.keys, station.hub
    returns: list[DemoReturn] = []
    up = threading.Event()
    rejected = RejectCounter("test", registry=CollectorRegistry())
    sub = subscribe(hub, keys.demo_return, DemoReturn, returns.append, rejected, seal=station.seal)
    watcher = watch_alive(
        hub,
        keys,
        lambda _r, i, alive: up.set() if i == "human-t" and alive else None,
        "demonstrator",
    )
    requests = publisher(hub, keys.demo_request("human-t"), reliable=True, seal=station.seal)
    try:
        with ws_connect(station.ws_url(), open_timeout=10) as ws:
            assert up.wait(20)  # a person is there: the token is up
            assert requests.wait_matching(10)
            requests.send(request("q0042"))
            while True:
                msg = json.loads(ws.recv(timeout=10))
                if msg["type"] == "state" and msg["query_id"] == "q0042":
                    break
            ws.send('{"type": "start", "x": 3, "y": 4}')  # unguided: pick a start first
            ws.send('{"type": "input", "x": 0.1, "y": 0}')  # and drive, slowly
            while json.loads(ws.recv(timeout=10)).get("phase") != "driving":
                pass
            # The server steps at its own steady rate (10 a second), whatever the page does.
            first = time.monotonic()
            steps = []
            while time.monotonic() - first < 1.5:
                msg = json.loads(ws.recv(timeout=10))
                if msg["type"] == "state":
                    steps.append(msg["step"])
            assert 8 <= (steps[-1] - steps[0]) / 1.5 <= 12, steps
        wait_for("the request to come back", lambda: returns, 20, log=station.log)
        assert (returns[0].query_id, returns[0].worker_id) == ("q0042", "human-t")
        assert returns[0].reason == "page_closed" and len(returns) == 1
    finally:
        requests.close()
        watcher.undeclare()
        sub.undeclare()


def broker_status(budget: int) -> BrokerStatus:
    return BrokerStatus(
        history=FEATURE[None, :],
        uncertainties=np.ones(1, np.float32),
        threshold=-1.0,
        answered=0,
        pending=0,
        budget=budget,
        demonstrators=1,
    )


def test_the_page_draws_only_the_history_sealed_with_the_run_key(station: Station):
    key = station.keys.broker_status
    forged = [
        publisher(station.hub, key, reliable=True),
        publisher(station.hub, key, reliable=True, seal=Seal(b"another run's key")),
    ]
    genuine = publisher(station.hub, key, reliable=True, seal=station.seal)
    before = station.metric(
        "early_rejected_messages_total", kind="broker_status", reason="unsealed"
    )
    try:
        with ws_connect(station.ws_url(), open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "hello"
            assert all(out.wait_matching(10) for out in [*forged, genuine])
            for out in forged:
                out.send(broker_status(budget=99))
            wait_for(
                "both forged copies counted",
                lambda: (
                    station.metric(
                        "early_rejected_messages_total", kind="broker_status", reason="unsealed"
                    )
                    >= before + 2
                ),
                20,
                log=station.log,
            )
            genuine.send(broker_status(budget=7))
            while (msg := json.loads(ws.recv(timeout=10)))["type"] != "history":
                pass
            assert msg["budget"] == 7  # the first history drawn is the sealed one
    finally:
        for out in [*forged, genuine]:
            out.close()


def test_unguided_the_person_clicks_a_start_on_the_map(station: Station, browser: Any):
    key = station.keys.demo_request("human-t")
    requests = publisher(station.hub, key, reliable=True, seal=station.seal)
    page = browser.new_page(viewport={"width": 1180, "height": 900})
    try:
        page.goto(station.url)
        page.wait_for_function("() => typeof view !== 'undefined' && view.task !== null")
        assert requests.wait_matching(10)
        requests.send(request("u0007"))
        page.wait_for_function("() => view.state && view.state.phase === 'choosing'")
        box = page.get_by_test_id("map").bounding_box()
        pad, size = 28, 640  # station.js: MAP_PAD and the canvas's own pixels
        scale = (size - 2 * pad) / TASK.size[0]
        for x, y in ((8.0, 10.0), (3.0, 2.0)):  # a wall (refused), then free ground
            px, py = pad + x * scale, size - pad - y * scale
            page.mouse.click(
                box["x"] + px * box["width"] / size, box["y"] + py * box["height"] / size
            )
            time.sleep(0.3)
        page.wait_for_function("() => view.state.phase === 'ready'", timeout=10_000)
        start = page.evaluate("view.state.start")
        assert start == pytest.approx([3.0, 2.0], abs=0.05)
    finally:
        page.close()
        requests.close()


# --------------------------------------------------------------------------- a taught run


@dataclass
class TaughtRun:
    url: str
    run_dir: Path
    log: Path
    browser: Any

    def store(self) -> dict[str, Any]:
        path = self.run_dir / "demos.sqlite"
        if not path.is_file():
            return {}
        store = DemoStore(path)
        try:
            return {d.query_id: d for d in store.load()}
        finally:
            store.close()

    def open_page(self, init_script: str | None = None) -> Any:
        context = self.browser.new_context(viewport={"width": 1180, "height": 860})
        if init_script:
            context.add_init_script(init_script)
        page = context.new_page()
        page.goto(self.url)
        page.wait_for_function(
            "() => typeof view !== 'undefined' && view.task !== null", timeout=20_000
        )
        return page


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not Path(CHROMIUM).is_file():
        pytest.skip("Debian's chromium is not installed")
    with playwright_api.sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory, browser: Any) -> Iterator[TaughtRun]:
    tmp = tmp_path_factory.mktemp("taught")
    run_dir = tmp / "run"
    port = free_port()
    log = tmp / "train.log"
    command = [sys.executable, "-m", "services", "train", "--task", "nav-1"]
    command += ["--method", "early", "--steps", "200000", "--eval-every", "100000"]
    command += ["--eval-episodes", "20", "--demo-budget", "4", "--actors", "1"]
    command += ["--demonstrator", "human", "--teach-port", str(port), "--run-dir", str(run_dir)]
    # Five steps a second rather than ten: the test's closed loop has 200 ms to react to
    # each step on a loaded machine (the rate itself is the station's, tested either way).
    command += ["--teach-rate", "5"]
    with log.open("wb") as out:
        proc = subprocess.Popen(command, stdout=out, stderr=out, env=environment(), cwd=ROOT)
    url = f"http://127.0.0.1:{port}/?token={TOKEN}"
    try:
        wait_for("the station's page", lambda: http_status(url) == 200, 120, log=log)
        yield TaughtRun(url, run_dir, log, browser)
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the launcher stops every service
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    printed = log.read_text()
    assert TOKEN not in printed and f"?token={masked(TOKEN)}" in printed  # a log: masked
    assert f"?token={TOKEN}" in (run_dir / "teaching_url").read_text()  # the whole URL
    assert (run_dir / "teaching_url").stat().st_mode & 0o077 == 0  # its owner's only


def wait_request(page: Any, timeout: float = 150.0, other_than: str = "") -> dict[str, Any]:
    """The state of the page once a request is shown (not ``other_than``)."""
    page.wait_for_function(
        "([q]) => view.state && view.state.query_id && view.state.query_id !== q"
        " && (view.state.phase === 'ready' || view.state.phase === 'choosing')",
        arg=[other_than],
        timeout=timeout * 1000,
        polling=100,
    )
    return page.evaluate("view.state")


def oracle_path(feature: list[float]) -> np.ndarray:
    """The RRT* path from the request's start: what the key presses follow."""
    oracle = RRTStarOracle(TASK)
    trajectory = oracle.demonstrate(np.asarray(feature, np.float32))
    return trajectory.observations[:, :2].astype(np.float64)


EIGHT_WAYS = [(math.cos(a), math.sin(a)) for a in np.arange(8) * math.pi / 4]


def safe_move(here: np.ndarray, target: np.ndarray, analog: bool) -> tuple[float, float]:
    """The half-speed move towards ``target`` that stays clear even if held two steps late.

    The oracle's path may graze a wall's end by a tenth of a unit, closer than keyboard
    directions can follow, so the driver checks its own moves against the walls: one of
    the eight key directions, or (``analog``, a stick) the straight line as well.
    """
    candidates = list(EIGHT_WAYS)
    gap = target - here
    if analog and np.linalg.norm(gap) > 1e-6:
        candidates.insert(0, tuple(gap / np.linalg.norm(gap)))
    best, best_score = (0.0, 0.0), math.inf
    for direction in candidates:
        move = 0.5 * np.asarray(direction)
        move[np.abs(move) < 0.15] = 0.0  # the page's stick dead zone: check what it will send
        starts = np.array([here, here + move, here + 2 * move])
        ends = starts + move
        if segments_touch(starts, ends, WALLS).any() or outside_map(ends, TASK.size).any():
            continue
        score = float(np.linalg.norm(here + move - target))
        if score < best_score:
            best, best_score = (float(move[0]), float(move[1])), score
    return best


def drive(
    page: Any,
    qid: str,
    path: np.ndarray,
    steer: Callable[[float, float], None],
    analog: bool = False,
) -> str:
    """Closed-loop driving along ``path``: after each server step, steer at a point ahead.

    Returns ``"accepted"`` once the goal is reached (or the request has left the page,
    which is what happens right after), ``"failed"`` on a crash or timeout.
    """
    index, last_step = 0, -1
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        phase, step, pos, current = page.evaluate(
            "[view.state.phase, view.state.step, view.state.position, view.state.query_id]"
        )
        if current != qid or phase == "accepted":
            steer(0.0, 0.0)
            return "accepted"
        if phase == "failed":
            steer(0.0, 0.0)
            return phase
        if step == last_step and phase == "driving":
            time.sleep(0.01)
            continue
        last_step = step
        here = np.asarray(pos, np.float64)
        # The carrot: the first path point at least 0.8 ahead of the closest one.
        index += int(np.argmin(np.linalg.norm(path[index:] - here, axis=1)))
        far = np.linalg.norm(path - here, axis=1) >= 0.8
        ahead = [i for i in range(index, len(path)) if far[i]]
        target = path[ahead[0]] if ahead else path[-1]
        steer(*safe_move(here, target, analog))
        time.sleep(0.01)
    raise AssertionError("the drive took too long")


def key_steering(page: Any) -> Callable[[float, float], None]:
    """Arrow keys towards (dx, dy), Shift held for half speed; only changes are pressed."""
    down: set[str] = set()

    def steer(dx: float, dy: float) -> None:
        norm = math.hypot(dx, dy)
        want = set()
        if norm > 1e-6:
            if dx / norm > 0.38:
                want.add("ArrowRight")
            if dx / norm < -0.38:
                want.add("ArrowLeft")
            if dy / norm > 0.38:
                want.add("ArrowUp")
            if dy / norm < -0.38:
                want.add("ArrowDown")
        for key in down - want:
            page.keyboard.up(key)
        for key in want - down:
            page.keyboard.down(key)
        down.clear()
        down.update(want)

    return steer


def human_rows(run: TaughtRun) -> list[dict[str, str]]:
    path = run.run_dir / "human_demos.csv"
    return list(csv.DictReader(path.open())) if path.is_file() else []


def press_retry_key(page: Any) -> None:
    page.keyboard.press("Enter")


def press_retry_button(page: Any) -> None:
    page.evaluate("() => { window.__pad.buttons[0].pressed = true; }")
    page.wait_for_function("() => view.state.phase !== 'failed'", timeout=10_000)
    page.evaluate("() => { window.__pad.buttons[0].pressed = false; }")


def drive_to_goal(
    page: Any,
    qid: str,
    feature: list[float],
    steer: Callable[[float, float], None],
    retry: Callable[[Any], None] = press_retry_key,
    analog: bool = False,
) -> int:
    """Drive along the oracle's path until the goal is reached; the crashes on the way.

    A person crashes now and then, and so does this driver when a loaded machine makes it
    late for a step: it retries as a person would, and the caller checks the count.
    """
    path = oracle_path(feature)
    for crashes in range(4):
        if drive(page, qid, path, steer, analog) == "accepted":
            return crashes
        retry(page)
        page.wait_for_function("() => view.state.phase === 'ready'", timeout=10_000)
    raise AssertionError("four crashes in a row")


def with_shift(page: Any, steer: Callable[[float, float], None]) -> Callable[[float, float], None]:
    """Keys with Shift held (half speed): smaller steps forgive a late key change."""
    page.keyboard.down("Shift")
    return steer


def test_keys_planned_from_the_oracle_drive_a_demo_into_the_store(taught: TaughtRun):
    page = taught.open_page()
    try:
        state = wait_request(page)
        assert page.get_by_test_id("request").get_attribute("data-query-id") == state["query_id"]
        assert state["start"] == state["feature"][:2]  # guided: from the queried start
        qid = state["query_id"]
        crashes = drive_to_goal(page, qid, state["feature"], with_shift(page, key_steering(page)))
        stored = wait_for(
            "the demo in the store", lambda: taught.store().get(qid), 30, log=taught.log
        )
        assert stored.source == "human-0" and stored.trajectory.success
        np.testing.assert_allclose(stored.trajectory.observations[0], state["feature"], atol=1e-6)
        assert stored.meta["human_seconds"] > 0 and stored.meta["human_retries"] == crashes
        rows = wait_for("human_demos.csv", lambda: human_rows(taught), 10)
        assert rows[0]["query_id"] == qid and rows[0]["station_id"] == "human-0"
        assert float(rows[0]["seconds"]) == pytest.approx(stored.meta["human_seconds"], rel=1e-4)
        assert int(rows[0]["retries"]) == crashes
        page.wait_for_function("() => view.state.demos_given >= 1", timeout=20_000)
        assert page.get_by_test_id("demos").inner_text().startswith("1 / 4")
    finally:
        page.context.close()


def test_a_crash_is_retried_and_the_retry_counted(taught: TaughtRun):
    page = taught.open_page()
    try:
        state = wait_request(page)
        qid = state["query_id"]
        page.keyboard.down("ArrowDown")  # from y = 4 straight into the border
        page.wait_for_function("() => view.state.phase === 'failed'", timeout=20_000)
        page.keyboard.up("ArrowDown")
        assert "wall" in page.get_by_test_id("status").inner_text().lower()
        assert page.get_by_test_id("retries").inner_text() == "retries: 1"
        assert page.get_by_test_id("retry").is_enabled()
        page.keyboard.press("Enter")
        page.wait_for_function("() => view.state.phase === 'ready'", timeout=10_000)
        crashes = drive_to_goal(page, qid, state["feature"], with_shift(page, key_steering(page)))
        stored = wait_for(
            "the demo in the store", lambda: taught.store().get(qid), 30, log=taught.log
        )
        assert stored.meta["human_retries"] == 1 + crashes and stored.trajectory.success
    finally:
        page.context.close()


GAMEPAD = """
window.__pad = {
  id: "Injected test pad", index: 0, connected: true, mapping: "standard", timestamp: 0,
  axes: [0, 0, 0, 0],
  buttons: Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0})),
};
Object.defineProperty(Navigator.prototype, "getGamepads", {
  configurable: true, value: () => [window.__pad, null, null, null],
});
"""


def test_an_injected_gamepad_drives_a_demo(taught: TaughtRun):
    page = taught.open_page(GAMEPAD)
    try:
        page.wait_for_function(
            "() => document.querySelector('[data-testid=gamepad]').textContent.includes('Injected')"
        )
        state = wait_request(page)
        qid = state["query_id"]

        def steer(x: float, y: float) -> None:
            page.evaluate(
                "([x, y]) => { window.__pad.axes[0] = x; window.__pad.axes[1] = -y; }", [x, y]
            )

        crashes = drive_to_goal(page, qid, state["feature"], steer, press_retry_button, analog=True)
        stored = wait_for(
            "the demo in the store", lambda: taught.store().get(qid), 30, log=taught.log
        )
        assert stored.trajectory.success and stored.meta["human_retries"] == crashes
        # Analog input: the actions are the stick's, not the keyboard's 0.5 or 0.354 steps.
        actions = np.round(np.abs(stored.trajectory.actions), 3)
        assert not np.all(np.isin(actions, [0, 0.354, 0.5]))
    finally:
        page.context.close()


def test_a_tab_closed_mid_demo_is_resent_and_stored_once(taught: TaughtRun):
    page = taught.open_page()
    state = wait_request(page)
    qid, attempt = state["query_id"], state["attempt"]
    page.keyboard.down("ArrowUp")  # up from y = 4: at least five free steps from any start
    page.wait_for_function("() => view.state.step >= 2", timeout=10_000)
    page.context.close()  # the tab goes mid-demo
    assert qid not in taught.store()
    page = taught.open_page()
    try:
        again = wait_request(page)
        assert again["query_id"] == qid and again["attempt"] > attempt  # the same query, re-sent
        drive_to_goal(page, qid, again["feature"], with_shift(page, key_steering(page)))
        wait_for("the demo in the store", lambda: taught.store().get(qid), 30, log=taught.log)
        time.sleep(1.0)
        store = DemoStore(taught.run_dir / "demos.sqlite")
        try:
            ids = [d.query_id for d in store.load()]
        finally:
            store.close()
        assert ids.count(qid) == 1 and len(ids) == len(set(ids)) == 4
        assert [r["query_id"] for r in human_rows(taught)].count(qid) == 1
        # The form opens by itself: the budget of 4 is spent.
        page.wait_for_selector("[data-testid=tlx]", state="visible", timeout=20_000)
        for name, value in (("mental", 7), ("physical", 3), ("frustration", 12)):
            page.get_by_test_id(f"tlx-{name}").fill(str(value))
        page.get_by_test_id("tlx-submit").click()
        page.wait_for_selector("[data-testid=thanks]", state="visible", timeout=30_000)
        path = taught.run_dir / "task_load.csv"
        wait_for("task_load.csv", path.is_file, 10)
        [row] = list(csv.DictReader(path.open()))
        assert row["station_id"] == "human-0" and row["demos"] == "4"
        scales = (row["mental"], row["physical"], row["temporal"], row["frustration"])
        assert scales == ("7", "3", "10", "12")  # temporal left at the middle
        assert float(row["session_seconds"]) > 0
    finally:
        page.context.close()


@pytest.mark.slow
def test_a_finished_run_waits_for_the_open_session_s_form(tmp_path: Path, browser: Any):
    run_dir = tmp_path / "run"
    port = free_port()
    log = tmp_path / "train.log"
    command = [sys.executable, "-m", "services", "train", "--task", "nav-1", "--steps", "600"]
    command += ["--eval-every", "600", "--eval-episodes", "20", "--demo-budget", "1"]
    command += ["--actors", "1", "--demonstrator", "human", "--teach-port", str(port)]
    command += ["--run-dir", str(run_dir)]
    with log.open("wb") as out:
        proc = subprocess.Popen(command, stdout=out, stderr=out, env=environment(), cwd=ROOT)
    url = f"http://127.0.0.1:{port}/?token={TOKEN}"
    try:
        wait_for("the station's page", lambda: http_status(url) == 200, 120, log=log)
        page = browser.new_page(viewport={"width": 1180, "height": 900})
        page.goto(url)
        # Training ends while the session is open: the learner waits and the form opens.
        page.wait_for_selector("[data-testid=tlx]", state="visible", timeout=240_000)
        assert not (run_dir / "task_load.csv").exists() and proc.poll() is None
        page.get_by_test_id("tlx-effort").fill("15")
        page.get_by_test_id("tlx-submit").click()
        page.wait_for_selector("[data-testid=thanks]", state="visible", timeout=30_000)
        assert proc.wait(timeout=120) == 0, log.read_text()[-3000:]
        [row] = list(csv.DictReader((run_dir / "task_load.csv").open()))
        assert row["station_id"] == "human-0" and row["effort"] == "15"
        assert json.loads((run_dir / "summary.json").read_text())["status"] == "completed"
        page.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=60)
