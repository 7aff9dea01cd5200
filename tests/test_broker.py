"""The query broker: its dispatch policy alone, then the service with real workers and faults.

The first half drives the pure :class:`Dispatcher` with explicit times. The second runs
``python -m services.query_broker`` and two ``python -m services.oracle`` workers as
processes, all clients of a hub session opened here; a small responder plays the
learner (a real :class:`DemoStore`: store, then ack). Every process and session is
closed by its fixture; waits poll with generous deadlines (the machine is shared).

    .venv/bin/python -m pytest tests/test_broker.py -q
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from prometheus_client import CollectorRegistry

from early.config import TrainConfig
from early.demo_store import DemoStore
from early.envs import load_task
from early.methods import upfront_demo_starts
from early.run_dir import QUERIES_FIELDS, read_csv
from services.bus import (
    BusConfig,
    Keys,
    RejectCounter,
    free_port,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
)
from services.messages import Demo, DemoAck, DemoRequest, EpisodeSummary
from services.query_broker import BudgetExceeded, Dispatcher, Send
from services.query_broker.broker import Broker
from services.query_broker.dispatcher import Holding
from services.query_broker.events import EpisodeArrived, LearnerProgress
from services.service import ServiceOptions, ServiceRuntime
from support import learner_done, metric, sample, scrape, wait_for

ROOT = Path(__file__).resolve().parents[1]
FEATURE = np.array([5.0, 4.0, 10.0, 16.0], np.float32)
TIMEOUT = 30.0


def dispatcher(budget: int = 10, *workers: str) -> Dispatcher:
    d = Dispatcher(budget=budget, request_timeout=TIMEOUT, record_grace=5.0)
    for i, worker in enumerate(workers):
        assert d.on_worker_up(worker, now=float(i)) == []
    return d


def sent(sends: list[Send]) -> list[tuple[str, str, int, str]]:
    return [(s.worker_id, s.query_id, s.attempt, s.reason) for s in sends]


# --------------------------------------------------------------------------- the dispatcher


def test_a_query_goes_to_a_free_live_worker_only():
    d = dispatcher(10)
    assert d.on_query("q0001", FEATURE, now=0.0) == []  # nobody alive: it waits
    assert sent(d.on_worker_up("a", now=1.0)) == [("a", "q0001", 1, "new")]
    assert sent(d.on_worker_up("b", now=2.0)) == []  # nothing left to give
    [send] = d.on_query("q0002", FEATURE, now=3.0)
    assert (send.worker_id, send.attempt, send.timeout) == ("b", 1, TIMEOUT)
    np.testing.assert_array_equal(send.feature, FEATURE)
    assert d.busy_with("a") == "q0001" and d.busy_with("b") == "q0002"


def test_queries_queue_while_every_worker_is_busy_and_an_ack_frees_one():
    d = dispatcher(10, "a", "b")
    for i in range(1, 5):
        d.on_query(f"q{i:04d}", FEATURE, now=10.0 + i)
    assert list(d.queue) == ["q0003", "q0004"] and d.in_flight == 4
    result = d.on_ack("q0002", stored=True, now=20.0)
    assert result.outcome == "answered"
    assert sent(result.sends) == [("b", "q0003", 1, "new")]  # in order, to the freed worker
    assert list(d.queue) == ["q0004"]
    assert sent(d.on_worker_up("a", now=21.0)) == []  # a repeated token changes nothing


def test_a_timed_out_request_is_resent_with_the_same_id_to_another_worker():
    d = dispatcher(10, "a", "b")
    assert sent(d.on_query("q0001", FEATURE, now=10.0)) == [("a", "q0001", 1, "new")]
    assert d.on_tick(now=10.0 + TIMEOUT - 0.01) == []
    assert sent(d.on_tick(now=10.0 + TIMEOUT)) == [("b", "q0001", 2, "timeout")]
    assert d.busy_with("a") is None  # free again: it may answer still, or take new work
    # The next timeout prefers the longest idle worker among those that had it: a.
    assert sent(d.on_tick(now=10.0 + 2 * TIMEOUT)) == [("a", "q0001", 3, "timeout")]


def test_a_lone_worker_gets_its_timed_out_request_again():
    d = dispatcher(10, "a")
    d.on_query("q0001", FEATURE, now=0.0)
    assert sent(d.on_tick(now=TIMEOUT)) == [("a", "q0001", 2, "timeout")]


def test_a_timeout_with_every_other_worker_busy_waits_ahead_of_newer_queries():
    d = dispatcher(10, "a", "b")
    d.on_query("q0001", FEATURE, now=0.0)
    d.on_query("q0002", FEATURE, now=5.0)
    d.on_query("q0003", FEATURE, now=6.0)  # queued
    assert sent(d.on_tick(now=TIMEOUT)) == [("a", "q0001", 2, "timeout")]  # a was the one free
    assert list(d.queue) == ["q0003"]
    assert sent(d.on_ack("q0002", True, now=TIMEOUT + 1).sends) == [("b", "q0003", 1, "new")]


def test_a_lost_worker_s_request_goes_to_another_or_waits_for_one():
    d = dispatcher(10, "a", "b")
    d.on_query("q0001", FEATURE, now=10.0)
    d.on_query("q0002", FEATURE, now=11.0)
    assert d.on_worker_down("b", now=12.0) == []  # b held q0002; nobody is free
    assert list(d.queue) == ["q0002"] and d.alive == ["a"]
    assert sent(d.on_worker_up("c", now=13.0)) == [("c", "q0002", 2, "worker_lost")]
    assert sent(d.on_worker_down("a", now=14.0)) == []  # q0001 waits: c is busy
    assert sent(d.on_ack("q0002", True, now=15.0).sends) == [("c", "q0001", 2, "worker_lost")]
    assert d.on_worker_down("ghost", now=16.0) == []


def test_holdings_name_who_holds_each_pending_query_and_since_when():
    d = dispatcher(10, "a")
    d.on_query("q0001", FEATURE, now=10.0)
    d.on_query("q0002", FEATURE, now=12.0)  # queued: a is busy
    assert d.holdings(now=15.0) == [
        Holding("q0001", "a", 5.0, 5.0, 1),
        Holding("q0002", None, None, 3.0, 0),
    ]
    d.on_worker_up("b", now=16.0)  # takes q0002
    d.on_tick(now=10.0 + TIMEOUT)  # q0001 timed out at a: sent to a again, held anew
    assert d.holdings(now=10.0 + TIMEOUT + 1) == [
        Holding("q0001", "a", 1.0, TIMEOUT + 1, 2),
        Holding("q0002", "b", 25.0, 29.0, 1),
    ]
    d.on_worker_down("b", now=42.0)  # q0002 back in the queue, held by nobody
    d.on_ack("q0001", True, now=43.0)  # ... until a is free again
    assert d.holdings(now=44.0) == [Holding("q0002", "a", 1.0, 32.0, 2)]


def test_duplicate_unknown_and_refused_acks_change_nothing():
    d = dispatcher(10, "a")
    d.on_query("q0001", FEATURE, now=0.0)
    assert d.on_ack("q0099", True, now=1.0).outcome == "unknown"
    assert d.on_ack("q0001", False, now=1.0).outcome == "refused"
    assert d.in_flight == 1 and d.busy_with("a") == "q0001"
    assert d.on_ack("q0001", True, now=2.0).outcome == "answered"
    assert d.on_ack("q0001", True, now=3.0).outcome == "duplicate"
    assert list(d.answered) == ["q0001"] and d.answered["q0001"].latency == 2.0
    assert d.busy_with("a") is None and d.in_flight == 0


def test_an_ack_for_a_query_waiting_for_its_resend_answers_it():
    d = dispatcher(10, "a")
    d.on_query("q0001", FEATURE, now=0.0)
    d.on_worker_down("a", now=1.0)  # q0001 queued for a resend; then a's copy is acked
    result = d.on_ack("q0001", True, now=2.0)
    assert result.outcome == "answered" and not d.queue and d.answered["q0001"].attempts == 1


def test_the_budget_bounds_pending_plus_answered():
    d = dispatcher(2, "a")
    d.on_query("q0001", FEATURE, now=0.0)
    d.on_query("q0002", FEATURE, now=0.0)
    with pytest.raises(BudgetExceeded):
        d.on_query("q0003", FEATURE, now=0.0)
    d.on_ack("q0001", True, now=1.0)
    with pytest.raises(BudgetExceeded):  # answered counts as spent
        d.on_query("q0003", FEATURE, now=2.0)
    with pytest.raises(ValueError, match="issued already"):  # and an id is never reused
        d.on_query("q0001", FEATURE, now=3.0)


def test_random_events_keep_every_invariant():
    rng = np.random.default_rng(7)
    budget = 8
    d = Dispatcher(budget=budget, request_timeout=5.0)
    now, issued, holders = 0.0, 0, {}
    for _ in range(3000):
        now += float(rng.exponential(1.0))
        event = rng.integers(6)
        worker = f"w{rng.integers(3)}"
        if event == 0 and issued < budget:
            issued += 1
            sends = d.on_query(f"q{issued:04d}", FEATURE, now)
        elif event == 1:
            sends = d.on_worker_up(worker, now)
        elif event == 2:
            sends = d.on_worker_down(worker, now)
        elif event == 3:
            query = f"q{rng.integers(1, budget + 2):04d}"
            sends = d.on_ack(query, bool(rng.integers(4)), now).sends
        else:
            sends = d.on_tick(now)
        for s in sends:
            assert s.worker_id in d.workers
            holders[s.query_id] = s.worker_id
        assert len(d.pending) + len(d.answered) <= budget
        assert d.remaining >= 0 and not set(d.pending) & set(d.answered)
        busy = [w.busy for w in d.workers.values() if w.busy is not None]
        assert len(busy) == len(set(busy))  # one request per worker, one worker per request
        for query_id in busy:
            assert d.pending[query_id].worker in d.workers
        assert sorted(d.queue) == sorted(q for q, e in d.pending.items() if e.worker is None)
    assert len(d.answered) > 0 and issued == budget


def test_a_record_waits_for_its_demo_or_for_the_grace_period():
    d = dispatcher(10, "a", "b")
    d.on_query("q0001", FEATURE, now=0.0, info={"env_step": 400})
    d.on_query("q0002", FEATURE, now=0.0)
    d.on_demo("q0001", "a", length=17, meta={"planning_seconds": 0.02})
    d.on_ack("q0001", True, now=1.0)
    d.on_ack("q0002", True, now=1.0)  # its demo not seen (yet)
    [first] = d.pop_records(now=1.0)
    assert (first.query_id, first.worker_id, first.demo_length) == ("q0001", "a", 17)
    assert first.info["env_step"] == 400
    assert d.pop_records(now=2.0) == []
    d.on_demo("q0002", "b", length=9)
    [second] = d.pop_records(now=2.0)
    assert (second.query_id, second.demo_length) == ("q0002", 9)
    d.on_query("q0003", FEATURE, now=3.0)
    d.on_ack("q0003", True, now=3.0)
    assert d.pop_records(now=7.9) == []
    [late] = d.pop_records(now=8.0)
    assert late.demo_length is None and late.worker_id == "a" and d.pop_records(now=9.0) == []


def test_a_snapshot_restores_answered_and_pending_queries():
    d = dispatcher(5, "a")
    d.on_query("q0001", FEATURE, now=0.0, info={"env_step": 10, "threshold": None})
    d.on_query("q0002", FEATURE + 1, now=0.0)
    d.on_ack("q0001", True, now=1.0)
    snapshot = json.loads(json.dumps(d.snapshot()))  # what broker_state.json holds
    again = Dispatcher(budget=5, request_timeout=TIMEOUT)
    again.restore(snapshot, now=100.0)
    assert list(again.answered) == ["q0001"] and list(again.queue) == ["q0002"]
    assert again.remaining == 3 and again.pop_records(now=200.0) == []
    assert sent(again.on_worker_up("b", now=101.0)) == [("b", "q0002", 2, "restart")]
    np.testing.assert_array_equal(again.pending["q0002"].feature, FEATURE + 1)


def test_a_restarted_broker_keeps_its_ids_budget_and_history(tmp_path: Path):
    """The real Broker, its events fed by hand (a runtime never entered: no bus here)."""
    config = TrainConfig(task="nav-1", method="early", demo_budget=3, history=4, r_query=0.25)
    starts = load_task("nav-1").sample_initial_states(np.random.default_rng(2), 10)

    def broker(config: TrainConfig = config) -> Broker:
        runtime = ServiceRuntime(ServiceOptions(run="restart"), role="broker", ident="0")
        return Broker(runtime, config, tmp_path, request_timeout=30.0)

    first = broker()
    for i in range(6):
        first.handle(EpisodeArrived(summary(i, starts[i], 1.0 + i)))
    off_map = np.array([30.0, 4.0, 10.0, 16.0], np.float32)
    first.handle(EpisodeArrived(summary(6, off_map, 100.0)))  # no demonstrator could answer it
    assert first.runtime.rejected.count("episode", "bad_feature") == 1
    assert sorted(first.dispatcher.pending) == ["q0001", "q0002"]  # queued: nobody is up

    second = broker()
    assert second.restored and second.rule is not None and first.rule is not None
    assert second.rule.used == 2 and list(second.dispatcher.queue) == ["q0001", "q0002"]
    assert list(second.rule.uncertainties) == list(first.rule.uncertainties) == [3, 4, 5, 6]
    second.handle(EpisodeArrived(summary(7, starts[7], 50.0)))
    second.handle(EpisodeArrived(summary(8, starts[8], 60.0)))  # the budget is spent
    assert sorted(second.dispatcher.pending) == ["q0001", "q0002", "q0003"]
    np.testing.assert_array_equal(second.dispatcher.pending["q0003"].feature, starts[7])
    assert second.dispatcher.remaining == 0 and second.rule.used == 3
    with pytest.raises(ValueError, match="from a early run"):
        broker(TrainConfig(task="nav-1", method="sac-lfd"))


def test_held_while_random_the_rule_asks_only_after_the_policys_own_roll_outs(tmp_path: Path):
    config = TrainConfig(task="nav-1", method="early", demo_budget=5, history=2, r_query=0.5)
    config.random_steps, config.ask_while_random = 250, False
    runtime = ServiceRuntime(ServiceOptions(run="held"), role="broker", ident="0")
    broker = Broker(runtime, config, tmp_path, request_timeout=30.0)
    starts = load_task("nav-1").sample_initial_states(np.random.default_rng(4), 8)
    for i in range(4):  # env steps 50 to 200: random actions, uncertainty rising
        broker.handle(EpisodeArrived(summary(i, starts[i], 1.0 + i)))
    assert not broker.dispatcher.pending and broker.rule is not None
    assert len(broker.rule.uncertainties) == 2  # they entered the history all the same
    broker.handle(EpisodeArrived(summary(4, starts[4], 9.0)))  # env step 250: the policy's
    assert sorted(broker.dispatcher.pending) == ["q0001"]
    # The learner's own count, once heard, is the one that decides.
    broker.handle(LearnerProgress(dataclasses.replace(learner_done(100), done=False)))
    broker.handle(EpisodeArrived(summary(5, starts[5], 20.0)))
    assert sorted(broker.dispatcher.pending) == ["q0001"]


def test_spaced_queries_wait_for_their_env_step(tmp_path: Path):
    config = TrainConfig(task="nav-1", method="early", demo_budget=5, history=2, r_query=0.5)
    config.query_spacing = 200
    runtime = ServiceRuntime(ServiceOptions(run="spaced"), role="broker", ident="0")
    broker = Broker(runtime, config, tmp_path, request_timeout=30.0)
    starts = load_task("nav-1").sample_initial_states(np.random.default_rng(4), 8)
    for i in range(3):  # env steps 50 to 150, uncertainty rising: the first query at once
        broker.handle(EpisodeArrived(summary(i, starts[i], 1.0 + i)))
    assert sorted(broker.dispatcher.pending) == ["q0001"]
    broker.handle(EpisodeArrived(summary(3, starts[3], 9.0)))  # env step 200: the second
    broker.handle(EpisodeArrived(summary(4, starts[4], 19.0)))  # 250: the third waits to 400
    assert sorted(broker.dispatcher.pending) == ["q0001", "q0002"]


def test_up_front_demos_come_first_and_the_rule_asks_for_the_rest(tmp_path: Path):
    config = TrainConfig(task="nav-1", method="early", demo_budget=4, history=2, r_query=0.5)
    config.upfront_demos = 2
    runtime = ServiceRuntime(ServiceOptions(run="mixed"), role="broker", ident="0")
    broker = Broker(runtime, config, tmp_path, request_timeout=30.0)
    runtime.stopping.set()  # serve() issues the up-front queries, then returns at once
    broker.serve()
    assert sorted(broker.dispatcher.pending) == ["u0000", "u0001"]
    starts = load_task("nav-1").sample_initial_states(np.random.default_rng(4), 10)
    for i in range(10):  # uncertainty rising: the rule would ask after each
        broker.handle(EpisodeArrived(summary(i, starts[i], 1.0 + i)))
    assert sorted(broker.dispatcher.pending) == ["q0001", "q0002", "u0000", "u0001"]
    assert broker.dispatcher.remaining == 0 and broker.rule is not None and broker.rule.used == 2
    # Restarted, it counts only its own queries against the rule's share.
    runtime = ServiceRuntime(ServiceOptions(run="mixed"), role="broker", ident="0")
    again = Broker(runtime, config, tmp_path, request_timeout=30.0)
    assert again.rule is not None and again.rule.used == 2


def test_failed_only_the_broker_asks_for_a_start_whose_roll_out_missed(tmp_path: Path):
    config = TrainConfig(task="nav-1", method="early", demo_budget=5, history=3, r_query=0.5)
    config.query_failed_only = True
    runtime = ServiceRuntime(ServiceOptions(run="failed"), role="broker", ident="0")
    broker = Broker(runtime, config, tmp_path, request_timeout=30.0)
    starts = load_task("nav-1").sample_initial_states(np.random.default_rng(4), 4)
    for i, (u, success) in enumerate([(1.0, False), (9.0, True), (2.0, False)]):
        broker.handle(EpisodeArrived(summary(i, starts[i], u, success)))
    # [1, 9, 2, 5]: threshold 2, so 5 asks; the most uncertain start, 9, was solved.
    broker.handle(EpisodeArrived(summary(3, starts[3], 5.0)))
    assert sorted(broker.dispatcher.pending) == ["q0001"]
    np.testing.assert_array_equal(broker.dispatcher.pending["q0001"].feature, starts[3])


@pytest.mark.parametrize("method", ["sac-lfd", "sac"])
def test_demo_then_train_asks_for_the_whole_budget_at_start_and_sac_for_nothing(
    tmp_path: Path, method: str
):
    config = TrainConfig(task="nav-1", method=method, demo_budget=3, history=4, seed=5)
    runtime = ServiceRuntime(ServiceOptions(run="upfront"), role="broker", ident="0")
    broker = Broker(runtime, config, tmp_path, request_timeout=30.0)
    runtime.stopping.set()  # serve() issues the up-front queries, then returns at once
    broker.serve()
    for i in range(10):
        broker.handle(EpisodeArrived(summary(i, FEATURE, 1.0 + i)))
    pending = broker.dispatcher.pending
    if method == "sac":
        assert not pending and broker.dispatcher.remaining == 0
        return
    assert sorted(pending) == ["u0000", "u0001", "u0002"] and broker.dispatcher.remaining == 0
    expected = upfront_demo_starts(config, broker.task)  # the inline trainer's starts
    for i, start in enumerate(expected):
        np.testing.assert_array_equal(pending[f"u{i:04d}"].feature, start)
    assert len(broker_state(tmp_path)["pending"]) == 3


# --------------------------------------------------------------------------- processes


class Processes:
    """Service processes of a test; each logs to a file; all are stopped at the end."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with (self.logs / f"{name}.log").open("wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", *args], cwd=ROOT, stdout=log, stderr=log, env=env
            )
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def logs_text(self) -> str:
        return "\n".join(f"--- {name}\n{self.log(name)[-3000:]}" for name in self.procs)

    def wait_for(self, what: str, check: Callable[[], Any], timeout: float = 60.0) -> Any:
        """``check()``'s first truthy value; a broker that exits fails it at once.

        Only brokers: a test kills a worker on purpose. Either failure shows every log.
        """
        brokers = {name: p for name, p in self.procs.items() if name.startswith("broker")}
        return wait_for(what, check, timeout, every=0.05, alive=brokers, log=self.logs_text)

    def stop_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    procs = Processes(tmp_path)
    yield procs
    procs.stop_all()


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    """The hub of the test's run: a listening peer here; every service is its client."""
    endpoint = loopback_endpoint()
    session = open_session(BusConfig.hub(endpoint))
    yield session, endpoint
    session.close()


class Learner:
    """Plays the learner's part: store each demo durably, then ack it (copies as duplicates)."""

    def __init__(self, session: zenoh.Session, keys: Keys, store: DemoStore):
        self.store = store
        self.copies: list[Demo] = []
        self.events: list[tuple[str, str]] = []  # ("ack", query id), in order, with Spy's
        self.lock = threading.Lock()
        rejected = RejectCounter("test-learner", registry=CollectorRegistry())
        self.acks = publisher(session, keys.demo_ack, reliable=True)
        self.sub = subscribe(session, keys.demo_answer, Demo, self.on_demo, rejected)

    def on_demo(self, demo: Demo) -> None:
        added = self.store.add(demo.query_id, demo.trajectory, 0, demo.worker_id, demo.meta)
        with self.lock:
            self.copies.append(demo)
            self.events.append(("ack", demo.query_id))
        self.acks.send(DemoAck(query_id=demo.query_id, stored=True, duplicate=not added))

    def close(self) -> None:
        self.sub.undeclare()
        self.acks.close()


class Spy:
    """Every DemoRequest the broker sends, to any worker, as (worker, query id, attempt)."""

    def __init__(self, session: zenoh.Session, keys: Keys, learner: Learner):
        self.learner = learner
        self.requests: list[tuple[str, str, int]] = []
        self.sub = session.declare_subscriber(f"{keys.root}/demo/request/*", self.on_sample)

    def on_sample(self, sample: zenoh.Sample) -> None:
        from services.messages import decode

        msg = decode(sample.payload.to_bytes(), DemoRequest)
        worker = str(sample.key_expr).rsplit("/", 1)[1]
        with self.learner.lock:
            self.requests.append((worker, msg.query_id, msg.attempt))
            self.learner.events.append((f"request:{worker}", msg.query_id))


def broker_state(run_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((run_dir / "broker_state.json").read_text())
    except (OSError, ValueError):
        return {}


def workers_seen(run_dir: Path, expected: set[str]) -> Callable[[], bool]:
    return lambda: set(broker_state(run_dir).get("workers", {})) == expected


def summary(i: int, phi: np.ndarray, uncertainty: float, success: bool = False) -> EpisodeSummary:
    return EpisodeSummary(
        actor_id="actor-0",
        episode=i,
        policy_version=0,
        phi=phi,
        uncertainty=uncertainty,
        episode_return=950.0 if success else -50.0,
        length=50,
        success=success,
        env_steps=50 * (i + 1),
    )


class Run:
    """One broker run: its config file, run dir, store, responder, spy and summary feed."""

    HISTORY = 4  # decisions from the 5th summary; rising uncertainties query each time

    def __init__(self, tmp_path: Path, hub: tuple[zenoh.Session, str], budget: int, name: str):
        self.session, self.endpoint = hub
        self.name = name
        self.keys = Keys(name)
        self.dir = tmp_path / "run"
        self.dir.mkdir()
        self.config = TrainConfig(
            task="nav-1", method="early", demo_budget=budget, history=self.HISTORY, r_query=0.25
        )
        self.config_file = tmp_path / "config.json"
        self.config_file.write_text(json.dumps(self.config.to_dict()))
        self.store = DemoStore(self.dir / "demos.sqlite")
        self.learner = Learner(self.session, self.keys, self.store)
        self.spy = Spy(self.session, self.keys, self.learner)
        self.starts = load_task("nav-1").sample_initial_states(np.random.default_rng(1), 40)
        self.fed = 0
        self.episodes = publisher(self.session, self.keys.episodes, reliable=True)
        self.metrics_port = free_port()

    def broker_args(self, request_timeout: float) -> list[str]:
        return [
            "services.query_broker",
            *("--run", self.name, "--config", str(self.config_file), "--run-dir", str(self.dir)),
            *("--connect", self.endpoint, "--metrics-port", str(self.metrics_port)),
            *("--request-timeout", str(request_timeout)),
        ]

    def worker_args(self, worker_id: str, min_seconds: float = 0.0) -> list[str]:
        return [
            "services.oracle",
            *("--kind", "rrt", "--run", self.name, "--config", str(self.config_file)),
            *("--worker-id", worker_id, "--connect", self.endpoint),
            *("--min-seconds", str(min_seconds)),
        ]

    def feed(self, n: int) -> None:
        """``n`` more summaries, each more uncertain than any before."""
        assert self.episodes.wait_matching(30.0)
        for _ in range(n):
            self.episodes.send(summary(self.fed, self.starts[self.fed], 1.0 + self.fed))
            self.fed += 1

    def queried(self, k: int) -> np.ndarray:
        """The start the ``k``-th query (from 1) asks for: the summary that triggered it."""
        return self.starts[self.HISTORY + k - 1]

    def rows(self) -> list[dict[str, str]]:
        path = self.dir / "queries.csv"
        return read_csv(path) if path.is_file() else []

    def close(self) -> None:
        self.spy.sub.undeclare()
        self.learner.close()
        self.episodes.close()
        self.store.close()


@pytest.fixture
def make_run(tmp_path: Path, hub: tuple[zenoh.Session, str]) -> Iterator[Callable[[int, str], Run]]:
    runs: list[Run] = []

    def make(budget: int, name: str) -> Run:
        runs.append(Run(tmp_path, hub, budget, name))
        return runs[-1]

    yield make
    for run in runs:
        run.close()


def test_uncertain_episodes_become_stored_demos_within_the_budget(
    make_run: Callable[[int, str], Run], processes: Processes
):
    run = make_run(3, "broker-run")
    processes.start("broker", *run.broker_args(request_timeout=60))
    processes.start("rrt-a", *run.worker_args("rrt-a"))
    processes.start("rrt-b", *run.worker_args("rrt-b"))
    processes.wait_for("both workers", workers_seen(run.dir, {"rrt-a", "rrt-b"}))

    run.feed(Run.HISTORY + 5)  # 3 queries, then the budget is spent
    processes.wait_for("3 rows", lambda: len(run.rows()) == 3)
    run.feed(3)  # more than uncertain enough: no budget left
    processes.wait_for(
        "every episode",
        lambda: metric(run.metrics_port, "early_broker_episodes_total") == 12,
    )

    demos = {d.query_id: d for d in run.store.load()}
    assert sorted(demos) == ["q0001", "q0002", "q0003"]
    rows = run.rows()
    assert list(rows[0]) == list(QUERIES_FIELDS)
    for row in rows:
        k = int(row["query_id"][1:])
        demo = demos[row["query_id"]].trajectory
        np.testing.assert_array_equal(demo.initial_state, run.queried(k))  # exactly phi
        assert demo.success and int(row["demo_length"]) == demo.length
        assert float(row["x"]) == pytest.approx(float(run.queried(k)[0]), abs=1e-4)
        assert float(row["trigger_uncertainty"]) > float(row["threshold"])
        assert float(row["uncertainty"]) == float(row["trigger_uncertainty"]) == Run.HISTORY + k
        assert row["worker_id"] == demos[row["query_id"]].source and row["attempts"] == "1"
        assert 0 < float(row["latency_seconds"]) < 60
        assert int(row["env_step"]) == 50 * (Run.HISTORY + k)
    # One request per query, and a worker got a new one only after its last was acked.
    with run.learner.lock:
        assert sorted(q for _, q, _ in run.spy.requests) == ["q0001", "q0002", "q0003"]
        events = list(run.learner.events)
    holding: dict[str, str | None] = {}
    for event, query_id in events:
        if event.startswith("request:"):
            worker = event.split(":", 1)[1]
            assert holding.get(worker) is None, events
            holding[worker] = query_id
        else:
            holding = {w: (None if q == query_id else q) for w, q in holding.items()}

    state = broker_state(run.dir)
    assert sorted(a["query_id"] for a in state["answered"]) == ["q0001", "q0002", "q0003"]
    assert state["pending"] == [] and state["rule"]["used"] == 3
    metrics = scrape(run.metrics_port)
    assert sample(metrics, "early_queries_issued_total") == 3
    assert sample(metrics, "early_queries_answered_total") == 3
    assert sample(metrics, "early_demo_budget_remaining") == 0
    assert sample(metrics, "early_queries_pending") == 0
    assert sample(metrics, "early_demonstrators_alive") == 2
    assert sample(metrics, "early_demo_latency_seconds_count") == 3
    assert sample(metrics, "early_query_resends_total", reason="timeout") == 0
    assert sample(metrics, "early_uncertainty_threshold") > 0


def test_a_worker_killed_mid_request_is_replaced_and_its_demo_is_stored_once(
    make_run: Callable[[int, str], Run], processes: Processes
):
    run = make_run(3, "fault-run")
    processes.start("broker", *run.broker_args(request_timeout=300))  # only the kill resends
    slow = processes.start("rrt-a", *run.worker_args("rrt-a", min_seconds=600))
    processes.start("rrt-b", *run.worker_args("rrt-b"))
    processes.wait_for("both workers", workers_seen(run.dir, {"rrt-a", "rrt-b"}))

    # The longest idle worker gets the next query, so a gets one of the first two
    # (b answers at once; a holds its answer for ten minutes).
    run.feed(Run.HISTORY)
    for k in (1, 2):
        run.feed(1)
        held = f"q{k:04d}"
        to = processes.wait_for(f"{held} sent", lambda q=held: sent_to(run, q))
        if to == "rrt-a":
            break
        processes.wait_for(f"{held} answered", lambda n=k: len(run.rows()) == n)
    assert to == "rrt-a" and not [c for c in run.learner.copies if c.query_id == held]

    slow.send_signal(signal.SIGKILL)
    slow.wait(timeout=10)
    processes.wait_for("the resend to b", lambda: ("rrt-b", held, 2) in run.spy.requests)
    processes.wait_for(f"{held} answered", lambda: len(run.rows()) == k)
    for n in range(k + 1, 4):  # b is the only one left
        run.feed(1)
        processes.wait_for(f"q{n:04d} answered", lambda n=n: len(run.rows()) == n)
    run.feed(2)  # the budget is spent

    demos = {d.query_id: d for d in run.store.load()}
    assert sorted(demos) == ["q0001", "q0002", "q0003"]  # each exactly once: ids are keys
    assert {d.source for d in demos.values()} == {"rrt-b"}
    np.testing.assert_array_equal(demos[held].trajectory.initial_state, run.queried(k))
    with run.learner.lock:
        assert {c.worker_id for c in run.learner.copies} == {"rrt-b"}
        assert [r for r in run.spy.requests if r[0] == "rrt-a"] == [("rrt-a", held, 1)]
    rows = {row["query_id"]: row for row in run.rows()}
    assert sorted(rows) == sorted(demos)
    for query_id, row in rows.items():
        assert row["worker_id"] == "rrt-b"
        assert row["attempts"] == ("2" if query_id == held else "1")
    state = broker_state(run.dir)
    assert len(state["answered"]) == len(demos) == run.config.demo_budget
    assert state["pending"] == [] and set(state["workers"]) == {"rrt-b"}
    metrics = scrape(run.metrics_port)
    assert sample(metrics, "early_query_resends_total", reason="worker_lost") == 1
    assert sample(metrics, "early_query_resends_total", reason="timeout") == 0
    assert sample(metrics, "early_queries_answered_total") == 3
    assert sample(metrics, "early_queries_issued_total") == 3
    assert sample(metrics, "early_demonstrators_alive") == 1


def sent_to(run: Run, query_id: str) -> str | None:
    """The worker the first request for ``query_id`` went to, if it went yet."""
    with run.learner.lock:
        return next((w for w, q, _ in run.spy.requests if q == query_id), None)
