"""The bus: message codec and checks, and real zenoh sessions on loopback.

Every session is opened through the ``bus`` fixture on a free port and closed at
the end of its test; waits are events with timeouts, not sleeps.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from prometheus_client import CollectorRegistry

import early.envs
from early.demo_store import DemoStore
from early.envs import load_task
from services.bus import (
    BusConfig,
    DeliveryFailed,
    Keys,
    Publisher,
    RejectCounter,
    ReliableSender,
    declare_alive,
    declare_demonstrator,
    ephemeral_ports,
    free_port,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
    watch_alive,
    watch_demonstrators,
)
from services.messages import (
    MAX_COUNT,
    MAX_EPISODE_STEPS,
    MAX_META,
    MAX_TEXT,
    BadMessage,
    BrokerStatus,
    Credit,
    Demo,
    DemoAck,
    DemoRequest,
    EpisodeSummary,
    Message,
    TransitionBatch,
    Weights,
    decode,
    encode,
)
from services.roles import DEMONSTRATOR, PERSON, PLANNER
from services.seal import MAX_AGE_SECONDS, Seal, new_sender_id
from support import Inbox

WAIT = 5.0  # seconds: the bound on any one wait; loopback needs milliseconds
rng = np.random.default_rng(0)


def examples() -> list[Message]:
    """One of each message type, with arrays that are not all zeros."""
    f32 = np.float32
    return [
        TransitionBatch(
            actor_id="actor-0",
            seq=3,
            policy_version=7,
            obs=rng.random((5, 4), dtype=f32),
            actions=rng.uniform(-1, 1, (5, 2)).astype(f32),
            rewards=-np.ones(5, f32),
            next_obs=rng.random((5, 4), dtype=f32),
            terminated=np.array([0, 0, 0, 0, 1], f32),
        ),
        EpisodeSummary(
            actor_id="actor-1",
            episode=12,
            policy_version=7,
            phi=np.array([4, 5, 10, 16], f32),
            uncertainty=0.25,
            episode_return=-37.0,
            length=38,
            success=True,
            env_steps=4200,
        ),
        Weights(
            policy_version=8,
            tensors={
                "body.0.weight": rng.random((256, 4), dtype=f32),
                "body.0.bias": rng.random(256, dtype=f32),
                "obs_scale": np.full(4, 0.05, f32),
                "big": rng.random((1024, 1024), dtype=f32),  # 4 MiB: zenoh fragments it
            },
        ),
        DemoRequest(
            query_id="q0007",
            feature=np.array([1, 2, 3, 4], f32),
            attempt=2,
            issued_at=time.time(),
            deadline=time.time() + 60,
            env_step=4200,
        ),
        demo("q0007"),
        DemoAck(query_id="q0007", stored=True, duplicate=False),
        Credit(actor_id="actor-0", grant=5000, env_step=4100),
        BROKER_STATUS,
    ]


BROKER_STATUS = BrokerStatus(
    history=np.array([[1, 2, 3, 4], [5, 6, 7, 8]], np.float32),
    uncertainties=np.array([0.5, 0.25], np.float32),
    threshold=0.4,
    answered=3,
    pending=2,
    budget=60,
    demonstrators=1,
    held_queries=["q0004", "q0005"],
    held_by=["rrt-0", ""],
    held_seconds=np.array([2.5, -1.0], np.float32),
    pending_seconds=np.array([3.0, 0.5], np.float32),
    attempts=np.array([1, 0], np.float32),
)


def demo(query_id: str, steps: int = 3) -> Demo:
    obs = np.cumsum(np.ones((steps + 1, 4), np.float32), axis=0)
    return Demo(
        query_id=query_id,
        worker_id="rrt-0",
        observations=obs,
        actions=np.full((steps, 2), 0.5, np.float32),
        rewards=np.array([-1.0] * (steps - 1) + [100.0], np.float32),
        terminated=True,
        truncated=False,
        meta={"planning_seconds": 0.8, "nodes": 311, "planner": "rrt*"},
    )


def assert_same(a: Message, b: Message) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert y.dtype == x.dtype and y.shape == x.shape, f.name
            np.testing.assert_array_equal(y, x, err_msg=f.name)
        elif f.name == "tensors":
            assert x.keys() == y.keys()
            for name in x:
                np.testing.assert_array_equal(y[name], x[name], err_msg=name)
        else:
            assert x == y and type(x) is type(y), f.name


@pytest.fixture
def bus() -> Iterator[Callable[[BusConfig], zenoh.Session]]:
    """Open sessions; every one is closed when the test ends."""
    opened: list[zenoh.Session] = []

    def open_(config: BusConfig) -> zenoh.Session:
        opened.append(open_session(config))
        return opened[-1]

    yield open_
    for session in opened:
        session.close()


@pytest.fixture
def pair(bus: Callable[[BusConfig], zenoh.Session]) -> tuple[zenoh.Session, zenoh.Session]:
    """Two peers on loopback: the first listens on a free port, the second connects to it."""
    endpoint = loopback_endpoint()
    return bus(BusConfig(listen=[endpoint])), bus(BusConfig(connect=[endpoint]))


@pytest.fixture
def rejected() -> RejectCounter:
    return RejectCounter("test", registry=CollectorRegistry())


keys = Keys("test-run")


# --------------------------------------------------------------------------- codec


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.KIND)
def test_every_message_round_trips_through_the_codec(msg: Message):
    assert_same(decode(encode(msg), type(msg)), msg)


def changed(msg: Message, **fields: Any) -> bytes:
    """The payload of ``msg`` with wire fields replaced (``None``: removed)."""
    wire = msgpack.unpackb(encode(msg))
    for name, value in fields.items():
        if value is None:
            del wire[name]
        else:
            wire[name] = value
    return packed(wire)


def packed(wire: Any) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


def arr(*shape: int, dtype: type = np.float32, fill: float = 0.0) -> dict[str, Any]:
    """An array as the wire carries it."""
    a = np.full(shape, fill, dtype)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


BATCH, SUMMARY, WEIGHTS, *_ = examples()
DEMO, ACK = demo("q1"), DemoAck(query_id="q1", stored=True, duplicate=False)
CREDIT = Credit(actor_id="actor-0", grant=5000, env_step=4100)
SMALL_WEIGHTS = Weights(policy_version=8, tensors={"actor.w": np.ones((2, 3), np.float32)})
LONG = MAX_EPISODE_STEPS + 1  # steps: longer than any episode


def rows(steps: int) -> dict[str, Any]:
    """The array fields of a transitions message of ``steps`` steps, as the wire has them."""
    return {
        "obs": arr(steps, 4),
        "actions": arr(steps, 2),
        "rewards": arr(steps),
        "next_obs": arr(steps, 4),
        "terminated": arr(steps),
    }


def tensor(shape: list[int], data: bytes = b"") -> dict[str, Any]:
    return {"tensors": {"actor.w": {"dtype": "<f4", "shape": shape, "data": data}}}


def deep(depth: int) -> bytes:
    """A msgpack list nested ``depth`` deep: ``str`` of it recurses past Python's limit."""
    return b"\x91" * depth + b"\xc0"


MALFORMED: list[tuple[str, type[Message], bytes, str]] = [
    ("garbage", Demo, b"\xc1\x00\xff garbage", "not_msgpack"),
    ("trailing bytes", DemoAck, encode(ACK) + b"x", "not_msgpack"),
    ("not a map", Demo, packed([1, 2, 3]), "bad_type"),
    ("wrong kind", Demo, encode(ACK), "wrong_kind"),
    ("no kind", Demo, changed(DEMO, kind=None), "missing_field"),
    ("wrong version", Demo, changed(DEMO, version=2), "bad_version"),
    ("missing field", Demo, changed(DEMO, worker_id=None), "missing_field"),
    ("unknown field", Demo, changed(DEMO, pickle="no"), "unknown_field"),
    ("int is bool", EpisodeSummary, changed(SUMMARY, length=True), "bad_type"),
    ("str for float", EpisodeSummary, changed(SUMMARY, uncertainty="0.1"), "bad_type"),
    ("array not a map", EpisodeSummary, changed(SUMMARY, phi=[1, 2, 3, 4]), "bad_type"),
    ("wrong shape", EpisodeSummary, changed(SUMMARY, phi=arr(5)), "bad_shape"),
    ("wrong rank", TransitionBatch, changed(BATCH, rewards=arr(5, 1)), "bad_shape"),
    ("N disagrees", TransitionBatch, changed(BATCH, actions=arr(4, 2)), "bad_shape"),
    ("T+1 disagrees", Demo, changed(DEMO, observations=arr(3, 4)), "bad_shape"),
    ("short data", EpisodeSummary, changed(SUMMARY, phi=arr(4) | {"data": b""}), "bad_shape"),
    ("wrong dtype", EpisodeSummary, changed(SUMMARY, phi=arr(4, dtype=np.float64)), "bad_dtype"),
    ("NaN in array", TransitionBatch, changed(BATCH, rewards=arr(5, fill=np.nan)), "not_finite"),
    ("inf scalar", EpisodeSummary, changed(SUMMARY, episode_return=-math.inf), "not_finite"),
    ("NaN in meta", Demo, changed(DEMO, meta={"x": math.nan}), "not_finite"),
    ("list in meta", Demo, changed(DEMO, meta={"x": [1]}), "bad_type"),
    ("inf in weights", Weights, changed(WEIGHTS, tensors={"w": arr(1, fill=np.inf)}), "not_finite"),
    ("oversize", Demo, bytes(Demo.MAX_BYTES + 1), "too_large"),
    # What would break a run once it is in is refused here, where it is counted.
    ("empty batch", TransitionBatch, changed(BATCH, **rows(0)), "bad_shape"),
    ("batch of a long episode", TransitionBatch, changed(BATCH, **rows(LONG)), "too_long"),
    (
        "demo of a long episode",
        Demo,
        changed(DEMO, observations=arr(LONG + 1, 4), actions=arr(LONG, 2), rewards=arr(LONG)),
        "too_long",
    ),
    ("terminated 0.5", TransitionBatch, changed(BATCH, terminated=arr(5, fill=0.5)), "bad_value"),
    ("terminal mid-batch", TransitionBatch, changed(BATCH, terminated=arr(5, fill=1)), "bad_value"),
    ("terminal, not an end", TransitionBatch, changed(BATCH, episode_end=False), "bad_value"),
    ("huge version", Weights, changed(SMALL_WEIGHTS, policy_version=2**63), "bad_value"),
    ("version past 2**53", Weights, changed(SMALL_WEIGHTS, policy_version=2**53), "bad_value"),
    ("negative seq", TransitionBatch, changed(BATCH, seq=-1), "bad_value"),
    ("grant past 2**53", Credit, changed(CREDIT, grant=MAX_COUNT + 1), "bad_value"),
    ("-2 for not said", Credit, changed(CREDIT, consumed=-2), "bad_value"),
    ("episode of 0 steps", EpisodeSummary, changed(SUMMARY, length=0), "bad_value"),
    ("human_seconds a str", Demo, changed(DEMO, meta={"human_seconds": "41"}), "bad_type"),
    ("human_seconds a bool", Demo, changed(DEMO, meta={"human_seconds": True}), "bad_type"),
    ("human_seconds < 0", Demo, changed(DEMO, meta={"human_seconds": -1.0}), "bad_value"),
    ("human_retries a float", Demo, changed(DEMO, meta={"human_retries": 1.5}), "bad_type"),
    (
        "meta too big",
        Demo,
        changed(DEMO, meta={f"k{i}": i for i in range(MAX_META + 1)}),
        "too_large",
    ),
    ("long id", DemoAck, changed(ACK, query_id="q" * (MAX_TEXT + 1)), "too_long"),
    ("65 dimensions", Weights, changed(SMALL_WEIGHTS, **tensor([1] * 65, bytes(4))), "bad_shape"),
    ("0 x 2**63", Weights, changed(SMALL_WEIGHTS, **tensor([0, 2**63])), "too_large"),
    ("0 x 2**64 - 1", Weights, changed(SMALL_WEIGHTS, **tensor([2**64 - 1, 0])), "too_large"),
    ("held list short", BrokerStatus, changed(BROKER_STATUS, held_by=["rrt-0"]), "bad_shape"),
    ("held id a number", BrokerStatus, changed(BROKER_STATUS, held_by=["rrt-0", 3]), "bad_type"),
    ("held not a list", BrokerStatus, changed(BROKER_STATUS, held_queries="q4"), "bad_type"),
    (
        "held id too long",
        BrokerStatus,
        changed(BROKER_STATUS, held_queries=["q4", "q" * (MAX_TEXT + 1)]),
        "too_long",
    ),
    ("deep kind", Demo, b"\x81\xa4kind" + deep(1000), "wrong_kind"),
    ("deep version", Demo, b"\x82\xa4kind\xa4demo\xa7version" + deep(1000), "bad_version"),
]


@pytest.mark.parametrize(
    ("payload", "expected", "reason"),
    [(payload, expected, reason) for _, expected, payload, reason in MALFORMED],
    ids=[case[0] for case in MALFORMED],
)
def test_malformed_payloads_are_refused_with_their_reason(
    payload: bytes, expected: type[Message], reason: str
):
    with pytest.raises(BadMessage) as refused:
        decode(payload, expected)
    assert refused.value.reason == reason, refused.value


def test_encode_is_lenient_about_numpy_scalars_and_float64_but_not_about_meaning():
    msg = Credit(actor_id="a", grant=np.int64(10), env_step=np.int32(3), sent_at=np.float32(2))
    assert decode(encode(msg), Credit).grant == 10
    as_f64 = dataclasses.replace(SUMMARY, phi=SUMMARY.phi.astype(np.float64))
    assert decode(encode(as_f64), EpisodeSummary).phi.dtype == np.float32
    with pytest.raises(BadMessage, match="not_finite"):
        encode(dataclasses.replace(SUMMARY, uncertainty=float("nan")))
    with pytest.raises(BadMessage, match="bad_type"):
        encode(dataclasses.replace(SUMMARY, length=3.7))


def test_size_limits_are_per_kind_and_can_be_overridden():
    payload = encode(WEIGHTS)  # a little over 4 MiB: fine for weights, too big for others
    assert len(payload) > 4 << 20
    decode(payload, Weights)
    with pytest.raises(BadMessage, match="too_large"):
        decode(payload, Weights, max_bytes=1 << 20)


def test_a_sender_learns_of_a_broken_message_before_the_network_does():
    empty = TransitionBatch(
        actor_id="a",
        seq=0,
        policy_version=0,
        **{name: np.zeros(a["shape"], np.float32) for name, a in rows(0).items()},
    )
    with pytest.raises(BadMessage, match="bad_shape"):
        encode(empty)
    with pytest.raises(BadMessage, match="bad_value"):
        encode(dataclasses.replace(SMALL_WEIGHTS, policy_version=MAX_COUNT + 1))
    # The bounds themselves pass, and -1 where a field means "not said".
    assert decode(encode(dataclasses.replace(CREDIT, grant=MAX_COUNT)), Credit).grant == MAX_COUNT
    marker = dataclasses.replace(SMALL_WEIGHTS, policy_version=-1)
    assert decode(encode(marker), Weights).policy_version == -1
    longest = demo("q2", steps=MAX_EPISODE_STEPS)
    assert len(decode(encode(longest), Demo).actions) == MAX_EPISODE_STEPS


def test_the_step_bound_is_above_every_tasks_episodes():
    """The codec cannot know the run's task; its bound must never refuse a real episode."""
    tasks = sorted((Path(early.envs.__file__).parent / "tasks").glob("*.toml"))
    assert tasks
    for path in tasks:
        assert load_task(path.stem).max_steps <= MAX_EPISODE_STEPS, path.stem


# --------------------------------------------------------------------------- pub / sub


def test_free_ports_are_distinct_bindable_and_below_the_ephemeral_range():
    """Outgoing connections draw from the ephemeral range; a picked port stays clear of it."""
    low, _ = ephemeral_ports()
    ports = [free_port() for _ in range(50)]
    assert len(set(ports)) == len(ports)
    assert all(port < low for port in ports)
    # Busy ports are never handed out: hold one and ask again.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", ports[0]))
        assert ports[0] not in [free_port() for _ in range(50)]
    for port in ports[:5]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
            server.bind(("127.0.0.1", port))


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.KIND)
def test_every_message_round_trips_over_pub_sub(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter, msg: Message
):
    sender, receiver = pair
    key = f"{keys.root}/roundtrip/{msg.KIND}"
    inbox = Inbox()
    subscribe(receiver, key, type(msg), inbox, rejected)
    reliable = not isinstance(msg, TransitionBatch)
    out = publisher(sender, key, reliable=reliable)
    assert out.wait_matching(WAIT)
    out.send(msg)
    # Send again until the first one arrives. Best-effort puts may be dropped by
    # design, and even a reliable put right after matching was once lost in CI:
    # matching is the publisher's view, and the route on the subscriber's side can
    # still be settling. Delivery itself is ReliableSender's job and is tested below;
    # this test is about each type surviving the wire.
    deadline = time.monotonic() + WAIT
    while not inbox.wait(1, timeout=0.5) and time.monotonic() < deadline:
        out.send(msg)
    assert inbox.wait(1, WAIT)
    assert_same(inbox.items[0], msg)


def test_bad_payloads_are_counted_and_dropped_and_the_subscriber_keeps_working(
    pair: tuple[zenoh.Session, zenoh.Session],
    rejected: RejectCounter,
    caplog: pytest.LogCaptureFixture,
):
    sender, receiver = pair
    inbox = Inbox()

    def handle(msg: EpisodeSummary) -> None:
        if msg.episode == 13:
            raise RuntimeError("a handler bug")
        inbox(msg)

    subscribe(receiver, keys.episodes, EpisodeSummary, handle, rejected)
    out = publisher(sender, keys.episodes, reliable=True)
    assert out.wait_matching(WAIT)
    bad = [case for case in MALFORMED if case[1] is EpisodeSummary]
    with caplog.at_level(logging.WARNING, logger="services.bus"):
        for _, _, payload, _ in bad + bad:  # each reason twice: logged once
            out.put(payload)
        out.put(b"\xc1 not msgpack")
        out.put(encode(DemoAck(query_id="q", stored=True, duplicate=False)))
        out.put(b"\x00" * (EpisodeSummary.MAX_BYTES + 1))
        out.send(dataclasses.replace(SUMMARY, episode=13))  # valid, but the handler raises
        out.send(dataclasses.replace(SUMMARY, episode=14))
        assert inbox.wait(1, WAIT)  # same publisher, reliable: every earlier put was handled first
    assert [m.episode for m in inbox.items] == [14]
    reasons = [reason for *_, reason in bad]
    for reason in set(reasons):
        assert rejected.count("episode", reason) == 2 * reasons.count(reason), reason
    for reason in ("not_msgpack", "wrong_kind", "too_large", "handler_error"):
        assert rejected.count("episode", reason) == 1, reason
    logged = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
    assert len(logged) == len(set(reasons) | {"not_msgpack", "wrong_kind", "too_large"}) + 1
    out.send(dataclasses.replace(SUMMARY, episode=15))
    assert inbox.wait(2, WAIT)


def test_a_sealed_subscriber_takes_only_what_the_runs_key_sealed(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter
):
    sender, receiver = pair
    inbox = Inbox()
    seal = Seal(b"the run's key")
    subscribe(receiver, keys.episodes, EpisodeSummary, inbox, rejected, seal=seal)
    sealed = publisher(sender, keys.episodes, reliable=True, seal=seal)
    plain = publisher(sender, keys.episodes, reliable=True)
    other = publisher(sender, keys.episodes, reliable=True, seal=Seal(b"another run's key"))
    assert sealed.wait_matching(WAIT)
    plain.send(dataclasses.replace(SUMMARY, episode=1))
    other.send(dataclasses.replace(SUMMARY, episode=2))
    sealed.send(dataclasses.replace(SUMMARY, episode=3))
    assert inbox.wait(1, WAIT)
    time.sleep(0.2)  # the two unsealed copies went first, on other publishers: let them land
    assert [m.episode for m in inbox.items] == [3]
    assert rejected.count("episode", "unsealed") == 2


def test_a_sealed_copy_put_again_is_taken_once_and_an_old_one_not_at_all(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter
):
    sender, receiver = pair
    inbox, captured = Inbox(), Inbox()
    seal = Seal(b"the run's key")
    subscribe(receiver, keys.episodes, EpisodeSummary, inbox, rejected, seal=seal)
    # What anyone on the bus can do without the key: record a sealed sample, put it again.
    sender.declare_subscriber(
        keys.episodes,
        lambda sample: captured((sample.payload.to_bytes(), sample.attachment.to_bytes())),
    )
    sealed = publisher(sender, keys.episodes, reliable=True, seal=seal)
    assert sealed.wait_matching(WAIT)
    sealed.send(dataclasses.replace(SUMMARY, episode=1))
    assert inbox.wait(1, WAIT) and captured.wait(1, WAIT)
    payload, attachment = captured.items[0]
    replay = sender.declare_publisher(keys.episodes)
    for _ in range(3):
        replay.put(payload, attachment=attachment)
    old = seal.of(payload, keys.episodes, new_sender_id(), 0, time.time() - MAX_AGE_SECONDS - 1)
    replay.put(payload, attachment=old)
    # Put on another key that takes the same kind, a sealed copy opens for no one there.
    elsewhere = Inbox()
    subscribe(receiver, keys.episodes + "-too", EpisodeSummary, elsewhere, rejected, seal=seal)
    moved = sender.declare_publisher(keys.episodes + "-too")
    assert Publisher(moved, reliable=True).wait_matching(WAIT)
    moved.put(payload, attachment=attachment)
    sealed.send(dataclasses.replace(SUMMARY, episode=2))
    assert inbox.wait(2, WAIT)
    time.sleep(0.2)
    assert [m.episode for m in inbox.items] == [1, 2]
    assert rejected.count("episode", "replayed") == 3
    assert rejected.count("episode", "stale") == 1
    assert rejected.count("episode", "unsealed") == 1 and not elsewhere.items


def test_a_burst_on_a_reliable_publisher_all_arrives(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter
):
    sender, receiver = pair
    n = 2000
    inbox = Inbox()
    subscribe(receiver, keys.credit("actor-0"), Credit, inbox, rejected)
    out = publisher(sender, keys.credit("actor-0"), reliable=True)
    assert out.wait_matching(WAIT)
    payloads = [encode(Credit(actor_id="actor-0", grant=i, env_step=i)) for i in range(n)]
    start = time.monotonic()
    for payload in payloads:
        out.put(payload)
    assert inbox.wait(n, timeout=10.0), f"{len(inbox.items)} of {n} arrived"
    assert [m.grant for m in inbox.items] == list(range(n))  # all, and in order
    assert time.monotonic() - start < 10.0


def test_peers_of_a_hub_talk_through_it_as_clients(
    bus: Callable[[BusConfig], zenoh.Session], rejected: RejectCounter
):
    endpoint = loopback_endpoint()
    bus(BusConfig.hub(endpoint))
    actor, learner = bus(BusConfig.spoke(endpoint)), bus(BusConfig.spoke(endpoint))
    inbox = Inbox()
    subscribe(learner, keys.transitions, TransitionBatch, inbox, rejected)
    out = publisher(actor, keys.transitions, reliable=False)
    assert out.wait_matching(WAIT)
    out.send(BATCH)
    assert inbox.wait(1, WAIT)


def test_peers_that_each_listen_mesh_through_gossip(
    bus: Callable[[BusConfig], zenoh.Session], rejected: RejectCounter
):
    seed = loopback_endpoint()
    bus(BusConfig(listen=[seed], gossip=True))
    actor, learner = (
        bus(BusConfig(listen=[loopback_endpoint()], connect=[seed], gossip=True)) for _ in "ab"
    )
    inbox = Inbox()
    subscribe(learner, keys.transitions, TransitionBatch, inbox, rejected)
    out = publisher(actor, keys.transitions, reliable=True)
    assert out.wait_matching(WAIT)
    out.send(BATCH)
    assert inbox.wait(1, WAIT)


# --------------------------------------------------------------------------- acked demos


class Learner:
    """The receiving end of demos as the learner does it: store, then ack every copy."""

    def __init__(
        self,
        session: zenoh.Session,
        store: DemoStore,
        rejected: RejectCounter,
        lose: str = "",
        seal: Seal | None = None,
    ):
        self.store, self.lose = store, lose  # lose the first "demo" or the first "ack"
        self.copies: list[str] = []
        self.acks = publisher(session, keys.demo_ack, reliable=True, seal=seal)
        self.sub = subscribe(session, keys.demo_answer, Demo, self.on_demo, rejected, seal=seal)

    def settle(self, sender: ReliableSender) -> None:
        """Wait for both routes, demo and ack: a copy sent before may reach no one,
        which costs a resend (CI once saw it) and breaks a test that counts attempts."""
        assert sender.wait_matching(WAIT) and self.acks.wait_matching(WAIT)

    def on_demo(self, msg: Demo) -> None:
        self.copies.append(msg.query_id)
        first = len(self.copies) == 1
        if first and self.lose == "demo":
            return
        added = self.store.add(msg.query_id, msg.trajectory, env_step=0, source=msg.worker_id)
        if first and self.lose == "ack":
            return
        self.acks.send(DemoAck(query_id=msg.query_id, stored=True, duplicate=not added))


@pytest.fixture
def store(tmp_path: Path) -> Iterator[DemoStore]:
    store = DemoStore(tmp_path / "demos.sqlite")
    yield store
    store.close()


@pytest.mark.parametrize("lose", ["demo", "ack"])
def test_a_lost_demo_or_ack_is_resent_with_the_same_query_id(
    pair: tuple[zenoh.Session, zenoh.Session],
    rejected: RejectCounter,
    store: DemoStore,
    lose: str,
):
    oracle, session = pair
    learner = Learner(session, store, rejected, lose=lose)
    # The first copy or its ack is dropped, so one timeout always passes; it is long
    # enough that the second copy's ack beats it on a loaded machine (0.3 s did not).
    sender = ReliableSender(oracle, keys.demo_answer, keys.demo_ack, rejected, ack_timeout=2.0)
    learner.settle(sender)
    delivery = sender.send(demo("q0001"))
    assert delivery.attempts == 2 and learner.copies == ["q0001", "q0001"]
    assert delivery.ack.query_id == "q0001" and delivery.ack.stored
    assert delivery.ack.duplicate == (lose == "ack")  # the first copy was stored, its ack lost
    assert len(store) == 1 and store.load()[0].trajectory.length == 3
    sender.close()


def test_a_demo_sent_twice_is_stored_once_and_acked_as_a_duplicate(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter, store: DemoStore
):
    oracle, session = pair
    learner = Learner(session, store, rejected)
    # A long ack timeout: this is about the duplicate, not about resends (a loaded
    # machine can take over a second to commit the first copy).
    sender = ReliableSender(oracle, keys.demo_answer, keys.demo_ack, rejected, ack_timeout=10.0)
    learner.settle(sender)
    first, second = sender.send(demo("q0002")), sender.send(demo("q0002"))
    assert (first.ack.duplicate, second.ack.duplicate) == (False, True)
    assert first.attempts == second.attempts == 1 and len(store) == 1


def test_a_sealed_sender_seals_every_copy_it_sends(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter, store: DemoStore
):
    oracle, session = pair
    seal = Seal(b"the run's key")
    learner = Learner(session, store, rejected, seal=seal)
    # Two attempts, a long timeout: an unsealed copy would be dropped, twice, and fail it.
    sender = ReliableSender(
        oracle, keys.demo_answer, keys.demo_ack, rejected, 10.0, attempts=2, seal=seal
    )
    learner.settle(sender)
    delivery = sender.send(demo("q0005"))
    assert delivery.attempts == 1 and learner.copies == ["q0005"] and len(store) == 1
    assert rejected.count("demo", "unsealed") == rejected.count("demo_ack", "unsealed") == 0
    sender.close()


def test_with_no_learner_the_sender_gives_up_after_its_attempts(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter
):
    oracle, _ = pair
    sender = ReliableSender(
        oracle, keys.demo_answer, keys.demo_ack, rejected, ack_timeout=0.1, attempts=3
    )
    start = time.monotonic()
    with pytest.raises(DeliveryFailed) as failed:
        sender.send(demo("q0003"))
    assert (failed.value.reason, failed.value.attempts) == ("no_ack", 3)
    assert 0.3 <= time.monotonic() - start < 2.0


def test_a_sender_without_a_limit_stops_when_cancelled(
    pair: tuple[zenoh.Session, zenoh.Session], rejected: RejectCounter
):
    oracle, _ = pair
    sender = ReliableSender(
        oracle, keys.demo_answer, keys.demo_ack, rejected, ack_timeout=0.05, attempts=None
    )
    timer = threading.Timer(0.3, sender.cancel, args=("q0004",))
    timer.start()
    with pytest.raises(DeliveryFailed) as failed:
        sender.send(demo("q0004"))
    timer.join()
    assert failed.value.reason == "cancelled" and failed.value.attempts > 1


# --------------------------------------------------------------------------- liveliness


def test_a_token_is_seen_while_its_session_lives_and_its_loss_when_it_closes(
    pair: tuple[zenoh.Session, zenoh.Session],
):
    oracle, broker = pair
    token = declare_alive(oracle, keys, "oracle", "rrt-0")  # before the watcher: history has it
    changes = Inbox()
    watch_alive(broker, keys, lambda role, ident, alive: changes((role, ident, alive)), "oracle")
    assert changes.wait(1, WAIT)
    assert changes.items == [("oracle", "rrt-0", True)]
    oracle.close()  # the token goes with its session (it would go if dropped, too)
    assert changes.wait(2, WAIT)
    assert changes.items[1] == ("oracle", "rrt-0", False)
    del token


def test_a_demonstrator_is_watched_with_its_kind(pair: tuple[zenoh.Session, zenoh.Session]):
    station, broker = pair
    token = declare_demonstrator(station, keys, PERSON, "alice")
    kinds, roles = Inbox(), Inbox()
    watch_demonstrators(broker, keys, lambda kind, ident, alive: kinds((kind, ident, alive)))
    watch_alive(broker, keys, lambda role, ident, alive: roles((role, ident)), DEMONSTRATOR)
    assert kinds.wait(1, WAIT) and roles.wait(1, WAIT)
    assert kinds.items == [("person", "alice", True)]
    assert roles.items == [("demonstrator", "alice")]
    token.undeclare()
    assert kinds.wait(2, WAIT)
    assert kinds.items[1] == ("person", "alice", False)


# --------------------------------------------------------------------------- config, keys


def test_keys_of_a_run_and_the_names_they_refuse():
    k = Keys("run-42")
    assert k.transitions == "early/run-42/transitions"
    assert k.demo_request("rrt-0") == "early/run-42/demo/request/rrt-0"
    assert k.credit("actor-3") == "early/run-42/credit/actor-3"
    assert k.alive("actor", "3") == "early/run-42/alive/actor/3"
    assert k.parse_alive(k.alive("actor", "3")) == ("actor", "3")
    assert k.parse_alive("early/other/alive/actor/3") is None
    for name in ["", "a/b", "a*", "$x", "a?", "a#b", "@x", " a"]:
        with pytest.raises(ValueError):
            Keys(name)
    with pytest.raises(ValueError):
        k.credit("actor/0")


def test_a_demonstrator_token_names_its_kind_and_parses_back_to_it():
    k = Keys("run-42")
    person = k.demonstrator(PERSON, "alice")
    assert person == "early/run-42/alive/demonstrator/person/alice"
    assert k.parse_demonstrator(person) == ("person", "alice")
    assert k.parse_demonstrator(k.demonstrator(PLANNER, "rrt-0")) == ("planner", "rrt-0")
    assert k.parse_alive(person) == ("demonstrator", "alice")  # every watcher sees it
    # A demonstrator that does not say its kind is no demonstrator, nor a kind no one knows.
    assert k.parse_alive("early/run-42/alive/demonstrator/human-0") is None
    assert k.parse_demonstrator("early/run-42/alive/demonstrator/robot/r2") is None
    assert k.parse_demonstrator(k.alive("actor", "3")) is None
    with pytest.raises(ValueError):
        k.demonstrator("robot", "r2")  # type: ignore[arg-type]


def test_bus_config_refuses_what_cannot_work():
    with pytest.raises(ValueError):
        BusConfig(mode="router")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        BusConfig(mode="client")
    with pytest.raises(ValueError):
        BusConfig(connect=["127.0.0.1:7447"])
    config = BusConfig.hub("tcp/127.0.0.1:7447").to_zenoh()
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
