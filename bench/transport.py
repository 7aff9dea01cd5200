"""Transport: transitions per second and weight-broadcast latency over zenoh, against inline.

Two processes on loopback, wired as the embedded system wires them (this one the
hub peer, a child process a client of it), exchange the real messages through
the real bus (``services.bus.publisher`` / ``subscribe``, msgpack codecs with
their checks):

- transitions: ``TransitionBatch`` messages of one 200-step episode each, on the
  best-effort publisher the actors use, received and put into a ``DualReplay``;
  delivered transitions per second (and the share lost);
- weights: the learner's ``Weights`` (actor and twin critics), on the reliable
  publisher, decoded and loaded into an actor's networks; latency from the put to
  the loaded networks, median over the rounds.

The yardstick is the same data passed inline in one process: the episode's arrays
straight into a ``DualReplay``, and the learner's tensors straight into an actor's
copies with ``load_state_dict``.

The bus here is unsealed; what a run's seal (``services.seal.Seal``) adds is timed
apart, in this process: sealing and checking an actor's 16-step ``TransitionBatch``
(and a 200-step one) against encoding it, the best of ``--seals`` rounds of 20 calls::

    python bench/transport.py
    python bench/transport.py --batches 500 --rounds 20

The last line is ``zenoh/inline: transitions R.RRx, weights latency R.Rx``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import torch
import zenoh

from early.replay import DualReplay
from early.sac import SAC, SACConfig, build_networks
from early.torch_setup import configure_torch
from services.actor.episodes import DEFAULT_BATCH_STEPS
from services.bus import (
    BusConfig,
    Keys,
    RejectCounter,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
)
from services.learner.weights import load_tensors, sac_tensors
from services.messages import TransitionBatch, Weights, encode
from services.seal import ReplayGuard, Seal, new_sender_id

EPISODE = 200  # transitions per batch here: one message per episode
CONTROL = "bench/transport/control"  # json replies from the child, reliable


def episode_batch(seq: int, rng: np.random.Generator, steps: int = EPISODE) -> TransitionBatch:
    obs = rng.uniform(0, 20, (steps, 4)).astype(np.float32)
    return TransitionBatch(
        actor_id="bench",
        seq=seq,
        policy_version=0,
        obs=obs,
        actions=rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
        rewards=np.full(steps, -1.0, dtype=np.float32),
        next_obs=obs + 0.1,
        terminated=np.zeros(steps, dtype=np.float32),
    )


def best_microseconds(work: Callable[[], object], rounds: int, calls: int = 20) -> float:
    """Microseconds per call of ``work``, the best of ``rounds`` rounds of ``calls`` calls:
    short rounds, so that on a busy machine some of them run undisturbed."""
    times = []
    for _ in range(rounds):
        started = time.perf_counter()
        for _ in range(calls):
            work()
        times.append((time.perf_counter() - started) / calls)
    return min(times) * 1e6


def seal_cost(steps: int, rounds: int) -> tuple[int, float, float]:
    """A ``steps``-step batch's bytes, and microseconds to encode it, and to seal and check
    it as a publisher and a subscriber of a sealed run do."""
    batch = episode_batch(0, np.random.default_rng(1), steps)
    seal, payload = Seal(b"bench/transport's run key"), encode(batch)
    encoding = best_microseconds(lambda: encode(batch), rounds)
    sender, counts, guard = new_sender_id(), itertools.count(), ReplayGuard()

    def seal_and_check() -> None:
        key = "early/bench/transitions"
        attachment = seal.of(payload, key, sender, next(counts), time.time())
        opened = seal.opened(payload, key, attachment)
        assert opened is not None and guard.problem(opened, time.time()) is None

    sealing = best_microseconds(seal_and_check, rounds)
    return len(payload), encoding, sealing


def child(endpoint: str) -> None:
    """The receiving side: a client of the hub, replying on the control key."""
    configure_torch(1)
    session = open_session(BusConfig.spoke(endpoint))
    keys, rejected = Keys("bench"), RejectCounter("bench")
    control = session.declare_publisher(
        CONTROL,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    replay = DualReplay(4, 2, capacity=1_000_000)
    actor, critic = build_networks(4, 2, np.full(4, 20.0), SACConfig())
    received = {"batches": 0, "first": 0.0, "last": 0.0}
    lock = threading.Lock()

    def on_transitions(msg: TransitionBatch) -> None:
        replay.add_agent(msg.obs, msg.actions, msg.rewards, msg.next_obs, msg.terminated)
        with lock:
            received["batches"] += 1
            received["last"] = time.time()

    def on_weights(msg: Weights) -> None:
        load_tensors(actor, critic, msg.tensors)
        latency = time.time() - msg.sent_at
        if msg.policy_version < 0:  # the end-of-transitions marker: report the count
            time.sleep(0.5)  # let best-effort stragglers land
            with lock:
                control.put(json.dumps({"received": received}))
        else:
            control.put(json.dumps({"latency": latency, "version": msg.policy_version}))

    subs = [
        subscribe(session, keys.transitions, TransitionBatch, on_transitions, rejected),
        subscribe(session, keys.weights, Weights, on_weights, rejected),
    ]
    control.put(json.dumps({"ready": True}))
    done = threading.Event()
    session.declare_subscriber("bench/transport/stop", lambda _sample: done.set())
    done.wait(600)
    for sub in subs:
        sub.undeclare()
    session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=300, help="episodes of transitions sent")
    parser.add_argument("--rounds", type=int, default=15, help="weight broadcasts timed")
    parser.add_argument("--seals", type=int, default=300, help="rounds of sealing timed")
    parser.add_argument("--role", default="parent", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "child":
        child(args.endpoint)
        return
    configure_torch(1)
    endpoint = loopback_endpoint()
    session = open_session(BusConfig.hub(endpoint))
    replies: list[dict] = []
    arrived = threading.Condition()

    def on_control(sample: zenoh.Sample) -> None:
        with arrived:
            replies.append(json.loads(sample.payload.to_bytes()))
            arrived.notify_all()

    def wait_reply(key: str, timeout: float = 60.0) -> dict:
        with arrived:
            ok = arrived.wait_for(lambda: any(key in r for r in replies), timeout)
            if not ok:
                raise TimeoutError(f"no {key!r} reply from the child")
            reply = next(r for r in replies if key in r)
            replies.remove(reply)
            return reply

    session.declare_subscriber(CONTROL, on_control)
    proc = subprocess.Popen(
        [sys.executable, __file__, "--role", "child", "--endpoint", endpoint],
    )
    try:
        wait_reply("ready")
        keys = Keys("bench")
        transitions = publisher(session, keys.transitions, reliable=False)
        weights = publisher(session, keys.weights, reliable=True)
        transitions.wait_matching(10)
        weights.wait_matching(10)
        rng = np.random.default_rng(0)
        batches = [episode_batch(i, rng) for i in range(args.batches)]
        torch.manual_seed(0)
        sac = SAC(4, 2, np.full(4, 20.0), SACConfig())

        # Weights: one broadcast at a time, each waited for (a learner sends every 100 updates).
        latencies = []
        for version in range(args.rounds):
            weights.send(Weights(policy_version=version, tensors=sac_tensors(sac)))
            latencies.append(wait_reply("latency")["latency"])
        weight_bytes = sum(v.nbytes for v in sac_tensors(sac).values())

        # Transitions: a burst, as fast as the publisher takes them.
        started = time.time()
        for batch in batches:
            transitions.send(batch)
        weights.send(Weights(policy_version=-1, tensors=sac_tensors(sac)))  # end marker
        got = wait_reply("received")["received"]
        zenoh_rate = got["batches"] * EPISODE / max(got["last"] - started, 1e-9)
        lost = 1 - got["batches"] / len(batches)
    finally:
        session.put("bench/transport/stop", b"")
        proc.wait(30)
        session.close()

    # The yardsticks, in this process: the same arrays, the same destinations.
    replay = DualReplay(4, 2, capacity=1_000_000)
    started = time.perf_counter()
    for b in batches:
        replay.add_agent(b.obs, b.actions, b.rewards, b.next_obs, b.terminated)
    inline_rate = len(batches) * EPISODE / (time.perf_counter() - started)
    actor, critic = build_networks(4, 2, np.full(4, 20.0), SACConfig())
    inline_latencies = []
    for _ in range(args.rounds):
        started = time.perf_counter()
        actor.load_state_dict(sac.actor.state_dict())
        critic.load_state_dict(sac.critic.state_dict())
        inline_latencies.append(time.perf_counter() - started)

    seals = []
    for steps in (DEFAULT_BATCH_STEPS, EPISODE):
        size, encoding, sealing = seal_cost(steps, args.seals)
        seals.append(
            f"{steps} steps ({size} B): encode {encoding:.1f} us, seal and check "
            f"{sealing:.1f} us ({sealing / encoding:.2f}x encoding)"
        )
    zenoh_ms = statistics.median(latencies) * 1e3
    inline_ms = statistics.median(inline_latencies) * 1e3
    print(
        f"transitions over zenoh: {zenoh_rate:,.0f}/s delivered ({lost:.1%} of "
        f"{len(batches)} batches lost, best effort); inline: {inline_rate:,.0f}/s"
    )
    print(
        f"weights ({weight_bytes / 1e6:.2f} MB) over zenoh: {zenoh_ms:.2f} ms median "
        f"(max {max(latencies) * 1e3:.2f} ms); inline load_state_dict: {inline_ms:.3f} ms"
    )
    print(f"a batch's seal: {'; '.join(seals)}")
    print(
        f"zenoh/inline: transitions {zenoh_rate / inline_rate:.2f}x, "
        f"weights latency {zenoh_ms / inline_ms:.1f}x"
    )


if __name__ == "__main__":
    main()
