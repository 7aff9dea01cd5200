"""`early status` against a live embedded run: real processes, the real bus and metrics."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from services.bus import (
    BusConfig,
    Keys,
    RejectCounter,
    declare_demonstrator,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
)
from services.messages import DemoRequest
from services.roles import PLANNER
from services.seal import RUN_KEY_ENV, Seal
from services.status import observe_remote
from support import Inbox, child_env, learner_done, wait_for

EARLY = [sys.executable, "-m", "services"]


def status(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    # Generous: beside CPU-bound jobs on two cores one call (torch's import, a one-second
    # look at the bus, two scrapes) was measured at a minute.
    return subprocess.run(
        [*EARLY, "status", *args], capture_output=True, text=True, timeout=300, env=env
    )


def learner_step(run_dir: Path, env: dict[str, str]) -> int:
    if not (run_dir / "services.json").is_file():
        return 0
    result = status(str(run_dir), "--json", env=env)
    if result.returncode != 0:
        return 0
    learner = json.loads(result.stdout)["learner"]
    return 0 if learner is None else learner["env_step"]


def test_status_names_every_service_and_the_learners_step(tmp_path: Path):
    env = child_env(tmp_path)
    run_dir = tmp_path / "runs" / "watched"
    command = [*EARLY, "train", "--task", "nav-1", "--actors", "1", "--steps", "100000"]
    command += ["--eval-every", "500", "--eval-episodes", "20", "--run-dir", str(run_dir)]
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        step = wait_for(
            "the learner's status on the bus",
            lambda: learner_step(run_dir, env),
            240,
            every=1.0,
            alive={"run": run},
        )
        assert step > 0
        # The status seen through the run directory is checked with the run's own key.
        assert (run_dir / "run_key").stat().st_mode & 0o777 == 0o600
        assert "EARLY_RUN_KEY" not in env
        view = json.loads(status(str(run_dir), "--json", env=env).stdout)
        assert view["state"] == "running"
        assert sorted(s["role"] for s in view["services"]) == [
            "actor",
            "broker",
            "demonstrator",
            "learner",
        ]
        assert all(s["alive"] and s["pid"] for s in view["services"])
        assert {"learner/0", "broker/0", "actor/a0"} <= set(view["on_bus"])
        assert view["queries"]["budget_remaining"] <= 60
        # From the bus alone, as from another machine.
        hub = json.loads((run_dir / "services.json").read_text())["hub"]
        remote = json.loads(status("--connect", hub, "--run", "watched", "--json", env=env).stdout)
        assert "learner/0" in remote["on_bus"] and remote["learner"]["env_step"] > 0
        # The human view is a table with every service.
        text = status(str(run_dir), env=env).stdout
        assert "learner" in text and "actor-0" in text and "oracle-0" in text
        see_who_holds_each_query(run_dir, hub, "watched", env)
    finally:
        run.send_signal(signal.SIGTERM)
        run.wait(timeout=120)
    after = json.loads(status(str(run_dir), "--json", env=env).stdout)
    assert after["state"] == "interrupted"
    assert not (run_dir / "run_key").exists()
    assert not any(s["alive"] for s in after["services"])


def held_by(run_dir: Path, worker: str, env: dict[str, str]) -> tuple[dict, float, float] | None:
    """A pending query ``status --json`` says ``worker`` holds, with when the call began
    and ended, or None."""
    began = time.time()
    result = status(str(run_dir), "--json", env=env)
    ended = time.time()
    if result.returncode != 0 or json.loads(result.stdout)["queries"] is None:
        return None
    held = json.loads(result.stdout)["queries"]["held"]
    mine = [h for h in held if h["demonstrator"] == worker]
    return (mine[0], began, ended) if mine else None


def held_remotely(hub: str, run: str, worker: str, env: dict[str, str]) -> dict | None:
    """A pending query ``status --connect`` says ``worker`` holds, or None."""
    result = status("--connect", hub, "--run", run, "--json", env=env)
    queries = json.loads(result.stdout)["queries"] if result.returncode == 0 else None
    mine = [h for h in (queries or {}).get("held", []) if h["demonstrator"] == worker]
    return mine[0] if mine else None


def see_who_holds_each_query(run_dir: Path, hub: str, run: str, env: dict[str, str]) -> None:
    """Join the run as a demonstrator that takes requests and never answers: the broker
    sends it a query once the oracle has been busier more recently, and status must name
    it as that query's holder, for as long as it has held it."""
    worker = "played-0"
    session = open_session(BusConfig(mode="client", connect=[hub]))
    try:
        keys, requests = Keys(run), Inbox()
        received: dict[tuple[str, int], float] = {}

        def on_request(request: DemoRequest) -> None:
            received.setdefault((request.query_id, request.attempt), time.time())
            requests(request)

        rejected = RejectCounter("test", registry=CollectorRegistry())
        subscription = subscribe(
            session, keys.demo_request(worker), DemoRequest, on_request, rejected
        )
        token = declare_demonstrator(session, keys, PLANNER, worker)
        assert requests.wait(1, timeout=600), (
            "the broker never sent the played demonstrator a query"
        )
        view, began, ended = wait_for(
            "status to name the played demonstrator as a query's holder",
            lambda: held_by(run_dir, worker, env),
            300,  # a status call takes a minute on a loaded machine
            every=0.5,
        )
        sent_at = received[(view["query_id"], view["attempts"])]
        # Its age is read from the broker's snapshot (written at most a second or so late).
        assert began - sent_at - 3.0 <= view["held_seconds"] <= ended - sent_at + 3.0
        assert view["pending_seconds"] >= view["held_seconds"]
        text = wait_for(
            "the table to name it",
            lambda: (out := status(str(run_dir), env=env).stdout) * (f"held by {worker}" in out),
            300,
        )
        assert "held by played-0 for" in text
        # From the bus alone, the broker's own status names the holder too.
        remote = wait_for(
            "the remote view to name it",
            lambda: held_remotely(hub, run, worker, env),
            120,
            every=0.5,
        )
        assert remote["pending_seconds"] >= remote["held_seconds"] >= 0
        del token
        subscription.undeclare()
    finally:
        session.close()


def test_status_given_the_run_key_shows_only_the_sealed_status(
    monkeypatch: pytest.MonkeyPatch,
):
    endpoint, keys = loopback_endpoint(), Keys("sealed")
    hub = open_session(BusConfig.hub(endpoint))
    genuine = publisher(hub, keys.status, reliable=True, seal=Seal(b"the run's key"))
    forged = publisher(hub, keys.status, reliable=True)
    stop = threading.Event()

    def chatter() -> None:  # the forged status always last, so an unchecked look sees it
        while not stop.wait(0.05):
            genuine.send(dataclasses.replace(learner_done(7), done=False))
            forged.send(learner_done(999))

    thread = threading.Thread(target=chatter, daemon=True)
    thread.start()
    monkeypatch.setenv(RUN_KEY_ENV, "the run's key")
    try:
        view = observe_remote(keys.run, BusConfig.spoke(endpoint), window=2.0)
    finally:
        stop.set()
        thread.join()
        hub.close()
    assert view.learner is not None and view.learner["env_step"] == 7
    assert not view.learner["done"]


def test_status_refuses_what_it_cannot_look_at(tmp_path: Path):
    env = child_env(tmp_path)
    neither = status(env=env)
    assert neither.returncode == 2 and "RUN_DIR" in neither.stderr
    missing = status(str(tmp_path / "nowhere"), env=env)
    assert missing.returncode == 2 and "not a directory" in missing.stderr
    nameless = status("--connect", "tcp/127.0.0.1:1", env=env)
    assert nameless.returncode == 2 and "--run" in nameless.stderr


def test_status_of_an_inline_run_reads_its_files(tmp_path: Path):
    env = child_env(tmp_path)
    run_dir = tmp_path / "inline"
    command = [*EARLY, "train", "--inline", "--steps", "600", "--eval-every", "300"]
    command += ["--eval-episodes", "10", "--run-dir", str(run_dir)]
    subprocess.run(command, check=True, capture_output=True, env=env, timeout=300)
    view = json.loads(status(str(run_dir), "--json", env=env).stdout)
    assert view["state"] == "completed" and len(view["success"]) == 2
