"""The RRT* demonstrator worker as a process: requests in, planned demos out until acked.

One ``python -m services.oracle`` process serves the whole module, a client of a hub
session opened here; a responder plays the learner with a real :class:`DemoStore`
and can hold back the ack of a first copy. The process and sessions are closed by
their fixtures::

    .venv/bin/python -m pytest tests/test_oracle_worker.py -q
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from prometheus_client import CollectorRegistry

from early.config import TrainConfig
from early.demo_store import DemoStore
from early.envs import Task, load_task
from early.trajectory import replay
from services.bus import (
    BusConfig,
    Keys,
    Publisher,
    RejectCounter,
    free_port,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
    watch_alive,
)
from services.messages import Demo, DemoAck, DemoRequest
from support import metric, sample, scrape, wait_for

ROOT = Path(__file__).resolve().parents[1]
WORKER = "rrt-test"
keys = Keys("oracle-test")


class Learner:
    """Stores then acks every demo copy, except the first copy of ids in ``hold_first``."""

    def __init__(self, session: zenoh.Session, store: DemoStore):
        self.store = store
        self.hold_first: set[str] = set()
        self.copies: list[Demo] = []
        self.cond = threading.Condition()
        rejected = RejectCounter("test-learner", registry=CollectorRegistry())
        self.acks = publisher(session, keys.demo_ack, reliable=True)
        self.sub = subscribe(session, keys.demo_answer, Demo, self.on_demo, rejected)

    def on_demo(self, demo: Demo) -> None:
        with self.cond:
            held = demo.query_id in self.hold_first
            self.hold_first.discard(demo.query_id)
            if not held:  # a held copy is as if lost: the worker must send it again
                added = self.store.add(demo.query_id, demo.trajectory, 0, demo.worker_id, demo.meta)
            self.copies.append(demo)  # once stored: a test that sees the copy sees the store
            self.cond.notify_all()
        if not held:
            self.acks.send(DemoAck(query_id=demo.query_id, stored=True, duplicate=not added))

    def wait_copies(self, query_id: str, n: int, timeout: float = 30.0) -> list[Demo]:
        def mine() -> list[Demo]:
            return [c for c in self.copies if c.query_id == query_id]

        with self.cond:
            assert self.cond.wait_for(lambda: len(mine()) >= n, timeout), self.copies
            return mine()


@dataclass
class Worker:
    proc: subprocess.Popen[bytes]
    log: Path
    metrics_port: int
    requests: Publisher
    learner: Learner
    task: Task

    def request(self, query_id: str, feature: np.ndarray, attempt: int = 1) -> None:
        now = time.time()
        self.requests.send(
            DemoRequest(
                query_id=query_id,
                feature=feature,
                attempt=attempt,
                issued_at=now,
                deadline=now + 60,
                env_step=0,
            )
        )

    def metric(self, name: str, **labels: str) -> float:
        return metric(self.metrics_port, name, **labels)


def start_worker(*args: str, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "services.oracle", *args],
            cwd=ROOT,
            stdout=out,
            stderr=out,
            env=env,
        )


@pytest.fixture(scope="module")
def worker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Worker]:
    tmp = tmp_path_factory.mktemp("oracle")
    endpoint = loopback_endpoint()
    hub = open_session(BusConfig.hub(endpoint))
    config = tmp / "config.json"
    config.write_text(json.dumps(TrainConfig(task="nav-2", seed=3).to_dict()))
    store = DemoStore(tmp / "demos.sqlite")
    learner = Learner(hub, store)
    ready = threading.Event()
    watcher = watch_alive(
        hub,
        keys,
        lambda _r, ident, alive: ready.set() if ident == WORKER and alive else None,
        role="demonstrator",
    )
    port = free_port()
    log = tmp / "worker.log"
    proc = start_worker(
        *("--kind", "rrt", "--run", keys.run, "--config", str(config)),
        *("--worker-id", WORKER, "--connect", endpoint, "--metrics-port", str(port)),
        log=log,
    )
    requests = publisher(hub, keys.demo_request(WORKER), reliable=True)
    try:
        assert ready.wait(60), log.read_text()
        assert requests.wait_matching(10), log.read_text()
        yield Worker(proc, log, port, requests, learner, load_task("nav-2"))
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        watcher.undeclare()
        requests.close()
        learner.sub.undeclare()
        store.close()
        hub.close()
    assert code == 0, log.read_text()  # a clean stop on SIGTERM


def starts(task: Task, n: int, seed: int) -> np.ndarray:
    return task.sample_initial_states(np.random.default_rng(seed), n)


def test_a_request_is_answered_by_a_demo_from_exactly_the_queried_state(worker: Worker):
    feature = starts(worker.task, 1, seed=11)[0]
    worker.request("w0001", feature)
    [demo] = worker.learner.wait_copies("w0001", 1)
    assert demo.worker_id == WORKER
    np.testing.assert_array_equal(demo.observations[0], feature)  # bit for bit, not close
    trajectory = demo.trajectory
    assert trajectory.success and trajectory.terminated
    again = replay(worker.task, feature, demo.actions)  # the env's own dynamics agree
    np.testing.assert_array_equal(again.observations, demo.observations)
    assert again.success
    assert float(demo.meta["planning_seconds"]) > 0 and demo.meta["request_attempt"] == 1
    assert "w0001" in worker.learner.store


def test_a_demo_is_resent_until_acked_and_stored_once(worker: Worker):
    worker.learner.hold_first.add("w0002")
    worker.request("w0002", starts(worker.task, 1, seed=12)[0])
    first, second = worker.learner.wait_copies("w0002", 2, timeout=30)  # ack timeout 2 s
    np.testing.assert_array_equal(first.observations, second.observations)
    assert [d.query_id for d in worker.learner.store.load()].count("w0002") == 1


def test_a_repeated_request_is_answered_again_from_the_cache(worker: Worker):
    feature = starts(worker.task, 1, seed=13)[0]
    worker.request("w0003", feature)
    [first] = worker.learner.wait_copies("w0003", 1)
    planned = worker.metric("early_oracle_planning_seconds_count")
    worker.request("w0003", feature, attempt=2)  # a broker resend that crossed the ack
    _, again = worker.learner.wait_copies("w0003", 2)
    np.testing.assert_array_equal(again.actions, first.actions)
    samples = scrape(worker.metrics_port)
    assert sample(samples, "early_oracle_planning_seconds_count") == planned  # not planned twice
    assert sample(samples, "early_oracle_cached_answers_total") >= 1


def test_a_malformed_request_is_counted_and_the_worker_keeps_serving(worker: Worker):
    labels = {"service": "oracle", "kind": "demo_request", "reason": "not_msgpack"}
    before = worker.metric("early_rejected_messages_total", **labels)
    before = 0.0 if math.isnan(before) else before  # no sample until the first rejection
    worker.requests.put(b"\xc1 not a request")
    wait_for(
        "the rejection to be counted",
        lambda: worker.metric("early_rejected_messages_total", **labels) == before + 1,
        30.0,
        log=worker.log,
    )
    worker.request("w0004", starts(worker.task, 1, seed=14)[0])
    [demo] = worker.learner.wait_copies("w0004", 1)
    assert demo.trajectory.success and worker.proc.poll() is None

    # Every valid request of the module gets one acked delivery; the count catches up once
    # the worker has its last ack.
    def all_sent() -> dict[str, float] | None:
        samples = scrape(worker.metrics_port)
        counts = {
            name: sample(samples, f"early_oracle_{name}_total")
            for name in ("demos_sent", "requests", "failures")
        }
        return counts if counts["demos_sent"] == counts["requests"] else None

    assert wait_for("every request answered", all_sent, 30.0, log=worker.log)["failures"] == 0


@pytest.mark.parametrize("kind", ["llm"])  # any unknown kind takes the same path
def test_an_unknown_kind_is_refused_with_a_clear_error(kind: str):
    args = ["--kind", kind, "--run", "r", "--connect", "tcp/127.0.0.1:9"]
    result = subprocess.run(
        [sys.executable, "-m", "services.oracle", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0
    assert "--kind" in result.stderr and repr(kind) in result.stderr and "rrt" in result.stderr
