"""The learner service: flow control alone, then a real run with two actors, demos and faults.

The first tests drive the pure :class:`FlowControl`. The rest share one short run:
``python -m services.learner`` and two ``python -m services.actor`` as processes,
all clients of a hub session opened here. While it runs the test sends a real
RRT* demo (twice), malformed transitions, and SIGKILLs an actor; then it checks
the run directory. Waits poll with generous deadlines: the machine is shared.

    .venv/bin/python -m pytest tests/test_learner_service.py -q
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from prometheus_client import CollectorRegistry

from early.config import TrainConfig
from early.demo_store import DemoStore
from early.envs import load_task
from early.oracle import RRTStarOracle
from early.run_dir import read_csv
from services.bus import (
    BusConfig,
    Keys,
    RejectCounter,
    ReliableSender,
    declare_alive,
    free_port,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
)
from services.learner.arrivals import Arrivals
from services.learner.events import EpisodeTrained
from services.learner.flow import FlowControl
from services.learner.forms import TaskLoadForms
from services.learner.intake import Intake
from services.learner.metrics import LearnerMetrics
from services.learner.service import IDLE_WAIT
from services.learner.weights import tensor_parts
from services.messages import (
    TLX_SCALES,
    Credit,
    Demo,
    DemoAck,
    DemoRequest,
    LearnerStatus,
    TaskLoad,
    TransitionBatch,
    Weights,
    encode,
)
from support import Inbox, metric, wait_for

ROOT = Path(__file__).resolve().parents[1]
STEPS, EVAL_EVERY, BATCH, WINDOW = 1500, 500, 128, 400
RUN_TIMEOUT = 150.0  # seconds for the whole run on a loaded two-core machine


# --------------------------------------------------------------------------- flow control


def test_an_actor_never_gets_more_than_the_window_past_what_was_trained_on():
    flow = FlowControl(total_steps=100_000, window=300)
    flow.join("a")
    assert flow.grants(backlog=0) == {"a": 300}
    count = flow.arrived("a", seq=0, env_steps=120, steps=120)
    assert flow.grants(backlog=120) == {"a": 300}  # arrived, not trained on: no more
    assert count is not None
    flow.consumed("a", count)
    assert flow.grants(backlog=0) == {"a": 420}
    flow.arrived("a", seq=1, env_steps=420, steps=300)
    assert flow.grants(backlog=301) == {"a": 420}  # the backlog is over the window


def test_lost_batches_are_counted_and_do_not_shrink_the_window():
    flow = FlowControl(total_steps=100_000, window=300)
    flow.join("a")
    flow.grants(backlog=0)
    flow.consumed("a", flow.arrived("a", seq=0, env_steps=100, steps=100) or 0)
    # seq 1 (100 steps) is lost; seq 2 says the actor is at 250
    flow.consumed("a", flow.arrived("a", seq=2, env_steps=250, steps=50) or 0)
    assert flow.lost_batches == 1
    assert flow.grants(backlog=0) == {"a": 550}


def test_a_resent_batch_is_dropped_as_a_copy():
    flow = FlowControl(total_steps=100_000, window=32)
    flow.join("a")
    assert flow.arrived("a", seq=0, env_steps=16, steps=16) == 16
    assert flow.arrived("a", seq=0, env_steps=16, steps=16) is None  # the actor resent it
    assert (flow.received, flow.duplicates, flow.lost_batches) == (16, 1, 0)


def test_a_lost_last_batch_is_written_off_from_its_summary():
    flow = FlowControl(total_steps=100_000, window=300, loss_timeout=1.0)
    flow.join("a")
    flow.grants(backlog=0)
    flow.reported("a", last_batch=0, env_steps=200, now=10.0)  # its batch never comes
    assert flow.grants(backlog=0, now=10.5) == {"a": 300}
    assert flow.grants(backlog=0, now=11.0) == {"a": 500}
    assert flow.lost_batches == 1


def test_the_budget_is_shared_and_never_overspent():
    flow = FlowControl(total_steps=500, window=400)
    for actor in "ab":
        flow.join(actor)
    # a takes 400 of the 500, b the other 100
    assert flow.grants(backlog=0) == {"a": 400, "b": 100}
    flow.consumed("a", flow.arrived("a", seq=0, env_steps=380, steps=380) or 0)
    # 380 arrived, 20 more granted to a and 100 to b: nothing left to grant
    assert flow.grants(backlog=0) == {"a": 400, "b": 100}
    flow.leave("b")  # b's credit goes back to the pool
    assert flow.outstanding == 20
    assert flow.grants(backlog=0) == {"a": 500}


def test_a_window_under_one_step_is_refused():
    with pytest.raises(ValueError, match="at least one env step"):
        FlowControl(total_steps=1000, window=0)


def test_a_demo_longer_than_the_tasks_episodes_is_refused_before_it_is_stored():
    """The codec bounds a demo by MAX_EPISODE_STEPS; the learner, which knows the task,
    refuses one past its max_steps (stored=False: the sender stops resending)."""
    task = load_task("nav-1")
    stored: list[str] = []
    acks: list[DemoAck] = []
    rejected = RejectCounter("learner", registry=CollectorRegistry())
    learner = SimpleNamespace(
        task=task,
        store_demo=lambda query_id, *args, **kwargs: stored.append(query_id) or True,
        has_demo=lambda query_id: query_id in stored,
    )
    # The intake alone, without a bus or a run.
    intake = Intake(
        learner,  # type: ignore[arg-type]
        LearnerMetrics(CollectorRegistry()),
        acks=SimpleNamespace(send=acks.append),  # type: ignore[arg-type]
        rejected=rejected,
        issued={"q-long", "q-full"},
    )

    def demo(query_id: str, steps: int) -> Demo:
        return Demo(
            query_id=query_id,
            worker_id="rrt-0",
            observations=np.ones((steps + 1, 4), np.float32),
            actions=np.zeros((steps, 2), np.float32),
            rewards=np.full(steps, -1.0, np.float32),
            terminated=False,
            truncated=True,
        )

    intake.on_demo(demo("q-long", task.max_steps + 1))
    intake.on_demo(demo("q-full", task.max_steps))
    assert stored == ["q-full"]
    assert [(a.query_id, a.stored) for a in acks] == [("q-long", False), ("q-full", True)]
    assert rejected.count("demo", "too_long") == 1


def one_batch(actor_id: str, seq: int, steps: int, episode_end: bool) -> TransitionBatch:
    return TransitionBatch(
        actor_id=actor_id,
        seq=seq,
        policy_version=0,
        obs=np.ones((steps, 4), np.float32),
        actions=np.zeros((steps, 2), np.float32),
        rewards=np.full(steps, -1.0, np.float32),
        next_obs=np.ones((steps, 4), np.float32),
        terminated=np.zeros(steps, np.float32),
        env_steps=16 * (seq + 1),
        episode_end=episode_end,
    )


def test_arrivals_credit_a_trained_batch_and_name_the_critics_of_an_ended_episode():
    sent: dict[str, list[Credit]] = {}
    closed: list[str] = []

    def open_credit(actor_id: str) -> Any:
        return SimpleNamespace(
            send=sent.setdefault(actor_id, []).append, close=lambda: closed.append(actor_id)
        )

    metrics = LearnerMetrics(CollectorRegistry())
    arrivals = Arrivals(FlowControl(total_steps=1000, window=16), metrics, open_credit)
    assert arrivals.join("a") and not arrivals.join("a")
    arrivals.send_credit(env_step=0, now=0.0)
    assert [c.grant for c in sent["a"]] == [16]
    arrivals.arrived(one_batch("a", seq=0, steps=16, episode_end=False))
    arrivals.arrived(one_batch("a", seq=0, steps=16, episode_end=False))  # a resent copy
    assert arrivals.backlog_steps() == 16 and not arrivals.idle
    assert arrivals.next().seq == 0 and arrivals.finish() is None  # the episode goes on
    arrivals.arrived(one_batch("a", seq=1, steps=16, episode_end=True))
    arrivals.next()
    assert arrivals.finish() == EpisodeTrained("a") and arrivals.idle
    arrivals.score_with("a", critics=7)
    arrivals.send_credit(env_step=32, now=0.1)  # not a re-send: only what changed goes
    last = sent["a"][-1]
    assert (last.grant, last.consumed, last.critics, len(sent["a"])) == (48, 32, 7, 2)
    arrivals.leave("a")
    assert closed == ["a"] and arrivals.flow.duplicates == 1


def test_a_form_is_written_once_and_every_copy_acked():
    rows: list[dict[str, Any]] = []
    acks: list[DemoAck] = []
    learner = SimpleNamespace(add_task_load=rows.append)
    forms = TaskLoadForms(learner, SimpleNamespace(send=acks.append))  # type: ignore[arg-type]
    forms.on_teacher("teacher", "station-0", alive=True)
    assert forms.open_sessions() == ["station-0"]
    scales = dict.fromkeys(TLX_SCALES, 3)
    form = TaskLoad(
        query_id="tlx-1", station_id="station-0", session_seconds=60.0, demos=2, **scales
    )
    forms.on_task_load(form)
    forms.on_task_load(form)  # a resent copy
    assert [row["station_id"] for row in rows] == ["station-0"] and rows[0]["mental"] == 3
    assert [a.query_id for a in acks] == ["tlx-1", "tlx-1"]
    assert forms.open_sessions() == []  # its form came: nothing to wait for
    forms.wait(seconds=30.0, stopping=threading.Event(), tick=lambda: None)  # returns at once


# --------------------------------------------------------------------------- the service


@dataclass
class Service:
    name: str
    process: subprocess.Popen
    log: Path
    metrics_port: int

    def tail(self) -> str:
        return self.log.read_text()[-3000:] if self.log.exists() else ""


@dataclass
class Cluster:
    hub: zenoh.Session
    keys: Keys
    config: TrainConfig
    run_dir: Path
    services: dict[str, Service]
    statuses: Inbox
    rejected: RejectCounter
    killed: list[str] = field(default_factory=list)

    def wait_done(self) -> LearnerStatus:
        learner = self.services["learner"]
        try:
            done = self.statuses.wait_for(lambda s: s.done, RUN_TIMEOUT)
        except AssertionError:
            pytest.fail(f"no done status; learner log:\n{learner.tail()}")
        assert learner.process.wait(timeout=60) == 0, learner.tail()
        return done


def spawn(module: str, args: list[str], log: Path, tmp: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "EARLY_TORCH_THREADS": "1",
        "XDG_CACHE_HOME": str(tmp / "cache"),
        "PYTHONUNBUFFERED": "1",
    }
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", module, *args],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


@dataclass
class LoopbackHub:
    """A hub session on a free loopback port, and what a test needs to start services on it."""

    hub: zenoh.Session
    endpoint: str
    keys: Keys
    rejected: RejectCounter
    tmp: Path

    def service_args(self, config: TrainConfig) -> list[str]:
        """The arguments every service of the run takes: its name, config file and hub."""
        config_path = self.tmp / "train_config.json"
        config_path.write_text(json.dumps(config.to_dict()))
        return ["--run", self.keys.run, "--config", str(config_path), "--connect", self.endpoint]

    def inbox(self, key: str, kind: type) -> Inbox:
        """Every message of ``kind`` that arrives on ``key`` from now on."""
        messages = Inbox()
        subscribe(self.hub, key, kind, messages, self.rejected)
        return messages


@contextmanager
def loopback_hub(tmp: Path, run: str) -> Iterator[LoopbackHub]:
    endpoint = loopback_endpoint()
    hub = open_session(BusConfig.hub(endpoint))
    rejected = RejectCounter("test", registry=CollectorRegistry())
    try:
        yield LoopbackHub(hub, endpoint, Keys(run), rejected, tmp)
    finally:
        hub.close()  # also undeclares the inboxes' subscribers


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    tmp = tmp_path_factory.mktemp("learner")
    config = TrainConfig(
        task="nav-1",
        method="sac",
        steps=STEPS,
        eval_every=EVAL_EVERY,
        eval_episodes=20,
        seed=0,
        random_steps=300,
    )
    run_dir = tmp / "run"
    services: dict[str, Service] = {}
    with loopback_hub(tmp, "learner-test") as net:
        statuses = net.inbox(net.keys.status, LearnerStatus)
        common = net.service_args(config)

        def start(name: str, module: str, *args: str) -> None:
            port = free_port()
            log = tmp / f"{name}.log"
            process = spawn(module, [*common, "--metrics-port", str(port), *args], log, tmp)
            services[name] = Service(name, process, log, port)

        try:
            start("learner", "services.learner", "--run-dir", str(run_dir), "--window", str(WINDOW))
            for actor in ("a0", "a1"):
                start(actor, "services.actor", "--actor-id", actor)
            yield Cluster(net.hub, net.keys, config, run_dir, services, statuses, net.rejected)
        finally:
            for service in services.values():
                stop(service.process)


def running(cluster: Cluster) -> LearnerStatus:
    """The learner's first status: it is up and training (and not done yet)."""
    learner = cluster.services["learner"]
    try:
        status = cluster.statuses.wait_for(lambda s: True, RUN_TIMEOUT)
    except AssertionError:
        pytest.fail(f"the learner sent no status; its log:\n{learner.tail()}")
    assert not any(s.done for s in cluster.statuses.items), "the run ended too soon to test"
    return status


def test_a_demo_is_stored_before_its_ack_and_learned_once(cluster: Cluster):
    running(cluster)
    task = load_task(cluster.config.task)
    start = task.sample_initial_states(np.random.default_rng(5), 1)[0]
    trajectory = RRTStarOracle(task, cluster.config.oracle).demonstrate(start)
    sender = ReliableSender(
        cluster.hub, cluster.keys.demo_answer, cluster.keys.demo_ack, cluster.rejected, 2.0, 10
    )
    # The learner stores demos only for query ids a request carried, as the broker's do.
    requests = publisher(cluster.hub, cluster.keys.demo_request("rrt-test"), reliable=True)
    try:
        assert requests.wait_matching(30.0)
        requests.send(
            DemoRequest(
                query_id="q-test-1",
                feature=start.astype(np.float32),
                attempt=1,
                issued_at=time.time(),
                deadline=time.time() + 60.0,
                env_step=0,
            )
        )
        assert sender.wait_matching(30.0)  # so the first copy counts: see test_bus's settle
        demo = Demo.from_trajectory("q-test-1", "rrt-test", trajectory, {"planner": "rrt*"})
        first = sender.send(demo)
        assert first.ack.stored and not first.ack.duplicate
        again = sender.send(demo)
        assert again.ack.stored and again.ack.duplicate
    finally:
        sender.close()
        requests.close()
    # Stored before the ack: the file already holds it, exactly once.
    store = DemoStore(cluster.run_dir / "demos.sqlite")
    try:
        assert [d.query_id for d in store.load()] == ["q-test-1"]
        assert store.load()[0].trajectory.length == trajectory.length
    finally:
        store.close()
    cluster.statuses.wait_for(lambda s: s.demos_used == 1, 30.0)
    port = cluster.services["learner"].metrics_port
    assert metric(port, "early_learner_demos_total") == 1
    assert metric(port, "early_learner_demos_duplicate_total") == 1
    assert metric(port, "early_learner_demo_store_seconds_count") == 1  # the copy is not written
    rejected = {"service": "learner", "kind": "demo", "reason": "duplicate"}
    assert metric(port, "early_rejected_messages_total", **rejected) == 1
    wait_for(
        "the demo in the demo buffer",
        lambda: metric(port, "early_learner_replay_demo_size") == trajectory.length,
        10.0,
        every=0.2,
    )


def nan_batch() -> bytes:
    """A well-formed transitions message whose rewards are NaN (encode refuses to make one)."""
    batch = TransitionBatch(
        actor_id="intruder",
        seq=0,
        policy_version=0,
        obs=np.ones((3, 4), np.float32),
        actions=np.zeros((3, 2), np.float32),
        rewards=np.zeros(3, np.float32),
        next_obs=np.ones((3, 4), np.float32),
        terminated=np.zeros(3, np.float32),
    )
    wire = msgpack.unpackb(encode(batch))
    wire["rewards"]["data"] = np.full(3, np.nan, np.float32).tobytes()
    return msgpack.packb(wire, use_bin_type=True)


def test_malformed_transitions_are_counted_and_dropped(cluster: Cluster):
    running(cluster)
    out = publisher(cluster.hub, cluster.keys.transitions, reliable=True)
    try:
        assert out.wait_matching(30.0)  # a put before the route is there reaches no one
        out.put(b"\xc1 not msgpack at all")
        out.put(nan_batch())
    finally:
        out.close()
    port = cluster.services["learner"].metrics_port
    labels = {"service": "learner", "kind": "transitions"}

    def counted() -> bool:
        return (
            metric(port, "early_rejected_messages_total", reason="not_msgpack", **labels) == 1
            and metric(port, "early_rejected_messages_total", reason="not_finite", **labels) == 1
        )

    wait_for("the rejected-messages counter", counted, 15.0, every=0.2)


def test_actors_stay_within_the_window_of_what_the_learner_trained_on(cluster: Cluster):
    running(cluster)
    learner, actor = cluster.services["learner"].metrics_port, cluster.services["a0"].metrics_port
    for _ in range(10):
        # The actor first: what the learner has consumed only grows, so this order is safe.
        steps = metric(actor, "early_actor_env_steps_total")
        consumed = metric(learner, "early_learner_consumed_steps")
        assert steps <= consumed + WINDOW, (steps, consumed)
        time.sleep(0.2)


def test_the_run_survives_a_killed_actor(cluster: Cluster):
    status = cluster.statuses.wait_for(lambda s: s.env_step >= 400 or s.done, RUN_TIMEOUT)
    assert not status.done, "the run ended before an actor could be killed"
    victim = cluster.services["a1"].process
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=10)
    cluster.killed.append("a1")
    cluster.wait_done()
    survivor = cluster.services["a0"]
    assert survivor.process.wait(timeout=30) == 0, survivor.tail()  # it exits on done


def test_the_run_directory_holds_every_file(cluster: Cluster):
    done = cluster.wait_done()
    run = cluster.run_dir
    for name in ("config.json", "metrics.csv", "summary.json", "policy.pt", "demos.sqlite"):
        assert (run / name).is_file(), name
    assert json.loads((run / "config.json").read_text())["mode"] == "distributed"
    summary = json.loads((run / "summary.json").read_text())
    assert STEPS <= summary["env_steps"] <= STEPS + 2 * load_task("nav-1").max_steps
    # The inline count: one update per env step from the step the buffer first holds a batch.
    assert summary["updates"] == summary["env_steps"] - BATCH + 1
    assert summary["status"] == "completed" and summary["mode"] == "distributed"
    assert summary["demos_used"] == done.demos_used
    rows = read_csv(run / "metrics.csv")
    marks = [int(r["env_step"]) for r in rows]
    assert len(marks) == STEPS // EVAL_EVERY and marks == sorted(marks)
    for i, mark in enumerate(marks, start=1):
        assert i * EVAL_EVERY <= mark < i * EVAL_EVERY + load_task("nav-1").max_steps
    assert done.env_step == summary["env_steps"] and done.updates == summary["updates"]


# --------------------------------------------------------------------------- lockstep


def one_step_batch(
    actor_id: str, step: int, rng: np.random.Generator, episode_end: bool = False
) -> TransitionBatch:
    """The ``step``-th env step of a played actor: a random move that goes nowhere."""
    obs = rng.uniform(1, 19, (1, 4)).astype(np.float32)
    return TransitionBatch(
        actor_id=actor_id,
        seq=step - 1,
        policy_version=0,
        obs=obs,
        actions=rng.uniform(-1, 1, (1, 2)).astype(np.float32),
        rewards=np.full(1, -1.0, np.float32),
        next_obs=obs,
        terminated=np.zeros(1, np.float32),
        env_steps=step,
        episode_end=episode_end,
    )


@dataclass
class PlayedActor:
    """A learner in lockstep with an actor the test plays, one env step per batch."""

    net: LoopbackHub
    credits: Inbox
    weights: Inbox
    rng: np.random.Generator
    batches: Any
    actor_id: str = "played"

    def step(self, step: int, episode_end: bool = False) -> Credit:
        """Send the ``step``-th env step and wait for the credit of the next one."""
        self.batches.put(encode(one_step_batch(self.actor_id, step, self.rng, episode_end)))
        return self.credits.wait_for(lambda c: c.grant > step, 30.0)

    def version(self) -> int:
        """The newest weights version the learner has published (one per update)."""
        return max(w.policy_version for w in self.weights.snapshot())


@contextmanager
def played_actor(tmp_path: Path, run: str, *learner_args: str) -> Iterator[PlayedActor]:
    """A learner at ``--window 1`` (and ``learner_args``) that has granted the first step."""
    config = TrainConfig(
        task="nav-1", method="sac", steps=100_000, eval_every=100_000, eval_episodes=20
    )
    with loopback_hub(tmp_path, run) as net:
        played = PlayedActor(
            net,
            credits=net.inbox(net.keys.credit("played"), Credit),
            weights=net.inbox(net.keys.weights, Weights),
            rng=np.random.default_rng(0),
            batches=publisher(net.hub, net.keys.transitions, reliable=False),  # as actors send
        )
        statuses = net.inbox(net.keys.status, LearnerStatus)
        args = [*net.service_args(config), "--metrics-port", str(free_port())]
        args += ["--run-dir", str(tmp_path / "run"), "--window", "1", *learner_args]
        token = declare_alive(net.hub, net.keys, "actor", played.actor_id)
        log = tmp_path / "l.log"
        learner = spawn("services.learner", args, log, tmp_path)
        try:
            assert statuses.wait(1, RUN_TIMEOUT), log.read_text()[-3000:]
            played.credits.wait_for(lambda c: c.grant >= 1, RUN_TIMEOUT)
            yield played
        finally:
            del token
            stop(learner)


def test_a_one_step_window_gets_its_credit_without_the_idle_wait(tmp_path: Path):
    """At ``--window 1`` an actor waits for the learner after every step, so the credit a
    finished batch earns must go out at once, not after the learner's idle wait.

    The test plays the actor: one step per batch, then it waits for the next grant.
    Once the buffer holds a batch, each round trip includes one SAC update.
    """
    round_trips: list[float] = []
    with played_actor(tmp_path, "lockstep-test") as actor:
        for step in range(1, BATCH + 100):
            sent = time.perf_counter()
            actor.step(step)
            round_trips.append(time.perf_counter() - sent)
    updating = sorted(round_trips[BATCH:])  # the steps that each brought an update
    median = updating[len(updating) // 2]
    print(f"median round trip with an update: {median * 1000:.1f} ms")
    assert median < IDLE_WAIT, f"median round trip {median * 1000:.0f} ms"


@pytest.mark.parametrize("ahead", [0, 1])
def test_the_learner_trains_ahead_only_on_steps_it_granted(tmp_path: Path, ahead: int):
    """``--train-ahead 1``: once a step is granted, its update runs before the step
    arrives; one update, never more (the actor holds one step of credit). At 0 the
    learner waits for the step. Weights go out after every update, so their version
    counts the updates: inline's after ``s`` steps are ``s - BATCH + 1``.
    """

    def inline_updates(steps: int) -> int:
        return max(0, steps - BATCH + 1)

    with played_actor(tmp_path, f"ahead-{ahead}-test", "--train-ahead", str(ahead)) as actor:
        for step in range(1, BATCH + 8):
            actor.step(step)  # now granted step + 1
            # Before the buffer holds a batch, no update can run, ahead or not.
            expected = inline_updates(step + ahead) if step >= BATCH else 0
            if step < BATCH - 3:
                continue
            actor.weights.wait_for(lambda w, e=expected: w.policy_version >= e, 30.0)
            time.sleep(0.3)  # time for an update it should not run
            assert actor.version() == expected, f"after step {step}"


def test_the_policy_goes_out_after_every_update_and_the_critics_at_episode_ends(
    tmp_path: Path,
):
    """Every update's weights carry the policy alone; once the learner has trained on an
    episode's last batch it sends the critics, and then the credit that says so and
    names their version (the actor may handle that credit first)."""
    end = BATCH + 3
    with played_actor(tmp_path, "critics-test", "--train-ahead", "0") as actor:
        for step in range(1, end):
            assert actor.step(step).critics == -1  # no episode trained on yet
        credit = actor.step(end, episode_end=True)
        assert credit.consumed == end
        critics = actor.weights.wait_for(
            lambda w: w.policy_version > 0 and "critic" in tensor_parts(w.tensors), 10.0
        )
        sent = actor.weights.snapshot()
    assert credit.critics == critics.policy_version
    assert critics.policy_version == end - BATCH + 1  # the updates inline did by then
    assert tensor_parts(critics.tensors) == {"critic"}
    policies = [w for w in sent if w.policy_version > 0 and w is not critics]
    assert [w.policy_version for w in policies] == list(range(1, end - BATCH + 2))
    assert all(tensor_parts(w.tensors) == {"actor"} for w in policies)
